// Stereo matcher front end: option and input validation, grey conversion (and padding for the
// CPU backend), backend dispatch, the host speckle filter of the CPU backend, depth and
// point-cloud conversion.
#include "nrslam/stereo/stereo_matcher.hpp"

#include <algorithm>
#include <cctype>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <cmath>
#include <limits>
#include <string>
#include <vector>

#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include "backends/stereo_ops.hpp"
#include "context_impl.hpp"
#include "pinned_mat.hpp"
#include "stereo/speckle_filter.hpp"
#include "validate.hpp"

namespace nrslam {

std::string_view ToString(SubpixelMethod m) {
  switch (m) {
    case SubpixelMethod::kNone: return "none";
    case SubpixelMethod::kParabola: return "parabola";
    case SubpixelMethod::kEquiangular: return "equiangular";
  }
  return "unknown";
}

Expected<SubpixelMethod> ParseSubpixelMethod(std::string_view text) {
  std::string t(text);
  std::transform(t.begin(), t.end(), t.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  if (t == "none") return SubpixelMethod::kNone;
  if (t == "parabola") return SubpixelMethod::kParabola;
  if (t == "equiangular") return SubpixelMethod::kEquiangular;
  return InvalidArgument("unknown sub-pixel method '" + std::string(text) + "' (none | parabola | equiangular)");
}

static std::ostream& operator<<(std::ostream& os, SubpixelMethod m) { return os << ToString(m); }

Status StereoOptions::Validate() const {
  constexpr const char* kOwner = "StereoOptions";
  NRSLAM_CHECK_OPTION(kOwner, max_disparity, max_disparity > min_disparity, "> min_disparity");
  NRSLAM_CHECK_OPTION(kOwner, max_disparity, max_disparity - min_disparity <= 1024, "<= min_disparity + 1024");
  NRSLAM_CHECK_OPTION(kOwner, num_paths, num_paths == 4 || num_paths == 8, "4 or 8");
  NRSLAM_OPTION_GE(kOwner, p1, 0);
  NRSLAM_CHECK_OPTION(kOwner, p2, p2 > p1, "> p1");
  NRSLAM_OPTION_LE(kOwner, p2, 2000);
  NRSLAM_OPTION_GE(kOwner, p2_edge_gamma, 0);
  NRSLAM_OPTION_GE(kOwner, uniqueness_ratio, 0);
  NRSLAM_OPTION_LT(kOwner, uniqueness_ratio, 100);
  NRSLAM_CHECK_OPTION(kOwner, subpixel,
                      subpixel == SubpixelMethod::kNone || subpixel == SubpixelMethod::kParabola ||
                          subpixel == SubpixelMethod::kEquiangular,
                      "none, parabola or equiangular");
  NRSLAM_OPTION_GE(kOwner, lr_max_diff, 0);
  NRSLAM_OPTION_GE(kOwner, speckle_window, 0);
  NRSLAM_OPTION_FINITE(kOwner, speckle_range);
  NRSLAM_OPTION_GT(kOwner, speckle_range, 0);
  NRSLAM_OPTION_GE(kOwner, saturation_level, 1);
  NRSLAM_OPTION_LE(kOwner, saturation_level, 256);
  NRSLAM_OPTION_FINITE(kOwner, min_texture);
  NRSLAM_OPTION_GE(kOwner, min_texture, 0);
  return Status::Ok();
}

namespace {

Status CheckInputs(const ImageView& left, const ImageView& right, const StereoOptions& o) {
  if (left.empty()) return InvalidArgument("StereoMatcher::Compute: left image is empty");
  if (right.empty()) return InvalidArgument("StereoMatcher::Compute: right image is empty");
  NRSLAM_RETURN_IF_ERROR(left.Validate("StereoMatcher::Compute: left image"));
  NRSLAM_RETURN_IF_ERROR(right.Validate("StereoMatcher::Compute: right image"));
  if (left.width != right.width || left.height != right.height)
    return InvalidArgument("StereoMatcher::Compute: left image is " + std::to_string(left.width) + "x" +
                           std::to_string(left.height) + " but right image is " + std::to_string(right.width) + "x" +
                           std::to_string(right.height));
  if (left.format != right.format)
    return InvalidArgument("StereoMatcher::Compute: left image format " + std::string(ToString(left.format)) +
                           " differs from right image format " + std::string(ToString(right.format)));
  if (left.format != PixelFormat::kGray8 && left.format != PixelFormat::kBgr8 && left.format != PixelFormat::kRgb8)
    return InvalidArgument("StereoMatcher::Compute: image format " + std::string(ToString(left.format)) +
                           " is not supported (gray8, bgr8 or rgb8)");
  if (o.max_disparity > left.width)
    return InvalidArgument("StereoMatcher::Compute: StereoOptions.max_disparity = " + std::to_string(o.max_disparity) +
                           " is wider than the image (width " + std::to_string(left.width) + ")");
  if (o.min_disparity <= -left.width)
    return InvalidArgument("StereoMatcher::Compute: StereoOptions.min_disparity = " + std::to_string(o.min_disparity) +
                           " is wider than the image (width " + std::to_string(left.width) + ")");
  return Status::Ok();
}

// Grey image of `v`: converted into `grey_buf`, or `v` itself when it is grey already and
// `copy_grey` is false (else copied into `grey_buf`, which keeps its allocator).
cv::Mat Grey(const ImageView& v, cv::Mat* grey_buf, bool copy_grey) {
  cv::Mat src = v.AsMat();
  if (v.format == PixelFormat::kBgr8) {
    cv::cvtColor(src, *grey_buf, cv::COLOR_BGR2GRAY);
  } else if (v.format == PixelFormat::kRgb8) {
    cv::cvtColor(src, *grey_buf, cv::COLOR_RGB2GRAY);
  } else if (copy_grey) {
    src.copyTo(*grey_buf);
  } else {
    return src;
  }
  return *grey_buf;
}

// Grey, border-replicated copy of `v` in `padded` (re-used when the size is unchanged).
void PaddedGrey(const ImageView& v, cv::Mat* grey_buf, cv::Mat* padded) {
  cv::copyMakeBorder(Grey(v, grey_buf, false), *padded, kernels::kPadY, kernels::kPadY, kernels::kPadX,
                     kernels::kPadX, cv::BORDER_REPLICATE);  // continuous
}

// True when nobody but the matcher holds `m` (so that it can be written again).
bool Unshared(const cv::Mat& m) { return m.u != nullptr && m.u->refcount == 1; }

}  // namespace

struct StereoMatcher::Impl {
  Context ctx;
  StereoOptions options;
  backends::StereoWorkspace ws;
  // Host buffers kept between frames (fresh allocations cost page faults every frame). On the
  // CUDA backend the grey images and the result images are page-locked (PinnedMatAllocator).
  cv::Mat grey[2], padded[2];
  cv::MatAllocator* transfer_allocator = nullptr;
  detail::SpeckleWorkspace speckle;
  // Two sets of result images: a set is written again only when the caller no longer holds it
  // (its cv::Mat reference count is back to 1), else a new set is allocated.
  struct ResultSet {
    cv::Mat disparity, confidence, valid;
  };
  ResultSet results[2];
  int next_replaced = 0;
};

StereoMatcher::StereoMatcher(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
StereoMatcher::StereoMatcher(StereoMatcher&&) noexcept = default;
StereoMatcher& StereoMatcher::operator=(StereoMatcher&&) noexcept = default;
StereoMatcher::~StereoMatcher() = default;

const StereoOptions& StereoMatcher::options() const { return impl_->options; }
const Context& StereoMatcher::context() const { return impl_->ctx; }

Expected<StereoMatcher> StereoMatcher::Create(const Context& ctx, const StereoOptions& options) {
  if (!ctx.valid()) return InvalidArgument("StereoMatcher::Create: the Context is empty (use Context::Create)");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  auto impl = std::make_unique<Impl>();
  impl->ctx = ctx;
  impl->options = options;
  if (ctx.is_cuda()) {
    impl->transfer_allocator = PinnedMatAllocator();
    for (cv::Mat& g : impl->grey) g.allocator = impl->transfer_allocator;
  }
  auto& ws = impl->ws;
  for (auto* b : {&ws.left, &ws.right, &ws.flags, &ws.cost, &ws.valid, &ws.path_costs}) {
    auto e = Buffer<std::uint8_t>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    *b = std::move(e).value();
  }
  for (auto* b : {&ws.census_left, &ws.census_right}) {
    auto e = Buffer<std::uint64_t>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    *b = std::move(e).value();
  }
  for (auto* b : {&ws.labels, &ws.region_size}) {
    auto e = Buffer<std::int32_t>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    *b = std::move(e).value();
  }
  {
    auto e = Buffer<std::uint16_t>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    ws.aggregated = std::move(e).value();
    auto r = Buffer<std::int16_t>::Create(ctx, 0);
    if (!r.ok()) return r.status();
    ws.right_disp = std::move(r).value();
  }
  for (auto* b : {&ws.disparity, &ws.confidence}) {
    auto e = Buffer<float>::Create(ctx, 0);
    if (!e.ok()) return e.status();
    *b = std::move(e).value();
  }
  return StereoMatcher(std::move(impl));
}

Expected<StereoResult> StereoMatcher::Compute(const ImageView& left, const ImageView& right) {
  const StereoOptions& o = impl_->options;
  NRSLAM_RETURN_IF_ERROR(CheckInputs(left, right, o));
  const bool cuda = impl_->ctx.is_cuda();
  // NRSLAM_STEREO_PROFILE=wall: wall time of the host steps of a CPU call, printed to stderr.
  const char* const profile_env = std::getenv("NRSLAM_STEREO_PROFILE");
  const bool kWall = profile_env != nullptr && std::string(profile_env) == "wall";
  using WallClock = std::chrono::steady_clock;
  const WallClock::time_point t_start = WallClock::now();
  WallClock::time_point t_grey = t_start, t_kernel = t_start, t_speckle = t_start;
  backends::StereoFrame frame;
  if (cuda) {  // dense grey images, uploaded as they are (the census kernel replicates borders)
    frame.left_grey = Grey(left, &impl_->grey[0], true).ptr<std::uint8_t>();
    frame.right_grey = Grey(right, &impl_->grey[1], true).ptr<std::uint8_t>();
  } else {
    PaddedGrey(left, &impl_->grey[0], &impl_->padded[0]);
    PaddedGrey(right, &impl_->grey[1], &impl_->padded[1]);
    frame.left_padded = impl_->padded[0].ptr<std::uint8_t>();
    frame.right_padded = impl_->padded[1].ptr<std::uint8_t>();
  }
  if (kWall) t_grey = WallClock::now();

  kernels::StereoParams p;
  p.width = left.width;
  p.height = left.height;
  p.pitch = left.width + 2 * kernels::kPadX;
  p.min_disp = o.min_disparity;
  p.num_disp = o.max_disparity - o.min_disparity;
  p.dstride = kernels::RoundUp8(p.num_disp);
  p.p1 = o.p1;
  p.p2 = o.p2;
  p.p2_gamma = o.p2_edge_gamma;
  p.uniqueness = o.uniqueness_ratio;
  p.subpixel = o.subpixel == SubpixelMethod::kNone ? 0 : (o.subpixel == SubpixelMethod::kParabola ? 1 : 2);
  p.lr_check = o.left_right_check ? 1 : 0;
  p.lr_max_diff = o.lr_max_diff;
  p.saturation = o.saturation_level;
  p.texture_min_sum = static_cast<int>(std::ceil(o.min_texture * (kernels::kCensusW - 1) * kernels::kCensusH));

  StereoResult result;
  {
    Impl::ResultSet* set = nullptr;
    for (auto& r : impl_->results)
      if (!set && Unshared(r.disparity) && Unshared(r.confidence) && Unshared(r.valid)) set = &r;
    for (auto& r : impl_->results)
      if (!set && r.disparity.empty()) set = &r;
    if (!set) {  // the caller holds both sets: keep them to the caller, allocate a new one
      set = &impl_->results[impl_->next_replaced];
      impl_->next_replaced ^= 1;
      *set = Impl::ResultSet{};
    }
    for (cv::Mat* m : {&set->disparity, &set->confidence, &set->valid})
      if (m->empty()) m->allocator = impl_->transfer_allocator;
    set->disparity.create(p.height, p.width, CV_32FC1);
    set->confidence.create(p.height, p.width, CV_32FC1);
    set->valid.create(p.height, p.width, CV_8UC1);
    result.disparity = set->disparity;
    result.confidence = set->confidence;
    result.valid = set->valid;
  }
  frame.out_disparity = result.disparity.ptr<float>();
  frame.out_confidence = result.confidence.ptr<float>();
  frame.out_valid = result.valid.ptr<std::uint8_t>();

  Status s;
  if (cuda) {
#if NRSLAM_WITH_CUDA
    backends::SpeckleParams sp;
    sp.window = o.speckle_window;
    sp.range = o.speckle_range;
    s = backends::cuda::ComputeStereo(impl_->ctx, p, o.num_paths, sp, frame, &impl_->ws);
#else
    s = Unavailable("StereoMatcher: built without CUDA");
#endif
    if (!s.ok()) return s.Prepend("StereoMatcher::Compute");
  } else {
    s = backends::cpu::ComputeStereo(impl_->ctx, p, o.num_paths, frame, &impl_->ws);
    if (!s.ok()) return s.Prepend("StereoMatcher::Compute");
    if (kWall) t_kernel = WallClock::now();
    detail::SpeckleFilter(impl_->ctx, frame.out_disparity, frame.out_confidence, frame.out_valid, p.width, p.height,
                          o.speckle_window, o.speckle_range, &impl_->speckle);
    if (kWall) t_speckle = WallClock::now();
  }
  result.backend = impl_->ctx.backend();
  result.valid_fraction = static_cast<double>(cv::countNonZero(result.valid)) / (static_cast<double>(p.width) * p.height);
  if (kWall && !cuda) {
    auto ms = [](WallClock::time_point a, WallClock::time_point b) {
      return std::chrono::duration<double, std::milli>(b - a).count();
    };
    const WallClock::time_point t_end = WallClock::now();
    std::fprintf(stderr, "stereo host wall: grey+pad %.2f results+kernel %.2f speckle %.2f count %.2f total %.2f ms\n",
                 ms(t_start, t_grey), ms(t_grey, t_kernel), ms(t_kernel, t_speckle), ms(t_speckle, t_end),
                 ms(t_start, t_end));
  }
  return result;
}

namespace {
Status CheckResultAndRig(const StereoResult& r, const StereoRig& rig, const char* where) {
  if (r.disparity.empty() || r.disparity.type() != CV_32FC1)
    return InvalidArgument(std::string(where) + ": the StereoResult has no CV_32FC1 disparity");
  if (r.valid.size() != r.disparity.size() || r.valid.type() != CV_8UC1)
    return InvalidArgument(std::string(where) + ": the StereoResult's validity mask does not match its disparity");
  Status s = rig.Validate();
  if (!s.ok()) return s.Prepend(where);
  if (rig.left.width != r.disparity.cols || rig.left.height != r.disparity.rows)
    return InvalidArgument(std::string(where) + ": rig image size " + std::to_string(rig.left.width) + "x" +
                           std::to_string(rig.left.height) + " differs from the disparity size " +
                           std::to_string(r.disparity.cols) + "x" + std::to_string(r.disparity.rows));
  return Status::Ok();
}
}  // namespace

namespace {
void DepthRows(const StereoResult& r, double fb, int y0, int y1, cv::Mat* depth) {
  for (int y = y0; y < y1; ++y) {
    const float* d = r.disparity.ptr<float>(y);
    const std::uint8_t* v = r.valid.ptr<std::uint8_t>(y);
    float* z = depth->ptr<float>(y);
    for (int x = 0; x < depth->cols; ++x) z[x] = v[x] && d[x] > 0 ? static_cast<float>(fb / d[x]) : 0.0f;
  }
}
}  // namespace

Expected<cv::Mat> DisparityToDepth(const StereoResult& r, const StereoRig& rig) {
  NRSLAM_RETURN_IF_ERROR(CheckResultAndRig(r, rig, "DisparityToDepth"));
  cv::Mat depth(r.disparity.size(), CV_32FC1);
  DepthRows(r, rig.left.fx * rig.baseline, 0, depth.rows, &depth);
  return depth;
}

Expected<cv::Mat> DisparityToDepth(const Context& ctx, const StereoResult& r, const StereoRig& rig) {
  if (!ctx.valid()) return InvalidArgument("DisparityToDepth: the Context is empty (use Context::Create)");
  NRSLAM_RETURN_IF_ERROR(CheckResultAndRig(r, rig, "DisparityToDepth"));
  cv::Mat depth(r.disparity.size(), CV_32FC1);
  const double fb = rig.left.fx * rig.baseline;
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, depth.rows, 16),
                      [&](const tbb::blocked_range<int>& b) { DepthRows(r, fb, b.begin(), b.end(), &depth); });
  });
  return depth;
}

