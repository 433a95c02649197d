#include "nrslam/sim/casting_scene.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

#include "context_impl.hpp"
#include "sim/heightfield.hpp"
#include "sim/scene_common.hpp"
#include "sim/texture.hpp"
#include "validate.hpp"

namespace nrslam::sim {

namespace {

constexpr double kTwoPi = 6.283185307179586;
constexpr double kCell = 0.0008;        // mesh cell, metres
constexpr double kSurfaceSpacing = 0.00018;  // canonical surface spacing along the surface, metres
constexpr double kTexel = 0.0002;       // texture resolution, metres
constexpr double kWallWidth = 0.02;     // horizontal extent of the sloping walls, metres
constexpr double kRim = 0.03;           // flat sand bed around the walls, metres
constexpr double kBlend = 0.0003;       // smooth-max blend of mould and melt, metres
constexpr double kMoundHeight = 0.004;  // metres
constexpr double kMoundRise = 0.5;      // seconds
constexpr double kSpreadS0 = 0.008;     // metres
constexpr double kSpreadK = 0.012;      // metres / sqrt(s)
constexpr double kLevelStart = -0.004;  // metres below the floor at t = 0

double SmoothStep(double u, double* du) {
  if (u <= 0) {
    *du = 0;
    return 0;
  }
  if (u >= 1) {
    *du = 0;
    return 1;
  }
  *du = 6 * u * (1 - u);
  return u * u * (3 - 2 * u);
}

}  // namespace

struct CastingScene::Impl : public detail::HeightField {
  Context ctx;
  CastingSceneOptions o;
  CameraIntrinsics K;
  detail::Domain domain;
  double t_last = 0;
  Eigen::Vector2d pour{-0.025, 0.01};
  cv::Mat sand, melt;  // albedo textures over the domain
  std::vector<std::uint8_t> seen;
  SE3 T_world_scene;
  detail::Hits hits;  // reused between frames

  double Mould(double x, double y, double* gx, double* gy) const {
    const double dx = std::abs(x) - o.mould_width_m / 2, dy = std::abs(y) - o.mould_length_m / 2;
    double sdx, sdy;
    const double sx = SmoothStep(dx / kWallWidth, &sdx), sy = SmoothStep(dy / kWallWidth, &sdy);
    const double D = o.mould_depth_m;
    *gx = D * sdx / kWallWidth * (x < 0 ? -1 : 1) * (1 - sy);
    *gy = D * sdy / kWallWidth * (y < 0 ? -1 : 1) * (1 - sx);
    return D * (1 - (1 - sx) * (1 - sy));
  }

  double Level(double t) const {
    const double target = o.fill_fraction * o.mould_depth_m - kMoundHeight * 0.5;
    return kLevelStart + (target - kLevelStart) * std::min(std::max(t, 0.0) / o.fill_time_s, 1.0);
  }

  double Melt(double x, double y, double t, double* gx, double* gy) const {
    const double M = kMoundHeight * (1 - std::exp(-std::max(t, 0.0) / kMoundRise));
    const double s = kSpreadS0 + kSpreadK * std::sqrt(std::max(t, 0.0));
    const double dx = x - pour.x(), dy = y - pour.y();
    const double e = M * std::exp(-(dx * dx + dy * dy) / (2 * s * s));
    *gx = -e * dx / (s * s);
    *gy = -e * dy / (s * s);
    return Level(t) + e;
  }

  double Height(double x, double y, double t, double* gx, double* gy) const override {
    double bx, by, fx, fy;
    const double b = Mould(x, y, &bx, &by), f = Melt(x, y, t, &fx, &fy);
    const double d = b - f, r = std::sqrt(d * d + kBlend * kBlend);
    *gx = 0.5 * (bx + fx + d * (bx - fx) / r);
    *gy = 0.5 * (by + fy + d * (by - fy) / r);
    return 0.5 * (b + f + r);
  }

  bool IsMelt(double x, double y, double t) const {
    double a, b;
    return Melt(x, y, t, &a, &b) >= Mould(x, y, &a, &b);
  }

