// nrslam_stereo_slam: stereo non-rigid SLAM on a recorded sequence, or on a renderer sequence made
// on the fly.
//
//   nrslam_stereo_slam [--input DIR|VIDEO] [--format auto|nrslam|scared|image_folders|side_by_side]
//                      [--calibration FILE] [--out DIR] [--backend auto|cpu|cuda] [--max-frames N]
//                      [--variant full|emdq-only|refine-only] [--preset default|paper]
//                      [--solver auto|ceres-cgnr|ceres-eigen-sparse|ceres-suitesparse|gn-pcg|gn-cholesky]
//                      [--threads N] [--quiet] [--render-every K] [--keyframes N]
//                      [--blank-frames FIRST:LAST]
//                      [--template-fusion on|off] [--fusion-truncation M] [--fusion-cap W]
//                      [--fused-reference-depth on|off] [--mosaic on|off]
//                      [--sim-frames N] [--sim-deformation breathing,heartbeat,tool|none]
//                      [--sim-trajectory scan|hover|orbit] [--sim-seed S]
//
// Without --input a tissue sequence is rendered in memory (default 60 frames, breathing, scanning
// camera) and processed frame by frame. Writes to --out (default out/stereo_slam):
//   trajectory.txt  one TUM line per input frame: t tx ty tz qx qy qz qw, T_world_camera
//                   (camera-to-world; world = left camera at the first frame; metres). Lost frames
//                   repeat the last good pose (summary.json counts them).
//   summary.json    frames, ms_per_frame {mean, median} of Process() alone, ms per stage, status
//                   counts, backend, the options that ran, and with ground truth
//                   tracking_error_mm {mean, median, p95} (sparse tracking template),
//                   mosaic_tracking_error_mm (the mosaic's points), ate_mm, mosaic_surface_error_mm.
//   frames.csv      per frame: index, status, ms, matches, inliers, nodes, error, reason, the
//                   reference frame of its matches and whether it was relocalised on a keyframe.
//   mosaic.ply      the mosaic's canonical points x_p0 (world frame of trajectory.txt, metres),
//                   normals and colours; mosaic_mesh.ply a mesh of it seen from the overview camera.
//   renders/        final_camera.png (the mosaic from the last camera, deformed), overview.png
//                   (undeformed, from 40 mm behind the first camera), and with --render-every K
//                   frame_NNNNNN.png every K-th frame (left image | mosaic rendered from that camera).
#include <algorithm>
#include <chrono>
#include <cstdlib>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <limits>
#include <map>
#include <numeric>
#include <sstream>
#include <string>
#include <tuple>
#include <vector>

#include <opencv2/imgcodecs.hpp>

#include "example_json.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"
#include "nrslam/sim/tissue_scene.hpp"
#include "nrslam/slam/evaluation.hpp"
#include "nrslam/slam/stereo_slam.hpp"

using namespace nrslam;

namespace {

void Usage() {
  std::cerr << "usage: nrslam_stereo_slam [--input DIR|VIDEO] [--format F] [--calibration FILE] [--out DIR]\n"
               "                          [--backend auto|cpu|cuda] [--max-frames N]\n"
               "                          [--variant full|emdq-only|refine-only] [--preset default|paper]\n"
               "                          [--solver auto|ceres-cgnr|ceres-eigen-sparse|ceres-suitesparse|gn-pcg|gn-cholesky]\n"
               "                          [--refine-prior W]   weight of the displacement prior (default 1e-3)\n"
               "                          [--features orb|sift|akaze|native-orb]  front end on every backend\n"
               "                             (default: orb on the CPU, native-orb on the GPU with a CUDA backend)\n"
               "                          [--threads N] [--quiet] [--render-every K]\n"
               "                          [--keyframes N]  relocalisation keyframes kept (default 8; 0: lost frames\n"
               "                             are retried against the last tracked frame only)\n"
               "                          [--blank-frames FIRST:LAST]  give those frames as black images\n"
               "                             (a simulated occlusion: they are lost, tracking must resume after)\n"
               "                          [--template-fusion on|off] depth fusion into the template points (default on)\n"
               "                          [--fusion-truncation M] [--fusion-cap W]  its band (metres) and weight cap\n"
               "                          [--fused-reference-depth on|off] matches lifted with the template-corrected\n"
               "                             depth at their reference end (default on)\n"
               "                          [--mosaic on|off]  the planar-TSDF mosaic (default on)\n"
               "                          [--sim-frames N] [--sim-deformation breathing,heartbeat,tool|none]\n"
               "                          [--sim-trajectory scan|hover|orbit] [--sim-seed S]\n"
               "  without --input: renders a tissue sequence in memory (60 frames) and runs on it\n";
}

int Fail(const std::string& what) {
  std::cerr << "nrslam_stereo_slam: " << what << "\n";
  return 1;
}

bool ParseInt(const std::string& s, long long* v) {
  try {
    std::size_t pos = 0;
    *v = std::stoll(s, &pos);
    return pos == s.size();
  } catch (...) {
    return false;
  }
}

// Frames from a reader or from the renderer.
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  virtual int num_frames() const = 0;
  virtual const StereoRig& rig() const = 0;
  virtual Expected<io::Frame> Read(int i) = 0;
  virtual std::string description() const = 0;
  // The true canonical surface when the source has one (gt/canonical_surface.ply), else empty.
  virtual PointCloud CanonicalSurface() const = 0;
};

