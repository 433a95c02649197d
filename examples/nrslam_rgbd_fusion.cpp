// nrslam_rgbd_fusion: non-rigid RGB-D (+ thermal) volumetric fusion (VolumetricFusion) of a
// recorded sequence, or of the renderer's casting scene made in memory.
//
//   nrslam_rgbd_fusion [--input DIR] [--format auto|nrslam|tum|redwood] [--backend auto|cpu|cuda]
//                      [--out DIR] [--max-frames N] [--first-frame I] [--voxel-size M]
//                      [--preset default|fast|rigid] [--solver auto|gn-pcg|ceres]
//                      [--temperature auto|thermal|model|off] [--temperature-memory N]
//                      [--max-depth M] [--threads N]
//                      [--compare-rigid] [--quiet]
//                      [--sim-frames N] [--sim-last F] [--sim-width W] [--sim-height H]
//
// Input formats: the nrslam RGB-D format (what nrslam_sim writes for the casting scene), TUM
// (rgb/, depth/, scale 5000) and Redwood / Open3D (color/, depth/ in mm); detected from the folder.
// Without --input the casting scene is rendered in memory: frames sim-last - sim-frames + 1 ..
// sim-last of a pour (default 20 frames ending at frame 150, 640 x 480), with its GT.
//
// Writes to --out (default out/rgbd_fusion):
//   mesh.ply           canonical mesh (world frame of the first camera, metres), colours and a
//                      `temperature` vertex property when the temperature is known
//   mesh_deformed.ply  the same mesh deformed to the last frame (world frame)
//   summary.json       frames, ms per frame and per stage (with the backend each ran on), backend,
//                      and with gt/canonical_surface.ply: surface_rms_voxels, surface_rms_mm,
//                      accuracy / completeness (both ways), temperature_error_pct;
//                      with --compare-rigid: the non-rigid mesh against a rigid (ICP) fusion and,
//                      when the input has poses, against a fusion with those poses
//   frames.csv         per frame: stage times, ICP, association, anchors, solver, nodes
//   trajectory.txt     TUM lines of the estimated T_world_camera
//   renders/           mesh_color.png and mesh_temperature.png (canonical mesh from the first
//                      camera), last_frame.png (input colour | deformed mesh from the last camera)
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <iostream>
#include <limits>
#include <map>
#include <numeric>
#include <sstream>
#include <string>
#include <vector>

#include <sys/resource.h>

#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "example_json.hpp"
#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"
#include "nrslam/io/visualize.hpp"
#include "nrslam/sim/casting_scene.hpp"
#include "nrslam/volumetric/volumetric_fusion.hpp"

using namespace nrslam;

namespace {

void Usage() {
  std::cerr << "usage: nrslam_rgbd_fusion [--input DIR] [--format auto|nrslam|tum|redwood] [--backend auto|cpu|cuda]\n"
               "                          [--out DIR] [--max-frames N] [--first-frame I] [--voxel-size M]\n"
               "                          [--preset default|fast|rigid] [--solver auto|gn-pcg|ceres]\n"
               "                          [--temperature auto|thermal|model|off] [--temperature-memory N]\n"
               "                          [--max-depth M] [--threads N]\n"
               "                          [--compare-rigid] [--quiet]\n"
               "                          [--sim-frames N] [--sim-last F] [--sim-width W] [--sim-height H]\n"
               "  without --input: renders the casting scene in memory (20 frames ending at frame 150, 640x480)\n";
}

int Fail(const std::string& what) {
  std::cerr << "nrslam_rgbd_fusion: " << what << "\n";
  return 1;
}

using examples::JsonEscape;
using examples::Median;
using examples::Num;
// CPU time of this process (all threads), ms.
double ProcessCpuMs() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return (u.ru_utime.tv_sec + u.ru_stime.tv_sec) * 1e3 + (u.ru_utime.tv_usec + u.ru_stime.tv_usec) * 1e-3;
}

double Mean(const std::vector<double>& v) {
  return v.empty() ? 0 : std::accumulate(v.begin(), v.end(), 0.0) / static_cast<double>(v.size());
}