  double TemperatureAt(double x, double y, double t) const {
    if (!IsMelt(x, y, t)) return o.ambient_temperature_c;
    const double r = (Eigen::Vector2d(x, y) - pour).norm();
    const double age = std::min(r / o.flow_speed_m_per_s, std::max(t, 0.0));
    return o.ambient_temperature_c + (o.pour_temperature_c - o.ambient_temperature_c) * std::exp(-age / o.cooling_tau_s);
  }

  SE3 T_scene_camera(double t) const {
    const double D = o.camera_distance_m, th = o.camera_tilt_rad;
    const double travelled = o.camera_speed_m_per_frame * o.fps * t;
    const Eigen::Vector3d target(0, 0, 0.5 * o.mould_depth_m * 0.5);
    Eigen::Vector3d eye(0, -D * std::sin(th), D * std::cos(th));
    switch (o.trajectory) {
      case Trajectory::kHover: {
        const double A = o.hover_tremor_m;
        eye += Eigen::Vector3d(A * std::sin(kTwoPi * 0.7 * t), A * std::sin(kTwoPi * 0.43 * t + 1.0),
                               0.5 * A * std::sin(kTwoPi * 0.31 * t));
        break;
      }
      case Trajectory::kOrbit: {
        const double R = std::max(D * std::sin(th), 0.05);
        const double phi = travelled / R;
        eye = Eigen::Vector3d(R * std::sin(phi), -R * std::cos(phi), D * std::cos(th));
        break;
      }
      case Trajectory::kScan: {
        const double a = 0.03;
        const double q = std::fmod(travelled, 4 * a);
        eye.x() += q < 2 * a ? q - a : 3 * a - q;
        eye.y() += 0.005 * std::sin(kTwoPi * travelled / 0.05);  // keeps the speed above zero at the turns
        break;
      }
    }
    return SE3(detail::LookAt(eye, target, Eigen::Vector3d(0, -1, 0)), eye);
  }

