// io suite: PLY write/read throughput and per-frame sequence reading (host-only work, so it runs
// on the CPU context only).
#include <filesystem>
#include <opencv2/core.hpp>
#include <random>

#include "bench.hpp"
#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"

namespace nrslam::bench {
namespace {

void Run(const SuiteEnv& env, Reporter& reporter) {
  const Context* cpu = nullptr;
  for (const auto& c : env.contexts)
    if (c.backend() == BackendKind::kCpu) cpu = &c;
  if (!cpu) return;
  const Context& ctx = *cpu;
  const int repeats = env.quick ? 3 : 7;
  const std::filesystem::path tmp = std::filesystem::temp_directory_path() / ("nrslam_bench_io_" + std::to_string(std::random_device{}()));
  std::filesystem::create_directories(tmp);

  // PLY: positions, normals, colours and one scalar.
  const std::size_t n = env.quick ? 100000 : 1000000;
  PointCloud cloud;
  std::mt19937 rng(1);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  for (std::size_t i = 0; i < n; ++i) {
    cloud.positions.emplace_back(u(rng), u(rng), u(rng));
    cloud.normals.push_back(Eigen::Vector3f(u(rng), u(rng), 1.f).normalized());
    cloud.colors.push_back(Rgb8{static_cast<std::uint8_t>(i), 100, 200});
  }
  cloud.scalars["temperature"] = std::vector<float>(n, 1450.f);
  for (bool binary : {true, false}) {
    io::PlyWriteOptions opt;
    opt.binary = binary;
    const std::string path = (tmp / (binary ? "b.ply" : "a.ply")).string();
    Record w;
    w.suite = "io";
    w.case_name = std::string("ply_write_") + (binary ? "binary" : "ascii");
    w.backend = "cpu";
    w.device = ctx.device_name();
    w.items = static_cast<double>(n);
    w.samples_ms = TimeRepeated(ctx, 1, repeats, [&] { Check(io::WritePly(path, cloud, opt), "WritePly"); });
    w.Metric("file_mb", static_cast<double>(std::filesystem::file_size(path)) / 1e6);
    reporter.Add(w);
    Record r = w;
    r.case_name = std::string("ply_read_") + (binary ? "binary" : "ascii");
    r.metrics.clear();
    r.samples_ms = TimeRepeated(ctx, 1, repeats, [&] {
      auto c = Check(io::ReadPly(path), "ReadPly");
      if (c.size() != n) Check(InternalError("ReadPly returned a wrong point count"), "ReadPly");
    });
    reporter.Add(r);
  }

  // SCARED: read + rectify one 640x512 pair per call (maps computed once at open).
  if (!env.data_dir.empty() && std::filesystem::is_directory(env.data_dir + "/scared_seq_camp2")) {
    auto seq = Check(io::OpenSequence(env.data_dir + "/scared_seq_camp2"), "OpenSequence");
    const int frames = env.quick ? 10 : 50;
    Record r;
    r.suite = "io";
    r.case_name = "scared_read_rectify_frame";
    r.backend = "cpu";
    r.device = ctx.device_name();
    r.items = 640.0 * 512.0;
    int next = 0;
    r.samples_ms = TimeRepeated(ctx, 1, frames, [&] {
      Check(seq->Read(next % seq->info().num_frames).status(), "SequenceReader::Read");
      ++next;
    });
    r.Metric("rectified_fx_px", seq->info().rig.left.fx);
    r.Metric("baseline_mm", seq->info().rig.baseline * 1e3);
    reporter.Add(r);
  }
  std::error_code ec;
  std::filesystem::remove_all(tmp, ec);
}

}  // namespace
NRSLAM_BENCH_SUITE("io", "PLY write/read throughput; SCARED frame read + rectification", Run);
}  // namespace nrslam::bench