// Frames from a reader or from the renderer.
class FrameSource {
 public:
  virtual ~FrameSource() = default;
  virtual int num_frames() const = 0;
  virtual const CameraIntrinsics& intrinsics() const = 0;
  virtual Expected<io::Frame> Read(int i) = 0;
  virtual std::string description() const = 0;
  virtual bool has_thermal() const = 0;
  virtual bool casting() const = 0;  // a casting sequence (nrslam format / renderer): temperature model applies
  // gt/canonical_surface.ply (the configuration of the source's last frame), else empty.
  virtual PointCloud CanonicalSurface() const = 0;
};

class ReaderSource final : public FrameSource {
 public:
  explicit ReaderSource(std::unique_ptr<io::SequenceReader> r) : r_(std::move(r)) {}
  int num_frames() const override { return r_->info().num_frames; }
  const CameraIntrinsics& intrinsics() const override { return r_->info().intrinsics; }
  Expected<io::Frame> Read(int i) override { return r_->Read(i); }
  std::string description() const override {
    return r_->info().path + " (" + std::string(io::ToString(r_->info().format)) + ")";
  }
  bool has_thermal() const override { return r_->info().has_thermal; }
  bool casting() const override { return r_->info().format == io::SequenceFormat::kNrslam; }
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
  SimSource(sim::CastingScene s, int first, int n) : s_(std::move(s)), first_(first), n_(n) {}
  int num_frames() const override { return n_; }
  const CameraIntrinsics& intrinsics() const override { return s_.intrinsics(); }
  Expected<io::Frame> Read(int i) override {
    auto f = s_.Render(first_ + i);
    if (f.ok()) f->index = i;
    return f;
  }
  std::string description() const override {
    return "rendered casting scene, frames " + std::to_string(first_) + ".." + std::to_string(first_ + n_ - 1);
  }
  bool has_thermal() const override { return true; }
  bool casting() const override { return true; }
  PointCloud CanonicalSurface() const override { return s_.CanonicalSurface(); }

 private:
  sim::CastingScene s_;
  int first_, n_;
};

// ---- a small z-buffer rasteriser for the renders ---------------------------------------------

struct Raster {
  cv::Mat color;   // CV_8UC3, shaded vertex colours
  cv::Mat value;   // CV_32FC1, interpolated scalar (NaN = background)
};

