// nrslam_info: version, compiled backends, visible CUDA devices and the backend `auto` picks.
//   nrslam_info [--backend auto|cpu|cuda] [--threads N]
// Exits non-zero with the reason when the requested backend cannot be served.
#include <cstdio>
#include <cstring>
#include <optional>
#include <string>

#include "nrslam/nrslam.hpp"

int main(int argc, char** argv) {
  std::optional<nrslam::BackendKind> requested;
  int threads = 0;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if ((a == "--backend" || a == "-b") && i + 1 < argc) {
      auto k = nrslam::ParseBackendKind(argv[++i]);
      if (!k.ok()) {
        std::fprintf(stderr, "nrslam_info: %s\n", k.status().message().c_str());
        return 2;
      }
      requested = *k;
    } else if (a == "--threads" && i + 1 < argc) {
      threads = std::atoi(argv[++i]);
    } else if (a == "--help" || a == "-h") {
      std::printf("usage: nrslam_info [--backend auto|cpu|cuda] [--threads N]\n");
      return 0;
    } else {
      std::fprintf(stderr, "nrslam_info: unknown argument '%s' (try --help)\n", a.c_str());
      return 2;
    }
  }

  std::printf("nrslam %s\n", nrslam::LibraryVersion());
  std::printf("compiled backends: cpu%s\n", nrslam::IsCudaCompiled() ? ", cuda (" NRSLAM_CUDA_ARCHITECTURES ")" : "");
  std::string why;
  const auto devices = nrslam::ListCudaDevices(&why);
  if (devices.empty()) {
    std::printf("CUDA devices: none (%s)\n", why.c_str());
  } else {
    std::printf("CUDA devices: %zu\n", devices.size());
    for (const auto& d : devices)
      std::printf("  [%d] %s, %.1f GiB, compute capability %d.%d, %d SMs\n", d.id, d.name.c_str(),
                  d.total_memory_bytes / (1024.0 * 1024.0 * 1024.0), d.compute_major, d.compute_minor,
                  d.multiprocessors);
  }
  auto auto_pick = nrslam::ResolveBackend(nrslam::BackendKind::kAuto);
  std::printf("auto would pick: %s\n", std::string(nrslam::ToString(*auto_pick)).c_str());
  if (const char* env = std::getenv("NRSLAM_BACKEND")) std::printf("NRSLAM_BACKEND=%s\n", env);

  nrslam::ContextOptions opts;
  opts.backend = requested;
  opts.num_threads = threads;
  auto ctx = nrslam::Context::Create(opts);
  if (!ctx.ok()) {
    std::fprintf(stderr, "nrslam_info: %s\n", ctx.status().ToString().c_str());
    return 1;
  }
  std::printf("backend requested: %s\nbackend used: %s (%s; %d CPU threads)\n",
              std::string(nrslam::ToString(ctx->backend_requested())).c_str(),
              std::string(nrslam::ToString(ctx->backend())).c_str(), ctx->device_name().c_str(), ctx->num_threads());
  return 0;
}
