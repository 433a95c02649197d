#include "nrslam/sim/generate.hpp"

#include <chrono>
#include <string>

#include "nrslam/io/sequence.hpp"

namespace nrslam::sim {

namespace {

using Clock = std::chrono::steady_clock;

double Seconds(Clock::time_point a, Clock::time_point b) { return std::chrono::duration<double>(b - a).count(); }

template <typename Scene, typename MakeWriter>
Expected<GenerateSummary> Generate(Scene& scene, int frames, const std::string& dir, const ProgressFn& progress,
                                   MakeWriter make_writer) {
  const auto start = Clock::now();
  auto writer = make_writer();
  if (!writer.ok()) return writer.status().Prepend("sim: " + dir);
  GenerateSummary summary;
  for (int i = 0; i < frames; ++i) {
    RenderStats stats;
    const auto r0 = Clock::now();
    auto frame = scene.Render(i, &stats);
    summary.render_seconds += Seconds(r0, Clock::now());
    if (!frame.ok()) return frame.status().Prepend("sim: frame " + std::to_string(i));
    Status s = writer->Write(*frame);
    if (!s.ok()) return s.Prepend("sim: writing frame " + std::to_string(i) + " to " + dir);
    summary.mean_highlight_fraction += stats.highlight_fraction / frames;
    summary.mean_valid_fraction += stats.valid_fraction / frames;
    ++summary.frames;
    if (progress) progress(i + 1, frames);
  }
  const PointCloud surface = scene.CanonicalSurface();
  summary.surface_points = surface.size();
  Status s = writer->WriteCanonicalSurface(surface);
  if (!s.ok()) return s.Prepend("sim: " + dir);
  s = writer->Close();
  if (!s.ok()) return s.Prepend("sim: " + dir);
  summary.total_seconds = Seconds(start, Clock::now());
  return summary;
}

Status CheckFrames(int frames) {
  if (frames < 1) return InvalidArgument("sim: frames = " + std::to_string(frames) + ": must be >= 1");
  return Status::Ok();
}

}  // namespace

Expected<GenerateSummary> GenerateTissueSequence(const Context& ctx, const TissueSceneOptions& options, int frames,
                                                 const std::string& dir, const ProgressFn& progress) {
  NRSLAM_RETURN_IF_ERROR(CheckFrames(frames));
  auto scene = TissueScene::Create(ctx, options);
  if (!scene.ok()) return scene.status();
  return Generate(*scene, frames, dir, progress, [&] { return io::SequenceWriter::CreateStereo(dir, scene->rig()); });
}

Expected<GenerateSummary> GenerateCastingSequence(const Context& ctx, const CastingSceneOptions& options, int frames,
                                                  const std::string& dir, const ProgressFn& progress) {
  NRSLAM_RETURN_IF_ERROR(CheckFrames(frames));
  auto scene = CastingScene::Create(ctx, options, frames - 1);
  if (!scene.ok()) return scene.status();
  return Generate(*scene, frames, dir, progress,
                  [&] { return io::SequenceWriter::CreateRgbd(dir, scene->intrinsics(), options.depth_scale); });
}

}  // namespace nrslam::sim
