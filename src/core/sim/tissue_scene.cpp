#include "nrslam/sim/tissue_scene.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <string>
#include <vector>

#include <opencv2/core.hpp>

#include "context_impl.hpp"
#include "sim/heightfield.hpp"
#include "sim/scene_common.hpp"
#include "sim/texture.hpp"
#include "validate.hpp"

namespace nrslam::sim {

namespace {

constexpr double kTwoPi = 6.283185307179586;
constexpr double kTexel = 0.00005;  // texture resolution, metres
constexpr double kCell = 0.0004;    // mesh cell, metres

struct Wave {
  double a, kx, ky, phase;
};
struct Bump {
  double a, x, y, sigma;
};

double Gauss2(double dx, double dy, double sigma) {
  return static_cast<double>(std::exp(static_cast<float>(-(dx * dx + dy * dy) / (2 * sigma * sigma))));
}

}  // namespace

struct TissueScene::Impl : public detail::HeightField {
  Context ctx;
  TissueSceneOptions o;
  StereoRig rig;
  detail::Domain domain;
  std::vector<Wave> waves;
  std::vector<Bump> bumps;
  double curvature = 3.0;  // 1/m: the organ bulges towards the camera
  cv::Mat albedo;
  std::vector<std::uint8_t> seen;  // per mesh cell
  detail::Hits hits[2], blur_hits;  // reused between frames
  SE3 T_world_scene;
  // Deformation centres, scene plane, metres.
  Eigen::Vector2d breath_c{0.005, -0.003}, heart_c{-0.018, 0.010}, tool_c{0.010, 0.006};

  // Transcendentals in float: their error (< 1e-9 m on heights of a few mm) is far below the
  // float storage of the ground truth, and they cost a third of the double versions.
  double Canonical(double x, double y, double* gx, double* gy) const {
    double z = -curvature * (x * x + y * y);
    *gx = -2 * curvature * x;
    *gy = -2 * curvature * y;
    for (const Wave& w : waves) {
      const float arg = static_cast<float>(w.kx * x + w.ky * y + w.phase);
      z += w.a * static_cast<double>(std::sin(arg));
      const double c = w.a * static_cast<double>(std::cos(arg));
      *gx += c * w.kx;
      *gy += c * w.ky;
    }
    for (const Bump& b : bumps) {
      const double dx = x - b.x, dy = y - b.y;
      const double e = b.a * static_cast<double>(std::exp(static_cast<float>(-(dx * dx + dy * dy) / (2 * b.sigma * b.sigma))));
      z += e;
      *gx -= e * dx / (b.sigma * b.sigma);
      *gy -= e * dy / (b.sigma * b.sigma);
    }
    return z;
  }

  // Time profiles of the deformation modes (amplitudes in metres, signed).
  struct Amplitudes {
    double breathing = 0, heartbeat = 0, tool = 0;
  };
  Amplitudes AmplitudesAt(double t) const {
    Amplitudes a;
    if (o.breathing) a.breathing = o.breathing_amplitude_m * (0.5 - 0.5 * std::cos(kTwoPi * o.breathing_frequency_hz * t));
    if (o.heartbeat) {
      const double s = 0.5 - 0.5 * std::cos(kTwoPi * o.heartbeat_frequency_hz * t);
      a.heartbeat = o.heartbeat_amplitude_m * s * s * s;
    }
    if (o.tool) a.tool = -o.tool_depth_m * (0.5 - 0.5 * std::cos(kTwoPi * t / o.tool_period_s));
    return a;
  }
  // Set by Render before each cast, so that Height() does not recompute the time profiles.
  double cached_t = 0;
  Amplitudes cached;
  void PrepareTime(double t) {
    cached_t = t;
    cached = AmplitudesAt(t);
  }

  // Displacement along the height axis at (x, y), time t.
  double Displacement(double x, double y, double t, double* gx, double* gy) const {
    return Displacement(x, y, t == cached_t ? cached : AmplitudesAt(t), gx, gy);
  }
  double Displacement(double x, double y, const Amplitudes& am, double* gx, double* gy) const {
    double d = 0;
    *gx = 0;
    *gy = 0;
    auto add = [&](double amp, const Eigen::Vector2d& c, double sigma) {
      const double dx = x - c.x(), dy = y - c.y();
      const double e = amp * Gauss2(dx, dy, sigma);
      d += e;
      *gx -= e * dx / (sigma * sigma);
      *gy -= e * dy / (sigma * sigma);
    };
    if (am.breathing != 0) add(am.breathing, breath_c, 0.030);
    if (am.heartbeat != 0) add(am.heartbeat, heart_c, o.heartbeat_sigma_m);
    if (am.tool != 0) add(am.tool, tool_c, o.tool_sigma_m);
    return d;
  }

