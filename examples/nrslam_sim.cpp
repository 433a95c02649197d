// nrslam_sim: renders a synthetic deforming scene with full ground truth into a sequence folder in
// the nrslam format (docs/simulator.md, docs/sequence_format.md).
//
//   nrslam_sim --scene tissue|casting --frames N --out DIR [--deformation breathing,heartbeat,tool]
//              [--trajectory scan|hover|orbit] [--width W --height H] [--seed S]
//              [--threads T]   (the renderer runs on the CPU)
#include <cerrno>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <sstream>
#include <string>
#include <vector>

#include "nrslam/core/backend.hpp"
#include "nrslam/sim/generate.hpp"

namespace {

void Usage() {
  std::cerr << "usage: nrslam_sim --scene tissue|casting --frames N --out DIR\n"
               "                  [--deformation breathing,heartbeat,tool|none] [--trajectory scan|hover|orbit]\n"
               "                  [--width W --height H] [--seed S] [--threads T]\n"
               "  tissue: rectified stereo (left/, right/), default 640x480, breathing, scan\n"
               "  casting: RGB-D (color/, depth/, thermal/), default 640x480, hover\n"
               "  --width/--height scale the focal length with the width (same field of view)\n";
}

bool ParseInt(const std::string& s, long long* out) {
  char* end = nullptr;
  errno = 0;
  const long long v = std::strtoll(s.c_str(), &end, 10);
  if (errno != 0 || end == s.c_str() || *end != '\0') return false;
  *out = v;
  return true;
}

void Progress(int done, int total) {
  // Redraws only when the percentage changes.
  if (done != total && done * 100LL / total == (done - 1) * 100LL / total) return;
  const int width = 40;
  const int filled = static_cast<int>(static_cast<long long>(done) * width / total);
  std::string bar(static_cast<std::size_t>(filled), '#');
  bar.resize(width, '.');
  std::fprintf(stderr, "\r[%s] %d/%d frames", bar.c_str(), done, total);
  if (done == total) std::fprintf(stderr, "\n");
  std::fflush(stderr);
}

}  // namespace

int main(int argc, char** argv) {
  using namespace nrslam;
  std::string scene = "tissue", out, deformation, trajectory;
  long long frames = -1, width = -1, height = -1, seed = 1, threads = 0;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      Usage();
      return 0;
    }
    if (i + 1 >= argc) {
      std::cerr << "nrslam_sim: " << a << " needs a value\n";
      Usage();
      return 2;
    }
    const std::string v = argv[++i];
    long long* num = nullptr;
    if (a == "--scene") scene = v;
    else if (a == "--out") out = v;
    else if (a == "--deformation") deformation = v;
    else if (a == "--trajectory") trajectory = v;
    else if (a == "--frames") num = &frames;
    else if (a == "--width") num = &width;
    else if (a == "--height") num = &height;
    else if (a == "--seed") num = &seed;
    else if (a == "--threads") num = &threads;
    else {
      std::cerr << "nrslam_sim: unknown option " << a << "\n";
      Usage();
      return 2;
    }
    if (num && !ParseInt(v, num)) {
      std::cerr << "nrslam_sim: " << a << " expects an integer, got '" << v << "'\n";
      return 2;
    }
  }
  if (out.empty() || frames < 1) {
    std::cerr << "nrslam_sim: --out DIR and --frames N (>= 1) are required\n";
    Usage();
    return 2;
  }
  if ((width > 0) != (height > 0) || (width == 0 || height == 0)) {
    std::cerr << "nrslam_sim: give both --width and --height (positive)\n";
    return 2;
  }
  if (seed < 0) {
    std::cerr << "nrslam_sim: --seed must be >= 0\n";
    return 2;
  }
  ContextOptions copt;
  copt.backend = BackendKind::kCpu;  // the renderer runs on the CPU
  copt.num_threads = static_cast<int>(threads);
  auto ctx = Context::Create(copt);
  if (!ctx.ok()) {
    std::cerr << "nrslam_sim: " << ctx.status().ToString() << "\n";
    return 1;
  }

  Expected<sim::GenerateSummary> result = InvalidArgument("nrslam_sim: unknown --scene '" + scene + "' (tissue or casting)");
  const auto t0 = std::chrono::steady_clock::now();
  if (scene == "tissue") {
    sim::TissueSceneOptions o;
    o.seed = static_cast<std::uint64_t>(seed);
    if (width > 0) {
      o.focal_px *= static_cast<double>(width) / o.width;
      o.width = static_cast<int>(width);
      o.height = static_cast<int>(height);
    }
    if (!trajectory.empty()) {
      auto t = sim::ParseTrajectory(trajectory);
      if (!t.ok()) {
        std::cerr << "nrslam_sim: --trajectory: " << t.status().message() << "\n";
        return 2;
      }
      o.trajectory = *t;
    }
    if (!deformation.empty()) {
      o.breathing = o.heartbeat = o.tool = false;
      std::stringstream ss(deformation);
      std::string item;
      while (std::getline(ss, item, ',')) {
        if (item == "breathing") o.breathing = true;
        else if (item == "heartbeat") o.heartbeat = true;
        else if (item == "tool") o.tool = true;
        else if (item != "none") {
          std::cerr << "nrslam_sim: --deformation: unknown mode '" << item << "' (breathing, heartbeat, tool, none)\n";
          return 2;
        }
      }
    }
    result = sim::GenerateTissueSequence(*ctx, o, static_cast<int>(frames), out, Progress);
  } else if (scene == "casting") {
    sim::CastingSceneOptions o;
    o.seed = static_cast<std::uint64_t>(seed);
    if (width > 0) {
      o.focal_px *= static_cast<double>(width) / o.width;
      o.width = static_cast<int>(width);
      o.height = static_cast<int>(height);
    }
    if (!deformation.empty()) std::cerr << "nrslam_sim: --deformation applies to the tissue scene only; ignored\n";
    if (!trajectory.empty()) {
      auto t = sim::ParseTrajectory(trajectory);
      if (!t.ok()) {
        std::cerr << "nrslam_sim: --trajectory: " << t.status().message() << "\n";
        return 2;
      }
      o.trajectory = *t;
    }
    result = sim::GenerateCastingSequence(*ctx, o, static_cast<int>(frames), out, Progress);
  }
  if (!result.ok()) {
    std::cerr << "\nnrslam_sim: " << result.status().ToString() << "\n";
    return 1;
  }
  const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::cerr << "nrslam_sim: wrote " << result->frames << " frames to " << out << " in " << wall << " s (rendering "
            << result->render_seconds << " s, " << ctx->device_name() << "); canonical surface "
            << result->surface_points << " points; highlights on " << 100.0 * result->mean_highlight_fraction
            << " % of pixels\n";
  return 0;
}