class ReaderSource final : public FrameSource {
 public:
  explicit ReaderSource(std::unique_ptr<io::SequenceReader> r) : r_(std::move(r)) {}
  int num_frames() const override { return r_->info().num_frames; }
  const StereoRig& rig() const override { return r_->info().rig; }
  Expected<io::Frame> Read(int i) override { return r_->Read(i); }
  std::string description() const override {
    return r_->info().path + " (" + std::string(io::ToString(r_->info().format)) + ")";
  }
  PointCloud CanonicalSurface() const override {
    if (!r_->info().has_ground_truth) return {};
    auto s = r_->ReadCanonicalSurface();
    return s.ok() ? std::move(s).value() : PointCloud{};
  }

 private:
  std::unique_ptr<io::SequenceReader> r_;
};

class SimSource final : public FrameSource {
 public:
  SimSource(sim::TissueScene s, int n, std::string d) : s_(std::move(s)), n_(n), d_(std::move(d)) {}
  int num_frames() const override { return n_; }
  const StereoRig& rig() const override { return s_.rig(); }
  Expected<io::Frame> Read(int i) override { return s_.Render(i); }
  std::string description() const override { return d_; }
  PointCloud CanonicalSurface() const override { return s_.CanonicalSurface(); }

 private:
  sim::TissueScene s_;
  int n_;
  std::string d_;
};

using examples::JsonEscape;
using examples::Median;
using examples::Num;