  double Height(double x, double y, double t, double* gx, double* gy) const override {
    double cx, cy, dx, dy;
    const double z = Canonical(x, y, &cx, &cy) + Displacement(x, y, t, &dx, &dy);
    *gx = cx + dx;
    *gy = cy + dy;
    return z;
  }

  // Left camera pose in the scene frame.
  SE3 T_scene_camera(double t) const {
    const double D = o.camera_distance_m;
    const double travelled = o.camera_speed_m_per_frame * o.fps * t;  // metres along the path
    Eigen::Vector3d eye, target;
    switch (o.trajectory) {
      case Trajectory::kScan: {
        // A stadium-shaped sweep at constant speed: straight passes along x (length 2a) at
        // y = -r and y = +r, joined by half circles of radius r.
        const double a = 0.015, r = 0.005;
        const double straight = 2 * a, turn = 3.141592653589793 * r;
        const double q = std::fmod(travelled, 2 * straight + 2 * turn);
        double x, y;
        if (q < straight) {
          x = -a + q;
          y = -r;
        } else if (q < straight + turn) {
          const double phi = (q - straight) / r;
          x = a + r * std::sin(phi);
          y = -r * std::cos(phi);
        } else if (q < 2 * straight + turn) {
          x = a - (q - straight - turn);
          y = r;
        } else {
          const double phi = (q - 2 * straight - turn) / r;
          x = -a - r * std::sin(phi);
          y = r * std::cos(phi);
        }
        eye = {x, y, D};
        target = {x + 0.15 * D, y, 0};
        break;
      }
      case Trajectory::kHover: {
        const double A = o.hover_tremor_m;
        eye = {A * std::sin(kTwoPi * 0.7 * t), A * std::sin(kTwoPi * 0.43 * t + 1.0), D + 0.5 * A * std::sin(kTwoPi * 0.31 * t)};
        target = {0.5 * eye.x(), 0.5 * eye.y(), 0};
        break;
      }
      case Trajectory::kOrbit: {
        const double R = 0.015;
        const double th = travelled / R;
        eye = {R * std::cos(th), R * std::sin(th), D};
        target = {0, 0, 0};
        break;
      }
    }
    const Eigen::Matrix3d R = detail::LookAt(eye, target, Eigen::Vector3d(0, -1, 0));
    // The rig's midpoint is the eye: the left camera sits half a baseline to the left.
    return SE3(R, eye - R.col(0) * (0.5 * o.baseline_m));
  }