  cv::Vec3f MeltAlbedo(double x, double y, double temperature) const {
    cv::Vec3f a = detail::SampleBilinear(melt, (x - domain.x0) / kTexel, (y - domain.y0) / kTexel);
    // Faint incandescence of the hottest melt (red, then orange).
    const float glow = static_cast<float>(std::clamp((temperature - 550.0) / 300.0, 0.0, 1.0));
    a[2] = std::min(1.0f, a[2] + 0.45f * glow);
    a[1] = std::min(1.0f, a[1] + 0.12f * glow * glow);
    return a;
  }
};

Status CastingSceneOptions::Validate() const {
  const char* n = "CastingSceneOptions";
  NRSLAM_OPTION_GE(n, width, 16);
  NRSLAM_OPTION_GE(n, height, 16);
  NRSLAM_OPTION_LE(n, width, 8192);
  NRSLAM_OPTION_LE(n, height, 8192);
  NRSLAM_OPTION_FINITE(n, focal_px);
  NRSLAM_OPTION_GT(n, focal_px, 0.0);
  NRSLAM_OPTION_FINITE(n, fps);
  NRSLAM_OPTION_GT(n, fps, 0.0);
  NRSLAM_OPTION_FINITE(n, depth_scale);
  NRSLAM_OPTION_GT(n, depth_scale, 0.0);
  NRSLAM_OPTION_FINITE(n, mould_width_m);
  NRSLAM_OPTION_GT(n, mould_width_m, 0.0);
  NRSLAM_OPTION_LE(n, mould_width_m, 0.5);
  NRSLAM_OPTION_FINITE(n, mould_length_m);
  NRSLAM_OPTION_GT(n, mould_length_m, 0.0);
  NRSLAM_OPTION_LE(n, mould_length_m, 0.5);
  NRSLAM_OPTION_FINITE(n, mould_depth_m);
  NRSLAM_OPTION_GT(n, mould_depth_m, 0.0);
  NRSLAM_OPTION_LE(n, mould_depth_m, 0.2);
  NRSLAM_OPTION_FINITE(n, fill_time_s);
  NRSLAM_OPTION_GT(n, fill_time_s, 0.0);
  NRSLAM_OPTION_FINITE(n, fill_fraction);
  NRSLAM_OPTION_GT(n, fill_fraction, 0.0);
  NRSLAM_OPTION_LE(n, fill_fraction, 0.95);
  NRSLAM_OPTION_FINITE(n, pour_temperature_c);
  NRSLAM_OPTION_FINITE(n, ambient_temperature_c);
  NRSLAM_CHECK_OPTION(n, pour_temperature_c, pour_temperature_c > ambient_temperature_c, "> ambient_temperature_c");
  NRSLAM_OPTION_FINITE(n, cooling_tau_s);
  NRSLAM_OPTION_GT(n, cooling_tau_s, 0.0);
  NRSLAM_OPTION_FINITE(n, flow_speed_m_per_s);
  NRSLAM_OPTION_GT(n, flow_speed_m_per_s, 0.0);
  NRSLAM_OPTION_FINITE(n, camera_distance_m);
  NRSLAM_OPTION_GE(n, camera_distance_m, 0.2);
  NRSLAM_OPTION_LE(n, camera_distance_m, 2.0);
  NRSLAM_OPTION_FINITE(n, camera_tilt_rad);
  NRSLAM_OPTION_GE(n, camera_tilt_rad, 0.0);
  NRSLAM_OPTION_LE(n, camera_tilt_rad, 1.2);
  NRSLAM_OPTION_FINITE(n, camera_speed_m_per_frame);
  NRSLAM_OPTION_GE(n, camera_speed_m_per_frame, 0.0);
  NRSLAM_OPTION_LE(n, camera_speed_m_per_frame, 0.02);
  NRSLAM_OPTION_FINITE(n, hover_tremor_m);
  NRSLAM_OPTION_GE(n, hover_tremor_m, 0.0);
  NRSLAM_OPTION_LE(n, hover_tremor_m, 0.02);
  NRSLAM_OPTION_FINITE(n, depth_noise_per_m2);
  NRSLAM_OPTION_GE(n, depth_noise_per_m2, 0.0);
  NRSLAM_OPTION_FINITE(n, dropout_fraction);
  NRSLAM_OPTION_GE(n, dropout_fraction, 0.0);
  NRSLAM_OPTION_LT(n, dropout_fraction, 0.5);
  NRSLAM_OPTION_FINITE(n, max_view_angle_rad);
  NRSLAM_OPTION_GT(n, max_view_angle_rad, 0.0);
  NRSLAM_OPTION_FINITE(n, thermal_noise_c);
  NRSLAM_OPTION_GE(n, thermal_noise_c, 0.0);
  NRSLAM_OPTION_FINITE(n, noise_sigma);
  NRSLAM_OPTION_GE(n, noise_sigma, 0.0);
  return Status::Ok();
}

CastingScene::CastingScene() : impl_(std::make_unique<Impl>()) {}
CastingScene::CastingScene(CastingScene&&) noexcept = default;
CastingScene& CastingScene::operator=(CastingScene&&) noexcept = default;
CastingScene::~CastingScene() = default;

Expected<CastingScene> CastingScene::Create(const Context& ctx, const CastingSceneOptions& options, int last_frame) {
  if (!ctx.valid()) return InvalidArgument("CastingScene::Create: empty Context (use Context::Create or Context::Cpu)");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  if (last_frame < 0) return InvalidArgument("CastingScene::Create: last_frame = " + std::to_string(last_frame) + ": must be >= 0");
  CastingScene scene;
  Impl& m = *scene.impl_;
  m.ctx = ctx;
  m.o = options;
  m.t_last = last_frame / options.fps;
  m.K.width = options.width;
  m.K.height = options.height;
  m.K.fx = m.K.fy = options.focal_px;
  m.K.cx = (options.width - 1) * 0.5;
  m.K.cy = (options.height - 1) * 0.5;
  const double hx = options.mould_width_m / 2 + kWallWidth + kRim, hy = options.mould_length_m / 2 + kWallWidth + kRim;
  m.domain.cell = kCell;
  m.domain.x0 = -hx;
  m.domain.y0 = -hy;
  m.domain.x1 = -hx + std::ceil(2 * hx / kCell) * kCell;
  m.domain.y1 = -hy + std::ceil(2 * hy / kCell) * kCell;
  m.pour = Eigen::Vector2d(-0.25 * options.mould_width_m, 0.125 * options.mould_length_m);
  const int cols = static_cast<int>(std::lround((m.domain.x1 - m.domain.x0) / kTexel)) + 2;
  const int rows = static_cast<int>(std::lround((m.domain.y1 - m.domain.y0) / kTexel)) + 2;
  const std::uint64_t s = options.seed;
  const cv::Mat g1 = detail::SmoothNoise(rows, cols, 1.5, s * 11 + 1), g2 = detail::SmoothNoise(rows, cols, 12, s * 11 + 2);
  const cv::Mat o1 = detail::SmoothNoise(rows, cols, 8, s * 11 + 3), o2 = detail::SmoothNoise(rows, cols, 40, s * 11 + 4);
  m.sand.create(rows, cols, CV_32FC3);
  m.melt.create(rows, cols, CV_32FC3);
  for (int r = 0; r < rows; ++r)
    for (int c = 0; c < cols; ++c) {
      const float gs = 1.0f + 0.18f * g1.at<float>(r, c) + 0.10f * g2.at<float>(r, c);
      m.sand.at<cv::Vec3f>(r, c) = cv::Vec3f(0.45f, 0.62f, 0.72f) * gs;
      // Oxide skin: wrinkled light-grey film with darker patches.
      const float w = std::abs(o1.at<float>(r, c));
      const float gm = 0.75f + 0.3f * w + 0.12f * o2.at<float>(r, c);
      m.melt.at<cv::Vec3f>(r, c) = cv::Vec3f(0.62f, 0.60f, 0.58f) * gm;
    }
  m.seen.assign(static_cast<std::size_t>(m.domain.nx()) * m.domain.ny(), 0);
  m.T_world_scene = m.T_scene_camera(0.0).inverse();
  return scene;
}

const CastingSceneOptions& CastingScene::options() const { return impl_->o; }
const CameraIntrinsics& CastingScene::intrinsics() const { return impl_->K; }
double CastingScene::FrameTime(int index) const { return index / impl_->o.fps; }
SE3 CastingScene::T_world_camera(double t) const { return impl_->T_world_scene * impl_->T_scene_camera(t); }

Eigen::Vector3d CastingScene::DeformedPosition(const Eigen::Vector3d& canonical, double t) const {
  const Eigen::Vector3d p = impl_->T_world_scene.inverse() * canonical;
  double gx, gy;
  return impl_->T_world_scene * Eigen::Vector3d(p.x(), p.y(), impl_->Height(p.x(), p.y(), t, &gx, &gy));
}

double CastingScene::Temperature(const Eigen::Vector3d& canonical, double t) const {
  const Eigen::Vector3d p = impl_->T_world_scene.inverse() * canonical;
  return impl_->TemperatureAt(p.x(), p.y(), t);
}

Expected<io::Frame> CastingScene::Render(int index, RenderStats* stats) {
  if (index < 0) return InvalidArgument("CastingScene::Render: frame index " + std::to_string(index) + " < 0");
  Impl& m = *impl_;
  const double t = FrameTime(index);
  const SE3 T_sc = m.T_scene_camera(t);
  detail::View view;
  view.K = m.K;
  view.R_scene_camera = T_sc.rotation_matrix();
  view.c_scene = T_sc.translation();
  detail::Hits& hits = m.hits;
  detail::CastHeightField(m.ctx, m, m.domain, t, view, &hits);
  const int w = m.o.width, h = m.o.height;
  const std::size_t npix = static_cast<std::size_t>(w) * h;

  // Per-pixel truth: material, temperature, canonical point.
  std::vector<float> temperature(npix, static_cast<float>(m.o.ambient_temperature_c));
  std::vector<std::uint8_t> is_melt(npix, 0);
  io::Frame f;
  f.index = index;
  f.timestamp = t;
  f.gt_T_world_camera = m.T_world_scene * T_sc;
  f.gt_depth = cv::Mat::zeros(h, w, CV_32F);
  f.gt_canonical = cv::Mat::zeros(h, w, CV_32FC3);
  f.gt_temperature = cv::Mat(h, w, CV_32F, cv::Scalar(m.o.ambient_temperature_c));
  m.ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
      for (int y = r.begin(); y < r.end(); ++y)
        for (int x = 0; x < w; ++x) {
          const int k = y * w + x;
          if (!hits.valid(k)) continue;
          const double sx = hits.sx[k], sy = hits.sy[k];
          is_melt[static_cast<std::size_t>(k)] = m.IsMelt(sx, sy, t) ? 1 : 0;
          temperature[static_cast<std::size_t>(k)] = static_cast<float>(m.TemperatureAt(sx, sy, t));
          double gx, gy;
          const Eigen::Vector3d c = m.T_world_scene * Eigen::Vector3d(sx, sy, m.Height(sx, sy, m.t_last, &gx, &gy));
          f.gt_canonical.at<cv::Vec3f>(y, x) = cv::Vec3f(static_cast<float>(c.x()), static_cast<float>(c.y()), static_cast<float>(c.z()));
          f.gt_depth.at<float>(y, x) = static_cast<float>(hits.depth[k]);
          f.gt_temperature.at<float>(y, x) = temperature[static_cast<std::size_t>(k)];
        }
    });
  });

  detail::ShadingParams sp;
  sp.noise_sigma = m.o.noise_sigma;
  sp.vignetting = 0.2;
  sp.ambient = 0.15;
  sp.reference_distance = m.o.camera_distance_m;
  sp.seed = m.o.seed;
  sp.frame = static_cast<std::uint64_t>(index);
  const detail::MaterialFn material = [&](int k, cv::Vec3f* a, double* ks, double* shin) {
    const double sx = hits.sx[static_cast<std::size_t>(k)], sy = hits.sy[static_cast<std::size_t>(k)];
    if (is_melt[static_cast<std::size_t>(k)]) {
      *a = m.MeltAlbedo(sx, sy, temperature[static_cast<std::size_t>(k)]);
      *ks = 0.8;
      *shin = 60;
    } else {
      *a = detail::SampleBilinear(m.sand, (sx - m.domain.x0) / kTexel, (sy - m.domain.y0) / kTexel);
      *ks = 0.04;
      *shin = 8;
    }
  };
  std::vector<float> spec;
  const cv::Mat linear = detail::ShadeLinear(m.ctx, hits, T_sc.translation(), T_sc.translation(), cv::Mat(), sp, stats,
                                             &material, &spec);
  f.color = detail::Finish(m.ctx, linear, sp, stats);

  // Structured-light-like depth: noise ~ z^2, holes at grazing angles, highlights, depth edges and
  // random dropout blobs (a smooth noise field above its (1 - dropout) quantile).
  cv::Mat blobs = detail::SmoothNoise(h, w, 10, detail::Hash64(m.o.seed, 0xd20bULL, static_cast<std::uint64_t>(index), 0));
  float blob_threshold = 2.0f;
  if (m.o.dropout_fraction > 0) {
    std::vector<float> vals(blobs.begin<float>(), blobs.end<float>());
    const std::size_t q = static_cast<std::size_t>((1.0 - m.o.dropout_fraction) * (vals.size() - 1));
    std::nth_element(vals.begin(), vals.begin() + static_cast<std::ptrdiff_t>(q), vals.end());
    blob_threshold = vals[q];
  }
  f.depth = cv::Mat::zeros(h, w, CV_32F);
  f.thermal = cv::Mat(h, w, CV_32F);
  const double cos_max = std::cos(m.o.max_view_angle_rad);
  m.ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
      for (int y = r.begin(); y < r.end(); ++y)
        for (int x = 0; x < w; ++x) {
          const int k = y * w + x;
          const std::uint64_t uk = static_cast<std::uint64_t>(k);
          f.thermal.at<float>(y, x) = static_cast<float>(temperature[uk] +
                                                          m.o.thermal_noise_c * detail::Gaussian(m.o.seed, uk, 0x7e3ULL, static_cast<std::uint64_t>(index)));
          if (!hits.valid(k)) continue;
          const double z = hits.depth[uk];
          const Eigen::Vector3d v = (T_sc.translation() - hits.point[uk]).normalized();
          if (hits.normal[uk].dot(v) < cos_max) continue;
          if (spec[uk] > 90.0f) continue;
          if (blobs.at<float>(y, x) > blob_threshold) continue;
          bool edge = false;
          for (int dy = -1; dy <= 1 && !edge; ++dy)
            for (int dx = -1; dx <= 1 && !edge; ++dx) {
              const int xx = x + dx, yy = y + dy;
              if (xx < 0 || yy < 0 || xx >= w || yy >= h) continue;
              const double zn = hits.depth[static_cast<std::size_t>(yy * w + xx)];
              if (zn <= 0 || std::abs(zn - z) > 0.01) edge = true;
            }
          if (edge) continue;
          const double sigma = m.o.depth_noise_per_m2 * z * z;
          f.depth.at<float>(y, x) = static_cast<float>(z + sigma * detail::Gaussian(m.o.seed, uk, 0xdeb7ULL, static_cast<std::uint64_t>(index)));
        }
    });
  });

  const int nx = m.domain.nx(), ny = m.domain.ny();
  for (std::size_t k = 0; k < npix; ++k) {
    if (!hits.valid(static_cast<int>(k))) continue;
    const int cx = std::clamp(static_cast<int>((hits.sx[k] - m.domain.x0) / kCell), 0, nx - 1);
    const int cy = std::clamp(static_cast<int>((hits.sy[k] - m.domain.y0) / kCell), 0, ny - 1);
    m.seen[static_cast<std::size_t>(cy) * nx + cx] = 1;
  }
  return f;
}

