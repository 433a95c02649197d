#include "nrslam/slam/evaluation.hpp"

#include <algorithm>
#include <cmath>
#include <limits>

#include "validate.hpp"

namespace nrslam {

Status SlamEvaluationOptions::Validate() const {
  constexpr const char* kOwner = "SlamEvaluationOptions";
  NRSLAM_CHECK_OPTION(kOwner, match_tolerance, match_tolerance > 0 && std::isfinite(match_tolerance), "> 0");
  NRSLAM_CHECK_OPTION(kOwner, grid_cell, grid_cell > 0 && std::isfinite(grid_cell), "> 0");
  return Status::Ok();
}

namespace {

std::int64_t Key(int x, int y, int z) {
  constexpr std::int64_t kOff = 1 << 20;
  return ((x + kOff) << 42) | ((y + kOff) << 21) | (z + kOff);
}

// Points hashed by cell (sorted keys); nearest-point queries search the 27 cells around a query,
// so they are exact within one cell size. Used for the GT pixel lookup and the surface distances.
struct CellGrid {
  double cell = 5e-4;
  std::vector<std::pair<std::int64_t, std::int32_t>> entries;
  Eigen::Vector3i CellOf(const Eigen::Vector3d& p) const {
    return {static_cast<int>(std::floor(p.x() / cell)), static_cast<int>(std::floor(p.y() / cell)),
            static_cast<int>(std::floor(p.z() / cell))};
  }
  // pos(i) for i in [0, n) where use(i).
  template <typename Pos, typename Use>
  void Build(std::size_t n, double c, const Pos& pos, const Use& use) {
    cell = c;
    entries.clear();
    for (std::size_t i = 0; i < n; ++i) {
      if (!use(i)) continue;
      const Eigen::Vector3i k = CellOf(pos(i));
      entries.push_back({Key(k.x(), k.y(), k.z()), static_cast<std::int32_t>(i)});
    }
    std::sort(entries.begin(), entries.end());
  }
  // Index of the nearest point to q, or -1; *dist its distance (inf when none).
  template <typename Pos>
  int Nearest(const Eigen::Vector3d& q, const Pos& pos, double* dist) const {
    const Eigen::Vector3i c = CellOf(q);
    int best = -1;
    double bd = std::numeric_limits<double>::infinity();
    for (int dz = -1; dz <= 1; ++dz)
      for (int dy = -1; dy <= 1; ++dy)
        for (int dx = -1; dx <= 1; ++dx) {
          const std::int64_t k = Key(c.x() + dx, c.y() + dy, c.z() + dz);
          auto it = std::lower_bound(entries.begin(), entries.end(), std::pair<std::int64_t, std::int32_t>{k, -1});
          for (; it != entries.end() && it->first == k; ++it) {
            const double d = (pos(static_cast<std::size_t>(it->second)) - q).squaredNorm();
            if (d < bd) {
              bd = d;
              best = it->second;
            }
          }
        }
    *dist = std::sqrt(bd);
    return best;
  }
};

bool ValidCanon(const cv::Vec3f& p) {
  return !(p[0] == 0 && p[1] == 0 && p[2] == 0) && std::isfinite(p[0]) && std::isfinite(p[1]) && std::isfinite(p[2]);
}

// The GT canonical position of pixel i (row-major) of a CV_32FC3 map.
struct CanonPixel {
  const cv::Mat* m;
  Eigen::Vector3d operator()(std::size_t i) const {
    const cv::Vec3f& p = m->at<cv::Vec3f>(static_cast<int>(i) / m->cols, static_cast<int>(i) % m->cols);
    return {p[0], p[1], p[2]};
  }
};

}  // namespace

struct SlamEvaluator::Impl {
  CameraIntrinsics K;
  SlamEvaluationOptions o;
  std::vector<Eigen::Vector3d> gt_canon;  // per template point; NaN = unknown
  std::optional<SE3> T_gtworld_world;
  std::vector<float> errors_mm;
  double ate_sum2 = 0;
  int ate_n = 0;
  int frames_gt = 0;
  CellGrid grid;
  // Mosaic points: every mosaic_stride-th point, registered when created (pixel from its
  // projection in the frame it was added), with its true material point.
  std::size_t mosaic_registered_up_to = 0;
  std::vector<std::int32_t> mosaic_ids;
  std::vector<Eigen::Vector3d> mosaic_gt;
  std::vector<float> mosaic_errors_mm;
};

namespace {
constexpr std::size_t kMosaicStride = 16;
}  // namespace

SlamEvaluator::SlamEvaluator(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
SlamEvaluator::SlamEvaluator(SlamEvaluator&&) noexcept = default;
SlamEvaluator& SlamEvaluator::operator=(SlamEvaluator&&) noexcept = default;
SlamEvaluator::~SlamEvaluator() = default;

Expected<SlamEvaluator> SlamEvaluator::Create(const CameraIntrinsics& camera, const SlamEvaluationOptions& o) {
  NRSLAM_RETURN_IF_ERROR(camera.Validate());
  NRSLAM_RETURN_IF_ERROR(o.Validate());
  auto im = std::make_unique<Impl>();
  im->K = camera;
  im->o = o;
  return SlamEvaluator(std::move(im));
}

template <typename TruthFn>
static Status EvaluateMosaicImpl(SlamEvaluator::Impl& im, const StereoSlam& slam, const StereoSlamFrame& r,
                                 const io::Frame& gt, const SE3& T_cw, const TruthFn& truth_of, SlamFrameError* fe) {
  const TemplateMap* m = slam.mosaic();
  if (!m || m->size() == 0) return Status::Ok();
  auto all = m->canonical_positions().ToHost();
  if (!all.ok()) return all.status();
  const int W = im.K.width, H = im.K.height;
  // Register the points added since the last frame (every kMosaicStride-th index).
  std::vector<Eigen::Vector3f> fresh;
  std::vector<std::int32_t> fresh_ids;
  std::size_t first = (im.mosaic_registered_up_to + kMosaicStride - 1) / kMosaicStride * kMosaicStride;
  for (std::size_t i = first; i < all->size(); i += kMosaicStride) {
    fresh.emplace_back((*all)[i].x, (*all)[i].y, (*all)[i].z);
    fresh_ids.push_back(static_cast<std::int32_t>(i));
  }
  im.mosaic_registered_up_to = all->size();
  auto fresh_w = slam.DeformPoints(fresh);
  if (!fresh_w.ok()) return fresh_w.status();
  for (std::size_t j = 0; j < fresh.size(); ++j) {
    const Eigen::Vector3d xc = T_cw * (*fresh_w)[j].cast<double>();
    if (xc.z() <= 0) continue;
    const Eigen::Vector2d uv = im.K.Project(xc);
    const int u = static_cast<int>(std::lround(uv.x())), v = static_cast<int>(std::lround(uv.y()));
    if (u < 0 || v < 0 || u >= W || v >= H) continue;
    const cv::Vec3f c = gt.gt_canonical.at<cv::Vec3f>(v, u);
    if (!ValidCanon(c)) continue;
    im.mosaic_ids.push_back(fresh_ids[j]);
    im.mosaic_gt.emplace_back(c[0], c[1], c[2]);
  }
  // Errors of the registered points seen in this frame.
  std::vector<Eigen::Vector3f> x0(im.mosaic_ids.size());
  for (std::size_t j = 0; j < x0.size(); ++j) {
    const Float3& p = (*all)[im.mosaic_ids[j]];
    x0[j] = Eigen::Vector3f(p.x, p.y, p.z);
  }
  auto xw = slam.DeformPoints(x0);
  if (!xw.ok()) return xw.status();
  double sum = 0;
  std::size_t n = 0;
  for (std::size_t j = 0; j < x0.size(); ++j) {
    Eigen::Vector3d truth;
    if (!truth_of(im.mosaic_gt[j], &truth)) continue;
    const double e = (T_cw * (*xw)[j].cast<double>() - truth).norm() * 1e3;
    im.mosaic_errors_mm.push_back(static_cast<float>(e));
    sum += e;
    ++n;
  }
  fe->mosaic_points_in_view = n;
  fe->mosaic_mean_mm = n ? sum / static_cast<double>(n) : 0;
  return Status::Ok();
}

Expected<SlamFrameError> SlamEvaluator::AddFrame(const StereoSlam& slam, const StereoSlamFrame& r, const io::Frame& gt) {
  Impl& im = *impl_;
  SlamFrameError fe;
  fe.index = r.index;
  const int W = im.K.width, H = im.K.height;
  const bool have_canon = !gt.gt_canonical.empty();
  if (have_canon && (gt.gt_canonical.type() != CV_32FC3 || gt.gt_canonical.cols != W || gt.gt_canonical.rows != H))
    return InvalidArgument("SlamEvaluator: gt_canonical of frame " + std::to_string(r.index) + " is not " +
                           std::to_string(W) + " x " + std::to_string(H) + " CV_32FC3");
  if (have_canon && (gt.gt_depth.empty() || gt.gt_depth.type() != CV_32FC1 || gt.gt_depth.cols != W ||
                     gt.gt_depth.rows != H))
    return InvalidArgument("SlamEvaluator: frame " + std::to_string(r.index) +
                           " has gt_canonical but no matching CV_32FC1 gt_depth");
  if (have_canon || gt.gt_T_world_camera) ++im.frames_gt;
  // Register the new template points.
  const std::size_t n_tmpl = slam.template_points().size();
  const double nan = std::numeric_limits<double>::quiet_NaN();
  if (im.gt_canon.size() < n_tmpl) im.gt_canon.resize(n_tmpl, Eigen::Vector3d::Constant(nan));
  if (have_canon)
    for (const SlamNewPoint& p : r.new_points) {
      if (p.index < 0 || static_cast<std::size_t>(p.index) >= n_tmpl) continue;
      const cv::Vec3f c = gt.gt_canonical.at<cv::Vec3f>(p.v, p.u);
      if (ValidCanon(c)) im.gt_canon[p.index] = Eigen::Vector3d(c[0], c[1], c[2]);
    }
  if (r.initialised_template) im.T_gtworld_world = gt.gt_T_world_camera ? *gt.gt_T_world_camera : SE3();
  if (r.status == TrackingStatus::kLost || !slam.initialised()) return fe;

  if (gt.gt_T_world_camera && im.T_gtworld_world) {
    const Eigen::Vector3d est = (*im.T_gtworld_world * r.T_world_camera).translation();
    const double e = (est - gt.gt_T_world_camera->translation()).norm();
    fe.position_error_mm = e * 1e3;
    im.ate_sum2 += e * e;
    ++im.ate_n;
  }
  if (!have_canon) return fe;
  auto deformed = slam.DeformedTemplatePoints();
  if (!deformed.ok()) return deformed.status();
  const CanonPixel canon_px{&gt.gt_canonical};
  im.grid.Build(static_cast<std::size_t>(W) * H, im.o.grid_cell, canon_px, [&](std::size_t i) {
    return ValidCanon(gt.gt_canonical.at<cv::Vec3f>(static_cast<int>(i) / W, static_cast<int>(i) % W));
  });
  const SE3 T_cw = r.T_world_camera.inverse();
  const cv::Mat& C = gt.gt_canonical;
  const cv::Mat& D = gt.gt_depth;
  double sum = 0;
  // The true camera-frame position of material point c in this frame, when the frame's GT sees it.
  auto truth_of = [&](const Eigen::Vector3d& c, Eigen::Vector3d* truth) {
    double dist = 0;
    const int idx = im.grid.Nearest(c, canon_px, &dist);
    if (idx < 0 || dist > 2 * im.o.grid_cell) return false;
    const int u = idx % W, v = idx / W;
    if (u < 1 || v < 1 || u >= W - 1 || v >= H - 1) return false;
    const cv::Vec3f c0 = C.at<cv::Vec3f>(v, u), cxp = C.at<cv::Vec3f>(v, u + 1), cxm = C.at<cv::Vec3f>(v, u - 1),
                    cyp = C.at<cv::Vec3f>(v + 1, u), cym = C.at<cv::Vec3f>(v - 1, u);
    if (!ValidCanon(cxp) || !ValidCanon(cxm) || !ValidCanon(cyp) || !ValidCanon(cym)) return false;
    const float z0 = D.at<float>(v, u), zxp = D.at<float>(v, u + 1), zxm = D.at<float>(v, u - 1),
                zyp = D.at<float>(v + 1, u), zym = D.at<float>(v - 1, u);
    if (!(z0 > 0 && zxp > 0 && zxm > 0 && zyp > 0 && zym > 0)) return false;
    auto V = [](const cv::Vec3f& a) { return Eigen::Vector3d(a[0], a[1], a[2]); };
    Eigen::Matrix<double, 3, 2> J;
    J.col(0) = 0.5 * (V(cxp) - V(cxm));
    J.col(1) = 0.5 * (V(cyp) - V(cym));
    const Eigen::Matrix2d JtJ = J.transpose() * J;
    if (std::abs(JtJ.determinant()) < 1e-30) return false;
    Eigen::Vector2d delta = JtJ.ldlt().solve(J.transpose() * (c - V(c0)));
    delta = delta.cwiseMax(-1.0).cwiseMin(1.0);
    if ((V(c0) + J * delta - c).norm() > im.o.match_tolerance) return false;  // not seen (occluded or at an edge)
    auto P = [&](int uu, int vv, float z) { return im.K.Unproject(uu, vv, z); };
    const Eigen::Vector3d P0 = P(u, v, z0);
    const Eigen::Vector3d Pu = 0.5 * (P(u + 1, v, zxp) - P(u - 1, v, zxm));
    const Eigen::Vector3d Pv = 0.5 * (P(u, v + 1, zyp) - P(u, v - 1, zym));
    *truth = P0 + Pu * delta.x() + Pv * delta.y();
    return true;
  };
  for (std::size_t p = 0; p < deformed->size() && p < im.gt_canon.size(); ++p) {
    const Eigen::Vector3d& c = im.gt_canon[p];
    if (!c.allFinite()) continue;
    Eigen::Vector3d truth;
    if (!truth_of(c, &truth)) continue;
    const Eigen::Vector3d est = T_cw * (*deformed)[p].cast<double>();
    const double e = (est - truth).norm() * 1e3;
    im.errors_mm.push_back(static_cast<float>(e));
    sum += e;
    ++fe.points_in_view;
  }
  NRSLAM_RETURN_IF_ERROR(EvaluateMosaicImpl(im, slam, r, gt, T_cw, truth_of, &fe));
  if (fe.points_in_view) fe.mean_mm = sum / static_cast<double>(fe.points_in_view);
  return fe;
}

static SlamErrorStats Stats(std::vector<float> e);
SlamErrorStats SlamEvaluator::PointErrors() const { return Stats(impl_->errors_mm); }
SlamErrorStats SlamEvaluator::MosaicPointErrors() const { return Stats(impl_->mosaic_errors_mm); }

static SlamErrorStats Stats(std::vector<float> e) {
  SlamErrorStats s;
  s.samples = e.size();
  if (e.empty()) return s;
  double sum = 0;
  for (float x : e) sum += x;
  s.mean_mm = sum / static_cast<double>(e.size());
  std::sort(e.begin(), e.end());
  auto q = [&](double f) { return static_cast<double>(e[std::min(e.size() - 1, static_cast<std::size_t>(f * (e.size() - 1) + 0.5))]); };
  s.median_mm = q(0.5);
  s.p95_mm = q(0.95);
  return s;
}

std::optional<double> SlamEvaluator::AteMm() const {
  if (impl_->ate_n == 0) return std::nullopt;
  return std::sqrt(impl_->ate_sum2 / impl_->ate_n) * 1e3;
}

int SlamEvaluator::frames_with_gt() const { return impl_->frames_gt; }

Expected<SurfaceErrorStats> PointToSurfaceError(const std::vector<Eigen::Vector3f>& points,
                                                const std::vector<Eigen::Vector3f>& surface, double max_distance) {
  if (surface.empty()) return InvalidArgument("PointToSurfaceError: the reference surface is empty");
  if (!(max_distance > 0) || !std::isfinite(max_distance))
    return InvalidArgument("PointToSurfaceError: max_distance must be > 0");
  for (std::size_t i = 0; i < surface.size(); ++i)
    if (!surface[i].allFinite()) return InvalidArgument("PointToSurfaceError: surface point " + std::to_string(i) + " is not finite");
  auto surf = [&](std::size_t i) { return Eigen::Vector3d(surface[i].cast<double>()); };
  CellGrid grid;
  grid.Build(surface.size(), max_distance, surf, [](std::size_t) { return true; });
  SurfaceErrorStats st;
  std::vector<double> d;
  d.reserve(points.size());
  for (std::size_t q = 0; q < points.size(); ++q) {
    if (!points[q].allFinite()) return InvalidArgument("PointToSurfaceError: point " + std::to_string(q) + " is not finite");
    double best = 0;
    grid.Nearest(points[q].cast<double>(), surf, &best);
    if (best > max_distance) {
      ++st.beyond;
      continue;
    }
    d.push_back(best * 1e3);
  }
  st.points = d.size();
  if (d.empty()) return st;
  double sum = 0, sum2 = 0;
  for (double x : d) {
    sum += x;
    sum2 += x * x;
  }
  st.mean_mm = sum / d.size();
  st.rms_mm = std::sqrt(sum2 / d.size());
  std::sort(d.begin(), d.end());
  st.median_mm = d[d.size() / 2];
  st.p95_mm = d[static_cast<std::size_t>(0.95 * (d.size() - 1))];
  return st;
}

}  // namespace nrslam