Expected<PointCloud> DisparityToPointCloud(const StereoResult& r, const StereoRig& rig, const ImageView& left_image) {
  NRSLAM_RETURN_IF_ERROR(CheckResultAndRig(r, rig, "DisparityToPointCloud"));
  NRSLAM_RETURN_IF_ERROR(left_image.Validate("DisparityToPointCloud: left image"));
  if (left_image.width != r.disparity.cols || left_image.height != r.disparity.rows)
    return InvalidArgument("DisparityToPointCloud: left image size differs from the disparity size");
  if (left_image.format != PixelFormat::kBgr8 && left_image.format != PixelFormat::kGray8 &&
      left_image.format != PixelFormat::kRgb8)
    return InvalidArgument("DisparityToPointCloud: left image format " + std::string(ToString(left_image.format)) +
                           " is not gray8, bgr8 or rgb8");
  PointCloud cloud;
  auto& conf = cloud.scalars["confidence"];
  auto& disp = cloud.scalars["disparity_px"];
  const double fb = rig.left.fx * rig.baseline;
  for (int y = 0; y < r.disparity.rows; ++y) {
    const float* d = r.disparity.ptr<float>(y);
    const std::uint8_t* v = r.valid.ptr<std::uint8_t>(y);
    const float* c = r.confidence.empty() ? nullptr : r.confidence.ptr<float>(y);
    const std::uint8_t* px = left_image.row<std::uint8_t>(y);
    for (int x = 0; x < r.disparity.cols; ++x) {
      if (!v[x] || !(d[x] > 0)) continue;
      const double z = fb / d[x];
      const Eigen::Vector3d pt = rig.left.Unproject(x, y, z);
      cloud.positions.push_back(pt.cast<float>());
      Rgb8 col;
      if (left_image.format == PixelFormat::kGray8) {
        col.r = col.g = col.b = px[x];
      } else if (left_image.format == PixelFormat::kBgr8) {
        col.b = px[3 * x];
        col.g = px[3 * x + 1];
        col.r = px[3 * x + 2];
      } else {
        col.r = px[3 * x];
        col.g = px[3 * x + 1];
        col.b = px[3 * x + 2];
      }
      cloud.colors.push_back(col);
      conf.push_back(c ? c[x] : 1.0f);
      disp.push_back(d[x]);
    }
  }
  return cloud;
}

}  // namespace nrslam