PointCloud CastingScene::CanonicalSurface() const {
  const Impl& m = *impl_;
  PointCloud cloud;
  std::vector<float>& temp = cloud.scalars["temperature"];
  const int nx = m.domain.nx(), ny = m.domain.ny();
  const Eigen::Matrix3d R = m.T_world_scene.rotation_matrix();
  auto to8 = [](float v) { return static_cast<std::uint8_t>(std::clamp(std::lround(v * 255.0f), 0L, 255L)); };
  for (int j = 0; j < ny; ++j)
    for (int i = 0; i < nx; ++i) {
      if (!m.seen[static_cast<std::size_t>(j) * nx + i]) continue;
      // Samples per cell side from the steepest slope at the cell's corners, so that neighbours
      // are at most kSurfaceSpacing apart along the surface (last-frame configuration).
      double slope = 0;
      for (int c = 0; c < 4; ++c) {
        double gx, gy;
        m.Height(m.domain.x0 + (i + (c & 1)) * kCell, m.domain.y0 + (j + (c >> 1)) * kCell, m.t_last, &gx, &gy);
        slope = std::max(slope, std::hypot(gx, gy));
      }
      const int n = static_cast<int>(std::ceil(kCell * std::sqrt(1 + (slope + 0.2) * (slope + 0.2)) / kSurfaceSpacing));
      for (int b = 0; b < n; ++b)
        for (int a = 0; a < n; ++a) {
          const double x = m.domain.x0 + (i + (a + 0.5) / n) * kCell;
          const double y = m.domain.y0 + (j + (b + 0.5) / n) * kCell;
          double gx, gy;
          const double z = m.Height(x, y, m.t_last, &gx, &gy);
          cloud.positions.push_back((m.T_world_scene * Eigen::Vector3d(x, y, z)).cast<float>());
          cloud.normals.push_back((R * Eigen::Vector3d(-gx, -gy, 1.0).normalized()).cast<float>());
          const double T = m.TemperatureAt(x, y, m.t_last);
          const cv::Vec3f c = m.IsMelt(x, y, m.t_last)
                                  ? m.MeltAlbedo(x, y, T)
                                  : detail::SampleBilinear(m.sand, (x - m.domain.x0) / kTexel, (y - m.domain.y0) / kTexel);
          cloud.colors.push_back(Rgb8{to8(c[2]), to8(c[1]), to8(c[0])});
          temp.push_back(static_cast<float>(T));
        }
    }
  return cloud;
}

}  // namespace nrslam::sim