std::string OptionsJson(const StereoSlamOptions& o, const std::string& preset, const Context& ctx) {
  std::ostringstream j;
  j << "{\"preset\": \"" << preset << "\", \"variant\": \"" << ToString(o.variant()) << "\""
    << ", \"emdq_tracking\": " << (o.emdq_tracking ? "true" : "false")
    << ", \"refinement\": " << (o.refinement ? "true" : "false")
    << ", \"features\": {\"type\": \"" << ToString(ResolveFeatureType(o.features, ctx)) << "\", \"cpu_type\": \""
    << ToString(o.features.type) << "\", \"cuda_type\": \""
    << (o.features.cuda_type ? std::string(ToString(*o.features.cuda_type)) : std::string("same as cpu_type"))
    << "\", \"max_features\": " << o.features.max_features
    << ", \"max_matches\": " << o.features.max_matches << ", \"ratio\": " << Num(o.features.ratio)
    << ", \"mutual_check\": " << (o.features.mutual_check ? "true" : "false") << ", \"grid_cols\": " << o.features.grid_cols
    << ", \"grid_rows\": " << o.features.grid_rows << "}"
    << ", \"stereo\": {\"min_disparity\": " << o.stereo.min_disparity << ", \"max_disparity\": " << o.stereo.max_disparity
    << ", \"num_paths\": " << o.stereo.num_paths << "}"
    << ", \"graph\": {\"node_spacing_m\": " << Num(o.graph.node_spacing) << ", \"nodes_per_point\": "
    << o.graph.nodes_per_point << ", \"edges_per_node\": " << o.graph.edges_per_node << "}"
    << ", \"tracking\": {\"min_matches\": " << o.tracking.min_matches << ", \"min_inlier_ratio\": "
    << Num(o.tracking.min_inlier_ratio) << ", \"degraded_inlier_ratio\": " << Num(o.tracking.degraded_inlier_ratio)
    << ", \"uncertainty_gate\": " << Num(o.tracking.uncertainty_gate) << ", \"min_depth_m\": " << Num(o.tracking.min_depth)
    << ", \"max_depth_m\": " << Num(o.tracking.max_depth) << ", \"rigid_fit_robust_scale_m\": "
    << Num(o.tracking.rigid_fit_robust_scale) << ", \"anchored_split\": " << (o.tracking.anchored_split ? "true" : "false")
    << ", \"relocalisation_keyframes\": " << o.tracking.relocalisation_keyframes << ", \"keyframe_min_translation_m\": "
    << Num(o.tracking.keyframe_min_translation) << ", \"keyframe_min_rotation_deg\": "
    << Num(o.tracking.keyframe_min_rotation_deg) << ", \"relocalisation_candidates\": "
    << o.tracking.relocalisation_candidates << "}"
    << ", \"refine\": {\"solver\": \"" << ToString(ResolveRefineSolver(o.refine.solver, ctx)) << "\", \"solver_option\": \""
    << ToString(o.refine.solver) << "\", \"max_iterations\": " << o.refine.max_iterations
    << ", \"arap_weight\": " << Num(o.refine.arap_weight) << ", \"huber_delta_m\": " << Num(o.refine.huber_delta)
    << ", \"prior_weight\": " << Num(o.refine.prior_weight) << "}"
    << ", \"template\": {\"stride\": " << o.templ.stride << ", \"cell_px\": " << o.templ.cell_px
    << ", \"fuse_depth\": " << (o.templ.fuse_depth ? "true" : "false")
    << ", \"fusion_truncation_m\": " << Num(o.templ.fusion_truncation)
    << ", \"fusion_weight_cap\": " << Num(o.templ.fusion_weight_cap)
    << ", \"fused_reference_depth\": " << (o.templ.fused_reference_depth ? "true" : "false") << "}"
    << ", \"mosaic\": {\"enabled\": " << (o.mosaic_enabled ? "true" : "false") << ", \"blending\": \""
    << (o.mosaic.blending == ColorBlending::kMultiBand ? "multi-band" : "linear") << "\"}}";
  return j.str();
}

}  // namespace