Raster RenderMesh(const TriangleMesh& mesh, const CameraIntrinsics& K, const SE3& T_world_camera,
                  const std::vector<float>* scalar) {
  Raster out;
  out.color = cv::Mat(K.height, K.width, CV_8UC3, cv::Scalar(40, 40, 40));
  out.value = cv::Mat(K.height, K.width, CV_32FC1, cv::Scalar(std::numeric_limits<float>::quiet_NaN()));
  cv::Mat zbuf(K.height, K.width, CV_32FC1, cv::Scalar(std::numeric_limits<float>::infinity()));
  const SE3 Tcw = T_world_camera.inverse();
  const Eigen::Matrix3f R = Tcw.rotation_matrix().cast<float>();
  const Eigen::Vector3f t = Tcw.translation().cast<float>();
  std::vector<Eigen::Vector3f> pc(mesh.num_vertices());
  for (std::size_t i = 0; i < pc.size(); ++i) pc[i] = R * mesh.positions[i] + t;
  const Eigen::Vector3f light = Eigen::Vector3f(0.3f, -0.5f, -1.0f).normalized();
  for (const auto& tri : mesh.triangles) {
    const Eigen::Vector3f& a = pc[tri[0]];
    const Eigen::Vector3f& b = pc[tri[1]];
    const Eigen::Vector3f& c = pc[tri[2]];
    if (a.z() <= 1e-3f || b.z() <= 1e-3f || c.z() <= 1e-3f) continue;
    auto proj = [&](const Eigen::Vector3f& p) {
      return Eigen::Vector2f(static_cast<float>(K.fx * p.x() / p.z() + K.cx), static_cast<float>(K.fy * p.y() / p.z() + K.cy));
    };
    const Eigen::Vector2f pa = proj(a), pb = proj(b), pcc = proj(c);
    const float area = (pb - pa).x() * (pcc - pa).y() - (pb - pa).y() * (pcc - pa).x();
    if (std::abs(area) < 1e-9f) continue;
    const int u0 = std::max(0, static_cast<int>(std::floor(std::min({pa.x(), pb.x(), pcc.x()}))));
    const int u1 = std::min(K.width - 1, static_cast<int>(std::ceil(std::max({pa.x(), pb.x(), pcc.x()}))));
    const int v0 = std::max(0, static_cast<int>(std::floor(std::min({pa.y(), pb.y(), pcc.y()}))));
    const int v1 = std::min(K.height - 1, static_cast<int>(std::ceil(std::max({pa.y(), pb.y(), pcc.y()}))));
    if (u0 > u1 || v0 > v1) continue;
    Eigen::Vector3f n = (b - a).cross(c - a);
    if (n.norm() < 1e-12f) continue;
    n.normalize();
    if (n.dot(a) > 0) n = -n;
    const float shade = 0.35f + 0.65f * std::abs(n.dot(light));
    for (int v = v0; v <= v1; ++v)
      for (int u = u0; u <= u1; ++u) {
        const Eigen::Vector2f p(static_cast<float>(u), static_cast<float>(v));
        const float w0 = ((pb - p).x() * (pcc - p).y() - (pb - p).y() * (pcc - p).x()) / area;
        const float w1 = ((pcc - p).x() * (pa - p).y() - (pcc - p).y() * (pa - p).x()) / area;
        const float w2 = 1.f - w0 - w1;
        if (w0 < 0 || w1 < 0 || w2 < 0) continue;
        const float z = w0 * a.z() + w1 * b.z() + w2 * c.z();
        float& zb = zbuf.at<float>(v, u);
        if (z >= zb) continue;
        zb = z;
        Eigen::Vector3f col(200, 200, 200);
        if (!mesh.colors.empty()) {
          auto cv = [&](int k) {
            return Eigen::Vector3f(mesh.colors[k].r, mesh.colors[k].g, mesh.colors[k].b);
          };
          col = w0 * cv(tri[0]) + w1 * cv(tri[1]) + w2 * cv(tri[2]);
        }
        col *= shade;
        out.color.at<cv::Vec3b>(v, u) = cv::Vec3b(cv::saturate_cast<uchar>(col.z()), cv::saturate_cast<uchar>(col.y()),
                                                  cv::saturate_cast<uchar>(col.x()));
        if (scalar)
          out.value.at<float>(v, u) = w0 * (*scalar)[tri[0]] + w1 * (*scalar)[tri[1]] + w2 * (*scalar)[tri[2]];
      }
  }
  return out;
}

std::string DistJson(const DistanceStats& d) {
  std::ostringstream j;
  j << "{\"rms_mm\": " << Num(d.rms_mm) << ", \"mean_mm\": " << Num(d.mean_mm) << ", \"median_mm\": " << Num(d.median_mm)
    << ", \"p90_mm\": " << Num(d.p90_mm) << ", \"points\": " << d.points << ", \"beyond\": " << d.beyond << "}";
  return j.str();
}

std::string ComparisonJson(const SurfaceComparison& c) {
  std::ostringstream j;
  j << "{\"accuracy\": " << DistJson(c.accuracy) << ", \"completeness\": " << DistJson(c.completeness)
    << ", \"completeness_fraction_within_2mm\": " << Num(c.completeness_fraction) << "}";
  return j.str();
}

}  // namespace