  detail::View MakeView(const SE3& T_scene_cam) const {
    detail::View v;
    v.K = rig.left;
    v.R_scene_camera = T_scene_cam.rotation_matrix();
    v.c_scene = T_scene_cam.translation();
    return v;
  }
};

Status TissueSceneOptions::Validate() const {
  const char* n = "TissueSceneOptions";
  NRSLAM_OPTION_GE(n, width, 16);
  NRSLAM_OPTION_GE(n, height, 16);
  NRSLAM_OPTION_LE(n, width, 8192);
  NRSLAM_OPTION_LE(n, height, 8192);
  NRSLAM_OPTION_FINITE(n, focal_px);
  NRSLAM_OPTION_GT(n, focal_px, 0.0);
  NRSLAM_OPTION_FINITE(n, baseline_m);
  NRSLAM_OPTION_GT(n, baseline_m, 0.0);
  NRSLAM_OPTION_LE(n, baseline_m, 0.05);
  NRSLAM_OPTION_FINITE(n, fps);
  NRSLAM_OPTION_GT(n, fps, 0.0);
  NRSLAM_OPTION_FINITE(n, surface_width_m);
  NRSLAM_OPTION_GT(n, surface_width_m, 0.0);
  NRSLAM_OPTION_LE(n, surface_width_m, 0.5);
  NRSLAM_OPTION_FINITE(n, surface_height_m);
  NRSLAM_OPTION_GT(n, surface_height_m, 0.0);
  NRSLAM_OPTION_LE(n, surface_height_m, 0.5);
  NRSLAM_OPTION_FINITE(n, breathing_amplitude_m);
  NRSLAM_OPTION_GE(n, breathing_amplitude_m, 0.0);
  NRSLAM_OPTION_LE(n, breathing_amplitude_m, 0.02);
  NRSLAM_OPTION_FINITE(n, breathing_frequency_hz);
  NRSLAM_OPTION_GE(n, breathing_frequency_hz, 0.0);
  NRSLAM_OPTION_FINITE(n, heartbeat_amplitude_m);
  NRSLAM_OPTION_GE(n, heartbeat_amplitude_m, 0.0);
  NRSLAM_OPTION_LE(n, heartbeat_amplitude_m, 0.02);
  NRSLAM_OPTION_FINITE(n, heartbeat_frequency_hz);
  NRSLAM_OPTION_GE(n, heartbeat_frequency_hz, 0.0);
  NRSLAM_OPTION_FINITE(n, heartbeat_sigma_m);
  NRSLAM_OPTION_GT(n, heartbeat_sigma_m, 0.0);
  NRSLAM_OPTION_FINITE(n, tool_depth_m);
  NRSLAM_OPTION_GE(n, tool_depth_m, 0.0);
  NRSLAM_OPTION_LE(n, tool_depth_m, 0.03);
  NRSLAM_OPTION_FINITE(n, tool_sigma_m);
  NRSLAM_OPTION_GT(n, tool_sigma_m, 0.0);
  NRSLAM_OPTION_FINITE(n, tool_period_s);
  NRSLAM_OPTION_GT(n, tool_period_s, 0.0);
  NRSLAM_OPTION_FINITE(n, camera_distance_m);
  NRSLAM_OPTION_GE(n, camera_distance_m, 0.03);
  NRSLAM_OPTION_LE(n, camera_distance_m, 0.2);
  NRSLAM_OPTION_FINITE(n, camera_speed_m_per_frame);
  NRSLAM_OPTION_GE(n, camera_speed_m_per_frame, 0.0);
  NRSLAM_OPTION_LE(n, camera_speed_m_per_frame, 0.01);
  NRSLAM_OPTION_FINITE(n, hover_tremor_m);
  NRSLAM_OPTION_GE(n, hover_tremor_m, 0.0);
  NRSLAM_OPTION_LE(n, hover_tremor_m, 0.01);
  NRSLAM_OPTION_FINITE(n, noise_sigma);
  NRSLAM_OPTION_GE(n, noise_sigma, 0.0);
  NRSLAM_OPTION_FINITE(n, specular_strength);
  NRSLAM_OPTION_GE(n, specular_strength, 0.0);
  NRSLAM_OPTION_FINITE(n, shininess);
  NRSLAM_OPTION_GT(n, shininess, 0.0);
  NRSLAM_OPTION_FINITE(n, vignetting);
  NRSLAM_OPTION_GE(n, vignetting, 0.0);
  NRSLAM_OPTION_LT(n, vignetting, 1.0);
  NRSLAM_OPTION_GE(n, motion_blur_samples, 1);
  NRSLAM_OPTION_LE(n, motion_blur_samples, 32);
  NRSLAM_OPTION_FINITE(n, exposure_s);
  NRSLAM_OPTION_GE(n, exposure_s, 0.0);
  return Status::Ok();
}

TissueScene::TissueScene() : impl_(std::make_unique<Impl>()) {}
TissueScene::TissueScene(TissueScene&&) noexcept = default;
TissueScene& TissueScene::operator=(TissueScene&&) noexcept = default;
TissueScene::~TissueScene() = default;

Expected<TissueScene> TissueScene::Create(const Context& ctx, const TissueSceneOptions& options) {
  if (!ctx.valid()) return InvalidArgument("TissueScene::Create: empty Context (use Context::Create or Context::Cpu)");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  TissueScene scene;
  Impl& m = *scene.impl_;
  m.ctx = ctx;
  m.o = options;
  m.rig.left.width = options.width;
  m.rig.left.height = options.height;
  m.rig.left.fx = m.rig.left.fy = options.focal_px;
  m.rig.left.cx = (options.width - 1) * 0.5;
  m.rig.left.cy = (options.height - 1) * 0.5;
  m.rig.baseline = options.baseline_m;
  m.domain.x0 = -options.surface_width_m / 2;
  m.domain.x1 = options.surface_width_m / 2;
  m.domain.y0 = -options.surface_height_m / 2;
  m.domain.y1 = options.surface_height_m / 2;
  m.domain.cell = kCell;
  m.domain.x1 = m.domain.x0 + m.domain.nx() * kCell;
  m.domain.y1 = m.domain.y0 + m.domain.ny() * kCell;

  // Canonical shape: a bulge, a few smooth waves and bumps (seeded).
  const std::uint64_t s = options.seed;
  auto u = [&](int k) { return detail::Uniform01(detail::Hash64(s, 0x5ca1eULL, static_cast<std::uint64_t>(k), 0)); };
  for (int k = 0; k < 4; ++k) {
    const double lambda = 0.015 + 0.025 * u(4 * k);
    const double ang = kTwoPi * u(4 * k + 1);
    m.waves.push_back({0.0006 + 0.0008 * u(4 * k + 2), kTwoPi / lambda * std::cos(ang), kTwoPi / lambda * std::sin(ang),
                       kTwoPi * u(4 * k + 3)});
  }
  for (int k = 0; k < 4; ++k)
    m.bumps.push_back({(u(60 + 4 * k) - 0.3) * 0.004, (u(61 + 4 * k) - 0.5) * options.surface_width_m * 0.8,
                       (u(62 + 4 * k) - 0.5) * options.surface_height_m * 0.8, 0.004 + 0.008 * u(63 + 4 * k)});

  const int tex_cols = static_cast<int>(std::lround(options.surface_width_m / kTexel));
  const int tex_rows = static_cast<int>(std::lround(options.surface_height_m / kTexel));
  if (options.texture_path.empty()) {
    m.albedo = detail::TissueAlbedo(tex_rows, tex_cols, kTexel, s);
  } else {
    auto tex = detail::AlbedoFromFile(options.texture_path, tex_rows, tex_cols);
    if (!tex.ok()) return tex.status().Prepend("TissueScene::Create");
    m.albedo = std::move(tex).value();
  }
  m.seen.assign(static_cast<std::size_t>(m.domain.nx()) * m.domain.ny(), 0);
  m.T_world_scene = m.T_scene_camera(0.0).inverse();
  return scene;
}

const TissueSceneOptions& TissueScene::options() const { return impl_->o; }
const StereoRig& TissueScene::rig() const { return impl_->rig; }
double TissueScene::FrameTime(int index) const { return index / impl_->o.fps; }

SE3 TissueScene::T_world_camera(double t) const { return impl_->T_world_scene * impl_->T_scene_camera(t); }

Eigen::Vector3d TissueScene::DeformedPosition(const Eigen::Vector3d& canonical, double t) const {
  Eigen::Vector3d p = impl_->T_world_scene.inverse() * canonical;
  double gx, gy;
  p.z() += impl_->Displacement(p.x(), p.y(), t, &gx, &gy);
  return impl_->T_world_scene * p;
}

bool TissueScene::CanonicalPointAt(double x, double y, Eigen::Vector3d* canonical) const {
  const auto& d = impl_->domain;
  if (x < d.x0 || x > d.x1 || y < d.y0 || y > d.y1) return false;
  double gx, gy;
  *canonical = impl_->T_world_scene * Eigen::Vector3d(x, y, impl_->Canonical(x, y, &gx, &gy));
  return true;
}

Expected<io::Frame> TissueScene::Render(int index, RenderStats* stats) {
  if (index < 0) return InvalidArgument("TissueScene::Render: frame index " + std::to_string(index) + " < 0");
  Impl& m = *impl_;
  const double t = FrameTime(index);
  const SE3 T_sl = m.T_scene_camera(t);
  const SE3 T_lr(Eigen::Quaterniond::Identity(), Eigen::Vector3d(m.o.baseline_m, 0, 0));
  const SE3 T_sr = T_sl * T_lr;

  detail::ShadingParams sp;
  sp.noise_sigma = m.o.noise_sigma;
  sp.specular = m.o.specular_strength;
  sp.shininess = m.o.shininess;
  sp.vignetting = m.o.vignetting;
  sp.reference_distance = m.o.camera_distance_m;
  sp.seed = m.o.seed;
  sp.frame = static_cast<std::uint64_t>(index);
  sp.texel = kTexel;
  sp.tex_x0 = m.domain.x0;
  sp.tex_y0 = m.domain.y0;

  io::Frame f;
  f.index = index;
  f.timestamp = t;
  f.gt_T_world_camera = m.T_world_scene * T_sl;
  detail::Hits* hits = m.hits;
  const SE3 poses[2] = {T_sl, T_sr};
  // Light at the rig's midpoint.
  auto light_at = [&](double ts) { return m.T_scene_camera(ts) * Eigen::Vector3d(0.5 * m.o.baseline_m, 0, 0); };
  for (int view = 0; view < 2; ++view) {
    sp.view = static_cast<std::uint64_t>(view);
    m.PrepareTime(t);
    detail::CastHeightField(m.ctx, m, m.domain, t, m.MakeView(poses[view]), &hits[view]);
    RenderStats* st = view == 0 ? stats : nullptr;
    cv::Mat linear = detail::ShadeLinear(m.ctx, hits[view], poses[view].translation(), light_at(t), m.albedo, sp, st);
    const int n = m.o.motion_blur_samples;
    if (n > 1) {
      cv::Mat acc = cv::Mat::zeros(m.o.height, m.o.width, CV_32FC3);
      for (int k = 0; k < n; ++k) {
        const double ts = t + (static_cast<double>(k) / (n - 1) - 0.5) * m.o.exposure_s;
        const SE3 T = view == 0 ? m.T_scene_camera(ts) : m.T_scene_camera(ts) * T_lr;
        detail::Hits& hk = m.blur_hits;
        m.PrepareTime(ts);
        detail::CastHeightField(m.ctx, m, m.domain, ts, m.MakeView(T), &hk);
        acc += detail::ShadeLinear(m.ctx, hk, T.translation(), light_at(ts), m.albedo, sp, nullptr);
      }
      linear = acc / n;
    }
    cv::Mat img = detail::Finish(m.ctx, linear, sp, st);
    (view == 0 ? f.left : f.right) = img;
  }

  // Ground truth.
  const int w = m.o.width, h = m.o.height;
  f.gt_depth = cv::Mat::zeros(h, w, CV_32F);
  f.gt_canonical = cv::Mat::zeros(h, w, CV_32FC3);
  f.gt_canonical_right = cv::Mat::zeros(h, w, CV_32FC3);
  for (int view = 0; view < 2; ++view) {
    cv::Mat& can = view == 0 ? f.gt_canonical : f.gt_canonical_right;
    const detail::Hits& hv = hits[view];
    m.ctx.impl().Run([&] {
      tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
        for (int y = r.begin(); y < r.end(); ++y) {
          for (int x = 0; x < w; ++x) {
            const int k = y * w + x;
            if (!hv.valid(k)) continue;
            // h0 = G - d at the hit (G from the converged ray, residual ~1e-14 m): cheaper than h0.
            double gx, gy;
            const double h0 = hv.point[k].z() - m.Displacement(hv.sx[k], hv.sy[k], t, &gx, &gy);
            const Eigen::Vector3d c = m.T_world_scene * Eigen::Vector3d(hv.sx[k], hv.sy[k], h0);
            can.at<cv::Vec3f>(y, x) = cv::Vec3f(static_cast<float>(c.x()), static_cast<float>(c.y()), static_cast<float>(c.z()));
            if (view == 0) f.gt_depth.at<float>(y, x) = static_cast<float>(hv.depth[k]);
          }
        }
      });
    });
    const int nx = m.domain.nx(), ny = m.domain.ny();
    for (int k = 0; k < w * h; ++k) {
      if (!hv.valid(k)) continue;
      const int cx = std::clamp(static_cast<int>((hv.sx[k] - m.domain.x0) / kCell), 0, nx - 1);
      const int cy = std::clamp(static_cast<int>((hv.sy[k] - m.domain.y0) / kCell), 0, ny - 1);
      m.seen[static_cast<std::size_t>(cy) * nx + cx] = 1;
    }
  }
  return f;
}