int main(int argc, char** argv) {
  std::string input, format_s = "auto", calibration, out = "out/stereo_slam", backend_s = "auto", variant_s = "full",
              preset = "default", solver_s, prior_s, features_s, sim_def = "breathing", sim_traj = "scan",
              fusion_s, fusion_trunc_s, fusion_cap_s, fused_ref_s, mosaic_s, blank_s;
  constexpr long long kUnset = std::numeric_limits<long long>::min();
  long long max_frames = -1, keyframes = kUnset, threads = 0, sim_frames = 60, sim_seed = 1, render_every = 0;
  bool quiet = false, blank_given = false;
  for (int i = 1; i < argc; ++i) {
    const std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      Usage();
      return 0;
    }
    if (a == "--quiet") {
      quiet = true;
      continue;
    }
    if (i + 1 >= argc) {
      std::cerr << "nrslam_stereo_slam: " << a << " needs a value\n";
      Usage();
      return 2;
    }
    const std::string v = argv[++i];
    long long* num = nullptr;
    if (a == "--input") input = v;
    else if (a == "--format") format_s = v;
    else if (a == "--calibration") calibration = v;
    else if (a == "--out") out = v;
    else if (a == "--backend") backend_s = v;
    else if (a == "--variant") variant_s = v;
    else if (a == "--preset") preset = v;
    else if (a == "--solver") solver_s = v;
    else if (a == "--refine-prior") prior_s = v;
    else if (a == "--features") features_s = v;
    else if (a == "--template-fusion") fusion_s = v;
    else if (a == "--fusion-truncation") fusion_trunc_s = v;
    else if (a == "--fusion-cap") fusion_cap_s = v;
    else if (a == "--fused-reference-depth") fused_ref_s = v;
    else if (a == "--mosaic") mosaic_s = v;
    else if (a == "--sim-deformation") sim_def = v;
    else if (a == "--sim-trajectory") sim_traj = v;
    else if (a == "--blank-frames") {
      blank_s = v;
      blank_given = true;
    }
    else if (a == "--max-frames") num = &max_frames;
    else if (a == "--threads") num = &threads;
    else if (a == "--keyframes") num = &keyframes;
    else if (a == "--sim-frames") num = &sim_frames;
    else if (a == "--sim-seed") num = &sim_seed;
    else if (a == "--render-every") num = &render_every;
    else {
      std::cerr << "nrslam_stereo_slam: unknown option " << a << "\n";
      Usage();
      return 2;
    }
    if (num && !ParseInt(v, num)) {
      std::cerr << "nrslam_stereo_slam: " << a << " expects an integer, got '" << v << "'\n";
      return 2;
    }
  }
  // --blank-frames FIRST:LAST: those input frames are given as black images (a simulated occlusion).
  long long blank_first = -1, blank_last = -2;
  if (blank_given) {
    const auto colon = blank_s.find(':');
    if (colon == std::string::npos || !ParseInt(blank_s.substr(0, colon), &blank_first) ||
        !ParseInt(blank_s.substr(colon + 1), &blank_last) || blank_first < 0 || blank_last < blank_first) {
      std::cerr << "nrslam_stereo_slam: --blank-frames expects FIRST:LAST with 0 <= FIRST <= LAST, got '" << blank_s
                << "'\n";
      return 2;
    }
  }
  if (keyframes != kUnset && keyframes < 0) {
    std::cerr << "nrslam_stereo_slam: --keyframes must be >= 0, got " << keyframes << "\n";
    return 2;
  }
  if (sim_frames < 1 || sim_seed < 0 || threads < 0 || render_every < 0) {
    std::cerr << "nrslam_stereo_slam: --sim-frames must be >= 1, --sim-seed, --threads and --render-every >= 0\n";
    return 2;
  }
  auto variant = ParseSlamVariant(variant_s);
  if (!variant.ok()) return Fail("--variant: " + variant.status().message());
  auto backend = ParseBackendKind(backend_s);
  if (!backend.ok()) return Fail("--backend: " + backend.status().message());
  StereoSlamOptions base;
  if (preset == "default") base = StereoSlamOptions::Default();
  else if (preset == "paper") base = StereoSlamOptions::Paper();
  else return Fail("--preset: unknown preset '" + preset + "' (default, paper)");
  if (!solver_s.empty()) {
    auto s = ParseRefineSolver(solver_s);
    if (!s.ok()) return Fail("--solver: " + s.status().message());
    base.refine.solver = *s;
  }
  if (!features_s.empty()) {
    auto t = ParseFeatureType(features_s);
    if (!t.ok()) return Fail("--features: " + t.status().message());
    base.features.type = *t;
    base.features.cuda_type = *t;  // an explicit choice holds on every backend
  }
  if (!prior_s.empty()) {
    char* end = nullptr;
    const double w = std::strtod(prior_s.c_str(), &end);
    if (end == prior_s.c_str() || *end != '\0') return Fail("--refine-prior: expects a number, got '" + prior_s + "'");
    base.refine.prior_weight = w;  // range checked by StereoSlamOptions::Validate
  }
  for (const auto& [flag, text, field] : {std::tuple{"--template-fusion", &fusion_s, &base.templ.fuse_depth},
                                          std::tuple{"--fused-reference-depth", &fused_ref_s, &base.templ.fused_reference_depth},
                                          std::tuple{"--mosaic", &mosaic_s, &base.mosaic_enabled}}) {
    if (text->empty()) continue;
    if (*text != "on" && *text != "off") return Fail(std::string(flag) + ": expects on or off, got '" + *text + "'");
    *field = *text == "on";
  }
  for (const auto& [flag, text, field] : {std::tuple{"--fusion-truncation", &fusion_trunc_s, &base.templ.fusion_truncation},
                                          std::tuple{"--fusion-cap", &fusion_cap_s, &base.templ.fusion_weight_cap}}) {
    if (text->empty()) continue;
    char* end = nullptr;
    const double x = std::strtod(text->c_str(), &end);
    if (end == text->c_str() || *end != '\0') return Fail(std::string(flag) + ": expects a number, got '" + *text + "'");
    *field = x;  // range checked by StereoSlamOptions::Validate
  }
  if (keyframes != kUnset) base.tracking.relocalisation_keyframes = static_cast<int>(std::min(keyframes, 1LL << 20));
  StereoSlamOptions opt = StereoSlamOptions::ForVariant(*variant, base);

  ContextOptions copt;
  copt.backend = *backend;
  copt.num_threads = static_cast<int>(threads);
  auto ctx = Context::Create(copt);
  if (!ctx.ok()) return Fail(ctx.status().ToString());

  std::unique_ptr<FrameSource> source;
  if (!input.empty()) {
    auto fmt = io::ParseSequenceFormat(format_s);
    if (!fmt.ok()) return Fail("--format: " + fmt.status().message());
    auto reader = io::OpenSequence(input, *fmt, calibration);
    if (!reader.ok()) return Fail(reader.status().ToString());
    if ((*reader)->info().kind != io::SequenceKind::kStereo)
      return Fail(input + " is an RGB-D sequence; nrslam_stereo_slam needs stereo pairs (see nrslam_rgbd_fusion)");
    source = std::make_unique<ReaderSource>(std::move(reader).value());
  } else {
    sim::TissueSceneOptions so;
    so.seed = static_cast<std::uint64_t>(sim_seed);
    auto traj = sim::ParseTrajectory(sim_traj);
    if (!traj.ok()) return Fail("--sim-trajectory: " + traj.status().message());
    so.trajectory = *traj;
    so.breathing = so.heartbeat = so.tool = false;
    std::stringstream ss(sim_def);
    std::string item;
    while (std::getline(ss, item, ',')) {
      if (item == "breathing") so.breathing = true;
      else if (item == "heartbeat") so.heartbeat = true;
      else if (item == "tool") so.tool = true;
      else if (item != "none") return Fail("--sim-deformation: unknown mode '" + item + "' (breathing, heartbeat, tool, none)");
    }
    auto cpu = Context::Cpu(static_cast<int>(threads));
    auto scene = sim::TissueScene::Create(cpu, so);
    if (!scene.ok()) return Fail(scene.status().ToString());
    source = std::make_unique<SimSource>(std::move(scene).value(), static_cast<int>(sim_frames),
                                         "rendered tissue scene (" + sim_def + ", " + sim_traj + ", seed " +
                                             std::to_string(sim_seed) + ")");
  }
  int frames = source->num_frames();
  if (max_frames >= 0) frames = std::min<long long>(frames, max_frames);
  if (frames < 1) return Fail("no frames to process");

  auto slam = StereoSlam::Create(*ctx, source->rig(), opt);
  if (!slam.ok()) return Fail(slam.status().ToString());
  auto evaluator = SlamEvaluator::Create(source->rig().left);
  if (!evaluator.ok()) return Fail(evaluator.status().ToString());

  std::error_code ec;
  std::filesystem::create_directories(out, ec);
  if (ec) return Fail(out + ": cannot create: " + ec.message());
  {
    std::filesystem::create_directories(out + "/renders", ec);
    if (ec) return Fail(out + "/renders: cannot create: " + ec.message());
  }
  std::ofstream csv(out + "/frames.csv");
  if (!csv) return Fail(out + "/frames.csv: cannot write");
  csv << "index,timestamp,status,ms,matches,inliers,nodes,refine_initial_cost,refine_final_cost,error_mm,points_in_view,"
         "position_error_mm,reason,reference,relocalised\n";

  if (!quiet)
    std::cerr << "nrslam_stereo_slam: " << source->description() << ", " << frames << " frames, variant "
              << ToString(opt.variant()) << ", backend " << ctx->device_name() << "\n";
  std::vector<io::TimedPose> trajectory;
  std::vector<double> ms;
  std::map<std::string, std::vector<double>> stage_ms;
  std::map<std::string, int> status_counts{{"ok", 0}, {"degraded", 0}, {"lost", 0}};
  bool any_cuda_stage = false, any_gt = false;
  int relocalised_frames = 0;
  const auto wall0 = std::chrono::steady_clock::now();
  for (int i = 0; i < frames; ++i) {
    auto frame = source->Read(i);
    if (!frame.ok()) return Fail("frame " + std::to_string(i) + ": " + frame.status().ToString());
    const auto t0 = std::chrono::steady_clock::now();
    if (i >= blank_first && i <= blank_last) {
      frame->left = cv::Mat::zeros(frame->left.size(), frame->left.type());
      frame->right = cv::Mat::zeros(frame->right.size(), frame->right.type());
    }
    auto r = slam->Process(frame->left, frame->right, frame->timestamp);
    const double process_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count();
    if (!r.ok()) return Fail("frame " + std::to_string(i) + ": " + r.status().ToString());
    ms.push_back(process_ms);
    for (const auto& st : r->timings) {
      stage_ms[st.stage].push_back(st.ms);
      any_cuda_stage = any_cuda_stage || st.backend == BackendKind::kCuda;
    }
    ++status_counts[std::string(ToString(r->status))];
    trajectory.push_back({frame->timestamp, r->T_world_camera});
    SlamFrameError fe;
    fe.index = i;
    if (!frame->gt_canonical.empty() || frame->gt_T_world_camera) {
      auto e = evaluator->AddFrame(*slam, *r, *frame);
      if (!e.ok()) return Fail("frame " + std::to_string(i) + ": " + e.status().ToString());
      fe = *e;
      any_gt = true;
    }
    if (render_every > 0 && i % render_every == 0 && slam->mosaic() && slam->initialised()) {
      auto img = slam->mosaic()->Render(source->rig().left, r->T_world_camera, &slam->graph(), &slam->node_displacements());
      if (!img.ok()) return Fail("render of frame " + std::to_string(i) + ": " + img.status().ToString());
      cv::Mat side;
      cv::hconcat(frame->left, img->color_bgr8, side);
      char name[64];
      std::snprintf(name, sizeof name, "/renders/frame_%06d.png", i);
      if (!cv::imwrite(out + name, side)) return Fail(out + name + ": cannot write");
    }
    csv << i << "," << Num(frame->timestamp) << "," << ToString(r->status) << "," << Num(process_ms) << ","
        << r->matches.size() << "," << r->num_inliers << "," << r->num_nodes << "," << Num(r->refine.initial_cost) << ","
        << Num(r->refine.final_cost) << "," << Num(fe.mean_mm) << "," << fe.points_in_view << ","
        << Num(fe.position_error_mm) << ",\"" << JsonEscape(r->reason) << "\"," << r->reference_index << ","
        << (r->relocalised ? 1 : 0) << "\n";
    relocalised_frames += r->relocalised;
    if (!quiet) {
      const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - wall0).count();
      const int done = i + 1, bar = 30, filled = done * bar / frames;
      std::cerr << "\r[" << std::string(filled, '#') << std::string(bar - filled, ' ') << "] " << done << "/" << frames
                << "  " << Num(done / std::max(wall, 1e-9)) << " fps  " << ToString(r->status) << "        " << std::flush;
    }
  }
  if (!quiet) std::cerr << "\n";

  Status s = io::WriteTumTrajectory(out + "/trajectory.txt", trajectory);
  if (!s.ok()) return Fail(s.ToString());
  std::size_t mosaic_points = 0;
  if (const TemplateMap* m = slam->mosaic()) {
    mosaic_points = m->size();
    s = m->ExportPly(out + "/mosaic.ply");
    if (!s.ok()) return Fail(s.ToString());
    auto fin = m->Render(source->rig().left, trajectory.back().T_world_camera, &slam->graph(), &slam->node_displacements());
    if (!fin.ok()) return Fail(fin.status().ToString());
    if (!cv::imwrite(out + "/renders/final_camera.png", fin->color_bgr8)) return Fail(out + "/renders/final_camera.png: cannot write");
    // Overview: 40 mm behind the first camera, same intrinsics, undeformed template.
    const SE3 T_world_view = trajectory.front().T_world_camera * SE3(Eigen::Quaterniond::Identity(), Eigen::Vector3d(0, 0, -0.04));
    auto ov = m->Render(source->rig().left, T_world_view);
    if (!ov.ok()) return Fail(ov.status().ToString());
    if (!cv::imwrite(out + "/renders/overview.png", ov->color_bgr8)) return Fail(out + "/renders/overview.png: cannot write");
    s = m->ExportMeshPly(out + "/mosaic_mesh.ply", source->rig().left, T_world_view);
    if (!s.ok()) return Fail(s.ToString());
  }

  const double mean_ms = std::accumulate(ms.begin(), ms.end(), 0.0) / static_cast<double>(ms.size());
  std::ostringstream j;
  j << "{\n  \"program\": \"nrslam_stereo_slam\",\n  \"input\": \"" << JsonEscape(source->description()) << "\",\n"
    << "  \"frames\": " << frames << ",\n"
    << "  \"ms_per_frame\": {\"mean\": " << Num(mean_ms) << ", \"median\": " << Num(Median(ms)) << "},\n"
    << "  \"ms_per_stage\": {";
  bool first = true;
  for (const auto& [stage, v] : stage_ms) {
    j << (first ? "" : ", ") << "\"" << stage << "\": {\"mean\": "
      << Num(std::accumulate(v.begin(), v.end(), 0.0) / static_cast<double>(v.size())) << ", \"median\": " << Num(Median(v))
      << ", \"frames\": " << v.size() << "}";
    first = false;
  }
  j << "},\n  \"status_counts\": {\"ok\": " << status_counts["ok"] << ", \"degraded\": " << status_counts["degraded"]
    << ", \"lost\": " << status_counts["lost"] << "},\n"
    << "  \"relocalised_frames\": " << relocalised_frames << ",\n"
    << "  \"backend\": \"" << ToString(ctx->backend()) << "\",\n"
    << "  \"device\": \"" << JsonEscape(ctx->device_name()) << "\",\n"
    << "  \"stages_on_device\": " << (any_cuda_stage ? "true" : "false") << ",\n"
    << "  \"template_points\": " << slam->template_points().size() << ",\n"
    << "  \"mosaic_points\": " << mosaic_points << ",\n"
    << "  \"nodes\": " << (slam->initialised() ? slam->graph().num_nodes() : 0) << ",\n"
    << "  \"options\": " << OptionsJson(opt, preset, *ctx);
  if (any_gt) {
    const SlamErrorStats e = evaluator->PointErrors();
    j << ",\n  \"tracking_error_mm\": {\"mean\": " << Num(e.mean_mm) << ", \"median\": " << Num(e.median_mm)
      << ", \"p95\": " << Num(e.p95_mm) << ", \"samples\": " << e.samples << "}";
    const SlamErrorStats me = evaluator->MosaicPointErrors();
    if (me.samples > 0) {
      j << ",\n  \"mosaic_tracking_error_mm\": {\"mean\": " << Num(me.mean_mm) << ", \"median\": " << Num(me.median_mm)
        << ", \"p95\": " << Num(me.p95_mm) << ", \"samples\": " << me.samples << "}";
      std::printf("tracking error (mosaic points in view, every 16th): mean %.3f mm, median %.3f mm, p95 %.3f mm (%zu samples)\n",
                  me.mean_mm, me.median_mm, me.p95_mm, me.samples);
    }
    auto ate = evaluator->AteMm();
    j << ",\n  \"ate_mm\": " << (ate ? Num(*ate) : "null");
    const PointCloud surface = source->CanonicalSurface();
    if (!surface.empty() && slam->mosaic()) {
      auto pc = slam->mosaic()->ToPointCloud();
      if (!pc.ok()) return Fail(pc.status().ToString());
      auto se = PointToSurfaceError(pc->positions, surface.positions);
      if (!se.ok()) return Fail(se.status().ToString());
      j << ",\n  \"mosaic_surface_error_mm\": {\"mean\": " << Num(se->mean_mm) << ", \"median\": " << Num(se->median_mm)
        << ", \"p95\": " << Num(se->p95_mm) << ", \"rms\": " << Num(se->rms_mm) << ", \"points\": " << se->points
        << ", \"beyond_5mm\": " << se->beyond << "}";
      std::printf("mosaic surface error (canonical points vs the true surface): mean %.3f mm, median %.3f mm, p95 %.3f mm\n",
                  se->mean_mm, se->median_mm, se->p95_mm);
    }
    std::printf("tracking error (template points in view): mean %.3f mm, median %.3f mm, p95 %.3f mm (%zu samples)\n",
                e.mean_mm, e.median_mm, e.p95_mm, e.samples);
    if (ate) std::printf("camera trajectory error (ATE, RMS): %.3f mm\n", *ate);
  }
  j << "\n}\n";
  std::ofstream js(out + "/summary.json");
  js << j.str();
  if (!js) return Fail(out + "/summary.json: write failed");
  std::printf("frames %d: ok %d, degraded %d, lost %d; process() %.1f ms/frame mean, %.1f median\n", frames,
              status_counts["ok"], status_counts["degraded"], status_counts["lost"], mean_ms, Median(ms));
  std::printf("wrote %s/trajectory.txt, summary.json, frames.csv, mosaic.ply (%zu points), renders/\n", out.c_str(),
              mosaic_points);
  return 0;
}