int main(int argc, char** argv) {
  std::string input, format_s = "auto", out = "out/rgbd_fusion", backend_s = "auto", preset = "default", solver_s = "auto",
              temp_s = "auto";
  long long max_frames = -1, first_frame = 0, threads = 0, sim_frames = 20, sim_last = 150, sim_w = 640, sim_h = 480;
  double voxel = 0, max_depth = 0, temp_memory = 0;
  bool temp_memory_given = false;
  bool quiet = false, compare_rigid = false;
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
    if (a == "--compare-rigid") {
      compare_rigid = true;
      continue;
    }
    if (i + 1 >= argc) {
      std::cerr << "nrslam_rgbd_fusion: " << a << " needs a value\n";
      Usage();
      return 2;
    }
    const std::string v = argv[++i];
    long long* num = nullptr;
    double* real = nullptr;
    if (a == "--input") input = v;
    else if (a == "--format") format_s = v;
    else if (a == "--out") out = v;
    else if (a == "--backend") backend_s = v;
    else if (a == "--preset") preset = v;
    else if (a == "--solver") solver_s = v;
    else if (a == "--temperature") temp_s = v;
    else if (a == "--max-frames") num = &max_frames;
    else if (a == "--first-frame") num = &first_frame;
    else if (a == "--threads") num = &threads;
    else if (a == "--sim-frames") num = &sim_frames;
    else if (a == "--sim-last") num = &sim_last;
    else if (a == "--sim-width") num = &sim_w;
    else if (a == "--sim-height") num = &sim_h;
    else if (a == "--voxel-size") real = &voxel;
    else if (a == "--max-depth") real = &max_depth;
    else if (a == "--temperature-memory") {
      real = &temp_memory;
      temp_memory_given = true;
    }
    else {
      std::cerr << "nrslam_rgbd_fusion: unknown option " << a << "\n";
      Usage();
      return 2;
    }
    try {
      std::size_t pos = v.size();
      if (num) *num = std::stoll(v, &pos);
      if (real) *real = std::stod(v, &pos);
      if (pos != v.size()) throw 0;
    } catch (...) {
      std::cerr << "nrslam_rgbd_fusion: " << a << " expects a number, got '" << v << "'\n";
      return 2;
    }
  }
  if (sim_frames < 1 || sim_last < sim_frames - 1 || threads < 0 || first_frame < 0 || sim_w < 16 || sim_h < 16)
    return Fail("--sim-frames >= 1, --sim-last >= sim-frames - 1, --sim-width/height >= 16, --threads/--first-frame >= 0");
  auto backend = ParseBackendKind(backend_s);
  if (!backend.ok()) return Fail("--backend: " + backend.status().message());

  ContextOptions copt;
  copt.backend = *backend;
  copt.num_threads = static_cast<int>(threads);
  auto ctx = Context::Create(copt);
  if (!ctx.ok()) return Fail(ctx.status().ToString());

  std::unique_ptr<FrameSource> source;
  if (!input.empty()) {
    auto fmt = io::ParseSequenceFormat(format_s);
    if (!fmt.ok()) return Fail("--format: " + fmt.status().message());
    auto reader = io::OpenSequence(input, *fmt);
    if (!reader.ok()) return Fail(reader.status().ToString());
    if ((*reader)->info().kind != io::SequenceKind::kRgbd)
      return Fail(input + " is a stereo sequence; nrslam_rgbd_fusion needs RGB-D (see nrslam_stereo_slam)");
    source = std::make_unique<ReaderSource>(std::move(reader).value());
  } else {
    sim::CastingSceneOptions so;
    so.width = static_cast<int>(sim_w);
    so.height = static_cast<int>(sim_h);
    so.focal_px = 525.0 * sim_w / 640.0;
    auto scene = sim::CastingScene::Create(Context::Cpu(static_cast<int>(threads)), so, static_cast<int>(sim_last));
    if (!scene.ok()) return Fail(scene.status().ToString());
    source = std::make_unique<SimSource>(std::move(scene).value(), static_cast<int>(sim_last - sim_frames + 1),
                                         static_cast<int>(sim_frames));
  }
  const int total = source->num_frames();
  if (first_frame >= total) return Fail("--first-frame " + std::to_string(first_frame) + " >= frames in the input");
  int frames = total - static_cast<int>(first_frame);
  if (max_frames >= 0) frames = std::min<long long>(frames, max_frames);
  if (frames < 1) return Fail("no frames to process");
  const bool reaches_last = first_frame + frames == total;

  VolumetricFusionOptions opt = voxel > 0 ? VolumetricFusionOptions::ForVoxelSize(voxel) : VolumetricFusionOptions::Default();
  if (preset == "fast") {
    const VolumetricFusionOptions f = VolumetricFusionOptions::Fast();
    opt.solver.method = f.solver.method;
    opt.max_samples = f.max_samples;
    opt.keyframes.max_keyframes = f.keyframes.max_keyframes;
  } else if (preset == "rigid") {
    opt = VolumetricFusionOptions::Rigid(opt);
  } else if (preset != "default") {
    return Fail("--preset: unknown preset '" + preset + "' (default, fast, rigid)");
  }
  if (solver_s == "gn-pcg") opt.solver.method = NonRigidMethod::kGaussNewtonPcg;
  else if (solver_s == "ceres") opt.solver.method = NonRigidMethod::kCeres;
  else if (solver_s != "auto") return Fail("--solver: unknown solver '" + solver_s + "' (auto, gn-pcg, ceres)");
  if (max_depth > 0) opt.max_depth = max_depth;
  if (temp_memory_given) {
    if (!(temp_memory > 0) || !std::isfinite(temp_memory)) return Fail("--temperature-memory must be > 0 and finite");
    opt.channel_max_weight = static_cast<float>(temp_memory);
  }
  std::string temp_source;
  if (temp_s == "auto") {
    opt.temperature = source->has_thermal() || source->casting();
    temp_source = source->has_thermal() ? "thermal" : (source->casting() ? "model" : "none");
  } else if (temp_s == "thermal") {
    if (!source->has_thermal()) return Fail("--temperature thermal: the input has no thermal/ images");
    opt.temperature = true;
    temp_source = "thermal";
  } else if (temp_s == "model") {
    opt.temperature = true;
    temp_source = "model";
  } else if (temp_s == "off") {
    opt.temperature = false;
    temp_source = "none";
  } else {
    return Fail("--temperature: unknown value '" + temp_s + "' (auto, thermal, model, off)");
  }
  const bool use_thermal = temp_source == "thermal";

  auto first = source->Read(static_cast<int>(first_frame));
  if (!first.ok()) return Fail("frame " + std::to_string(first_frame) + ": " + first.status().ToString());
  const SE3 T0 = first->gt_T_world_camera.value_or(SE3());
  auto fusion = VolumetricFusion::Create(*ctx, source->intrinsics(), opt, T0);
  if (!fusion.ok()) return Fail(fusion.status().ToString());
  std::optional<VolumetricFusion> rigid;
  std::optional<TsdfVolume> posed;  // rigid fusion with the input's poses
  std::vector<SE3> input_poses;
  if (compare_rigid && opt.nonrigid) {
    auto r = VolumetricFusion::Create(*ctx, source->intrinsics(), VolumetricFusionOptions::Rigid(opt), T0);
    if (!r.ok()) return Fail(r.status().ToString());
    rigid.emplace(std::move(r).value());
  }

  std::error_code ec;
  std::filesystem::create_directories(out + "/renders", ec);
  if (ec) return Fail(out + "/renders: cannot create: " + ec.message());
  std::ofstream csv(out + "/frames.csv");
  if (!csv) return Fail(out + "/frames.csv: cannot write");
  csv << "index,timestamp,fused,ms,icp_inliers,icp_rms_mm,samples,kept,anchors,solve_iterations,initial_cost,final_cost,"
         "nodes,inserted,mesh_vertices,voxels_updated,reason\n";
  if (!quiet)
    std::cerr << "nrslam_rgbd_fusion: " << source->description() << ", " << frames << " frames, "
              << (opt.nonrigid ? "non-rigid" : "rigid") << ", voxel " << opt.voxel_size * 1e3 << " mm, temperature "
              << temp_source << ", backend " << ctx->device_name() << "\n";

  std::vector<double> ms, cpu_ms;
  std::map<std::string, std::vector<double>> stage_ms;
  std::map<std::string, std::string> stage_backend;
  std::vector<io::TimedPose> trajectory;
  std::string solver_method;
  int fused = 0;
  cv::Mat last_color;
  const auto wall0 = std::chrono::steady_clock::now();
  for (int i = 0; i < frames; ++i) {
    const int idx = static_cast<int>(first_frame) + i;
    auto frame = i == 0 ? std::move(first) : source->Read(idx);
    if (!frame.ok()) return Fail("frame " + std::to_string(idx) + ": " + frame.status().ToString());
    FusionFrame ff;
    ff.depth = frame->depth;
    ff.color = frame->color;
    if (use_thermal) ff.thermal = frame->thermal;
    ff.timestamp = frame->timestamp;
    const double c0 = ProcessCpuMs();
    auto r = fusion->Process(ff);
    cpu_ms.push_back(ProcessCpuMs() - c0);
    if (!r.ok()) return Fail("frame " + std::to_string(idx) + ": " + r.status().ToString());
    if (rigid) {
      auto rr = rigid->Process(ff);
      if (!rr.ok()) return Fail("frame " + std::to_string(idx) + " (rigid comparison): " + rr.status().ToString());
    }
    if (frame->gt_T_world_camera) input_poses.push_back(*frame->gt_T_world_camera);
    last_color = frame->color;
    ms.push_back(r->total_ms);
    for (const auto& st : r->timings) {
      stage_ms[st.stage].push_back(st.ms);
      stage_backend[st.stage] = std::string(ToString(st.backend));
    }
    if (r->solved) solver_method = r->solve.method;
    fused += r->fused;
    trajectory.push_back({frame->timestamp, r->T_world_camera});
    csv << idx << "," << Num(frame->timestamp) << "," << (r->fused ? 1 : 0) << "," << Num(r->total_ms) << ","
        << r->icp.inliers << "," << Num(r->icp.rms * 1e3) << "," << r->samples << "," << r->association.kept << ","
        << r->anchors << "," << r->optimisation_steps << "," << Num(r->solve.initial_cost) << ","
        << Num(r->solve.final_cost) << "," << r->nodes << "," << r->inserted.inserted << "," << r->mesh_vertices << ","
        << r->integration.voxels_updated << ",\"" << JsonEscape(r->reason) << "\"\n";
    if (!quiet) {
      const double wall = std::chrono::duration<double>(std::chrono::steady_clock::now() - wall0).count();
      const int done = i + 1, bar = 30, filled = done * bar / frames;
      std::cerr << "\r[" << std::string(filled, '#') << std::string(bar - filled, ' ') << "] " << done << "/" << frames
                << "  " << Num(r->total_ms) << " ms/frame  " << Num(done / std::max(wall, 1e-9)) << " fps  nodes "
                << r->nodes << (r->fused ? "" : "  (not fused)") << "      " << std::flush;
    }
  }
  if (!quiet) std::cerr << "\n";

  auto canonical = fusion->CanonicalMesh();
  if (!canonical.ok()) return Fail(canonical.status().ToString());
  auto deformed = fusion->Deform(*canonical);
  if (!deformed.ok()) return Fail(deformed.status().ToString());
  Status s = io::WriteMeshPly(out + "/mesh.ply", *canonical);
  if (!s.ok()) return Fail(s.ToString());
  s = io::WriteMeshPly(out + "/mesh_deformed.ply", *deformed);
  if (!s.ok()) return Fail(s.ToString());
  s = io::WriteTumTrajectory(out + "/trajectory.txt", trajectory);
  if (!s.ok()) return Fail(s.ToString());

  // Renders.
  const CameraIntrinsics& K = source->intrinsics();
  const auto tit = canonical->scalars.find("temperature");
  const std::vector<float>* temp = tit == canonical->scalars.end() ? nullptr : &tit->second;
  {
    Raster c = RenderMesh(*canonical, K, T0, temp);
    if (!cv::imwrite(out + "/renders/mesh_color.png", c.color)) return Fail(out + "/renders/mesh_color.png: cannot write");
    if (temp) {
      auto range = io::ValueRange(c.value);
      if (range.ok()) {
        float lo = range->first, hi = range->second;
        if (!(hi > lo)) hi = lo + 1;
        auto img = io::ColorizeWithBar(c.value, lo, hi, "temperature [C]");
        if (img.ok()) {
          s = io::WritePng(out + "/renders/mesh_temperature.png", *img);
          if (!s.ok()) return Fail(s.ToString());
        }
      }
    }
    Raster d = RenderMesh(*deformed, K, fusion->T_world_camera(), nullptr);
    cv::Mat side = d.color;
    if (!last_color.empty()) cv::hconcat(last_color, d.color, side);
    if (!cv::imwrite(out + "/renders/last_frame.png", side)) return Fail(out + "/renders/last_frame.png: cannot write");
  }

  std::ostringstream j;
  j << "{\n  \"program\": \"nrslam_rgbd_fusion\",\n  \"input\": \"" << JsonEscape(source->description()) << "\",\n"
    << "  \"frames\": " << frames << ",\n  \"first_frame\": " << first_frame << ",\n  \"frames_fused\": " << fused << ",\n"
    << "  \"mode\": \"" << (opt.nonrigid ? "nonrigid" : "rigid") << "\",\n"
    << "  \"voxel_size_m\": " << Num(opt.voxel_size) << ",\n"
    << "  \"node_spacing_m\": " << Num(opt.node_spacing()) << ",\n"
    << "  \"volume_dims\": [" << fusion->volume().options().dims[0] << ", " << fusion->volume().options().dims[1] << ", "
    << fusion->volume().options().dims[2] << "],\n"
    << "  \"temperature_source\": \"" << temp_source << "\",\n";
  if (opt.temperature)
    j << "  \"pouring_temperature_c\": " << Num(fusion->pouring_temperature_c()) << ",\n"
      << "  \"temperature_memory\": " << Num(opt.channel_max_weight) << ",\n";
  j << "  \"ms_per_frame\": {\"mean\": " << Num(Mean(ms)) << ", \"median\": " << Num(Median(ms))
    << ", \"mean_after_first\": " << Num(ms.size() > 1 ? Mean(std::vector<double>(ms.begin() + 1, ms.end())) : Mean(ms))
    << "},\n  \"cpu_ms_per_frame\": {\"mean\": " << Num(Mean(cpu_ms)) << ", \"median\": " << Num(Median(cpu_ms))
    << ", \"threads\": " << ctx->num_threads() << "},\n  \"ms_per_stage\": {";
  bool firstk = true;
  for (const auto& [stage, v] : stage_ms) {
    j << (firstk ? "" : ", ") << "\"" << stage << "\": {\"mean\": " << Num(Mean(v)) << ", \"median\": " << Num(Median(v))
      << ", \"frames\": " << v.size() << ", \"backend\": \"" << stage_backend[stage] << "\"}";
    firstk = false;
  }
  j << "},\n  \"backend\": \"" << ToString(ctx->backend()) << "\",\n"
    << "  \"device\": \"" << JsonEscape(ctx->device_name()) << "\",\n"
    << "  \"solver\": \"" << (solver_method.empty() ? "none" : solver_method) << "\",\n"
    << "  \"nodes\": " << fusion->field().num_nodes() << ",\n"
    << "  \"mesh\": {\"vertices\": " << canonical->num_vertices() << ", \"triangles\": " << canonical->num_triangles() << "}";

  if (static_cast<int>(input_poses.size()) == frames) {
    double ate = 0;
    for (int i = 0; i < frames; ++i)
      ate += (trajectory[i].T_world_camera.translation() - input_poses[i].translation()).squaredNorm();
    ate = std::sqrt(ate / frames) * 1e3;
    j << ",\n  \"trajectory_rms_vs_input_poses_mm\": " << Num(ate);
    std::printf("camera positions vs the input's poses: RMS %.3f mm\n", ate);
  }
  const PointCloud gt = source->CanonicalSurface();
  if (!gt.empty()) {
    if (!reaches_last) {
      std::cerr << "nrslam_rgbd_fusion: gt/canonical_surface.ply is the configuration of the input's last frame; the run "
                   "stops earlier, so no surface error is reported\n";
      j << ",\n  \"gt_note\": \"run stops before the input's last frame; gt/canonical_surface.ply not comparable\"";
    } else {
      auto cmp = CompareSurfaces(*deformed, gt);
      if (!cmp.ok()) return Fail(cmp.status().ToString());
      j << ",\n  \"surface_rms_mm\": " << Num(cmp->accuracy.rms_mm) << ",\n  \"surface_rms_voxels\": "
        << Num(cmp->accuracy.rms_mm * 1e-3 / opt.voxel_size) << ",\n  \"surface_vs_gt\": " << ComparisonJson(*cmp);
      std::printf("surface (deformed mesh vs gt/canonical_surface.ply): accuracy RMS %.3f mm = %.3f voxel (%zu vertices, "
                  "%zu beyond 5 mm); completeness RMS %.3f mm, %.1f %% of the GT within 2 mm\n",
                  cmp->accuracy.rms_mm, cmp->accuracy.rms_mm * 1e-3 / opt.voxel_size, cmp->accuracy.points,
                  cmp->accuracy.beyond, cmp->completeness.rms_mm, 100 * cmp->completeness_fraction);
      if (cmp->has_temperature) {
        j << ",\n  \"temperature_error_pct\": " << Num(cmp->temperature_error_pct) << ",\n  \"temperature_error_c\": {\"mean_abs\": "
          << Num(cmp->temperature_mean_abs_c) << ", \"rms\": " << Num(cmp->temperature_rms_c) << ", \"median_abs\": "
          << Num(cmp->temperature_median_abs_c) << ", \"p90_abs\": " << Num(cmp->temperature_p90_abs_c)
          << ", \"gt_range\": " << Num(cmp->temperature_range_c) << "}";
        std::printf("temperature: mean |error| %.2f C = %.2f %% of the GT range %.0f C (median %.2f C, p90 %.2f C)\n",
                    cmp->temperature_mean_abs_c, cmp->temperature_error_pct, cmp->temperature_range_c,
                    cmp->temperature_median_abs_c, cmp->temperature_p90_abs_c);
      }
    }
  }
  if (compare_rigid) {
    j << ",\n  \"rigid_comparison\": {";
    bool any = false;
    if (rigid) {
      auto rm = rigid->CanonicalMesh();
      if (!rm.ok()) return Fail(rm.status().ToString());
      s = io::WriteMeshPly(out + "/mesh_rigid.ply", *rm);
      if (!s.ok()) return Fail(s.ToString());
      auto cmp = CompareSurfaces(*canonical, rm->Vertices());
      if (!cmp.ok()) return Fail(cmp.status().ToString());
      j << "\"vs_rigid_icp_fusion\": " << ComparisonJson(*cmp);
      std::printf("non-rigid vs rigid (ICP) fusion: accuracy RMS %.3f mm, completeness RMS %.3f mm, %.1f %% within 2 mm\n",
                  cmp->accuracy.rms_mm, cmp->completeness.rms_mm, 100 * cmp->completeness_fraction);
      any = true;
    }
    if (compare_rigid && static_cast<int>(input_poses.size()) == frames) {
      // A rigid fusion with the input's poses (e.g. Redwood trajectory.log), identity warp.
      TsdfVolumeOptions vo;
      const auto& host = fusion->volume().options();
      vo = host;
      auto vol = TsdfVolume::Create(*ctx, vo);
      if (!vol.ok()) return Fail(vol.status().ToString());
      for (int i = 0; i < frames; ++i) {
        auto frame = source->Read(static_cast<int>(first_frame) + i);
        if (!frame.ok()) return Fail(frame.status().ToString());
        RgbdObservation o;
        o.depth = frame->depth.clone();
        for (int v = 0; v < o.depth.rows; ++v)
          for (int u = 0; u < o.depth.cols; ++u) {
            float& z = o.depth.at<float>(v, u);
            if (!(z >= opt.min_depth && z <= opt.max_depth)) z = 0;
          }
        o.color = frame->color;
        o.intrinsics = K;
        o.T_world_camera = input_poses[i];
        auto st = vol->Integrate(o);
        if (!st.ok()) return Fail(st.status().ToString());
      }
      MeshExtractionOptions mo;
      mo.min_weight = opt.mesh_min_weight;
      auto pm = vol->ExtractMesh(mo);
      if (!pm.ok()) return Fail(pm.status().ToString());
      s = io::WriteMeshPly(out + "/mesh_input_poses.ply", *pm);
      if (!s.ok()) return Fail(s.ToString());
      auto cmp = CompareSurfaces(*canonical, pm->Vertices());
      if (!cmp.ok()) return Fail(cmp.status().ToString());
      j << (any ? ", " : "") << "\"vs_fusion_with_input_poses\": " << ComparisonJson(*cmp);
      std::printf("non-rigid vs rigid fusion with the input's poses: accuracy RMS %.3f mm, completeness RMS %.3f mm, "
                  "%.1f %% within 2 mm\n",
                  cmp->accuracy.rms_mm, cmp->completeness.rms_mm, 100 * cmp->completeness_fraction);
    }
    j << "}";
  }
  j << "\n}\n";
  std::ofstream js(out + "/summary.json");
  js << j.str();
  if (!js) return Fail(out + "/summary.json: write failed");
  std::printf("frames %d (fused %d): %.1f ms/frame mean, %.1f median; %d nodes; mesh %zu vertices, %zu triangles\n", frames,
              fused, Mean(ms), Median(ms), fusion->field().num_nodes(), canonical->num_vertices(),
              canonical->num_triangles());
  std::printf("wrote %s/mesh.ply, mesh_deformed.ply, summary.json, frames.csv, trajectory.txt, renders/\n", out.c_str());
  return 0;
}