PointCloud TissueScene::CanonicalSurface() const {
  const Impl& m = *impl_;
  PointCloud cloud;
  const int nx = m.domain.nx(), ny = m.domain.ny();
  const Eigen::Matrix3d R = m.T_world_scene.rotation_matrix();
  for (int j = 0; j < ny; ++j) {
    for (int i = 0; i < nx; ++i) {
      if (!m.seen[static_cast<std::size_t>(j) * nx + i]) continue;
      for (int b = 0; b < 3; ++b) {
        for (int a = 0; a < 3; ++a) {
          const double x = m.domain.x0 + (i + (a + 0.5) / 3.0) * kCell;
          const double y = m.domain.y0 + (j + (b + 0.5) / 3.0) * kCell;
          double gx, gy;
          const double z = m.Canonical(x, y, &gx, &gy);
          cloud.positions.push_back((m.T_world_scene * Eigen::Vector3d(x, y, z)).cast<float>());
          cloud.normals.push_back((R * Eigen::Vector3d(-gx, -gy, 1.0).normalized()).cast<float>());
          const cv::Vec3f c = detail::SampleBilinear(m.albedo, (x - m.domain.x0) / kTexel, (y - m.domain.y0) / kTexel);
          auto to8 = [](float v) { return static_cast<std::uint8_t>(std::clamp(std::lround(v * 255.0f), 0L, 255L)); };
          cloud.colors.push_back(Rgb8{to8(c[2]), to8(c[1]), to8(c[0])});
        }
      }
    }
  }
  return cloud;
}

}  // namespace nrslam::sim
