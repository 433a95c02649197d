// Native ORB front end: options, the deterministic sampling pattern, pyramid layout and budgets,
// backend dispatch and the (shared) finishing of matches: ratio test, mutual check and cap.
#include "nrslam/features/native_orb.hpp"

#include <algorithm>
#include <cmath>
#include <numeric>
#include <optional>
#include <opencv2/imgproc.hpp>
#include <string>

#include "backends/native_orb_ops.hpp"
#include "validate.hpp"

namespace nrslam {

namespace ko = kernels::orb;
namespace bo = backends::orb;

Status NativeOrbOptions::Validate() const {
  constexpr const char* kOwner = "NativeOrbOptions";
  NRSLAM_OPTION_GE(kOwner, max_features, 1);
  NRSLAM_CHECK_OPTION(kOwner, fast_threshold, fast_threshold >= 1 && fast_threshold <= 254, "in [1, 254]");
  NRSLAM_CHECK_OPTION(kOwner, num_levels, num_levels >= 1 && num_levels <= ko::kMaxLevels, "in [1, 8]");
  NRSLAM_CHECK_OPTION(kOwner, scale_factor, std::isfinite(scale_factor) && scale_factor > 1 && scale_factor <= 2,
                      "in (1, 2]");
  NRSLAM_CHECK_OPTION(kOwner, grid_cols, grid_cols >= 0 && grid_cols <= 64 && (grid_cols == 0) == (grid_rows == 0),
                      "in [0, 64], and 0 exactly when grid_rows is 0");
  NRSLAM_CHECK_OPTION(kOwner, grid_rows, grid_rows >= 0 && grid_rows <= 64, "in [0, 64]");
  return Status::Ok();
}

namespace {

// splitmix64: the pattern generator (fixed seed; the pattern is part of the descriptor's definition).
struct SplitMix {
  std::uint64_t s;
  std::uint64_t Next() {
    std::uint64_t z = (s += 0x9E3779B97F4A7C15ull);
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    return z ^ (z >> 31);
  }
  double Uniform() { return (static_cast<double>(Next() >> 11) + 0.5) * (1.0 / 9007199254740992.0); }
  double Gauss() {  // Box-Muller
    const double u = Uniform(), v = Uniform();
    return std::sqrt(-2.0 * std::log(u)) * std::cos(6.283185307179586 * v);
  }
};

// 256 test pairs drawn from an isotropic Gaussian (sigma = 31 / 5, BRIEF's G II), kept inside the
// test disc, the two points of a pair at least 2 px apart, no pair repeated.
std::vector<std::array<int, 4>> MakePattern() {
  SplitMix rng{0x6E72736C616D4F52ull};
  const double sigma = 31.0 / 5.0;
  const int r2 = ko::kTestRadius * ko::kTestRadius;
  std::vector<std::array<int, 4>> out;
  while (static_cast<int>(out.size()) < ko::kBits) {
    std::array<int, 4> t{};
    for (int& v : t) v = static_cast<int>(std::lround(rng.Gauss() * sigma));
    if (t[0] * t[0] + t[1] * t[1] > r2 || t[2] * t[2] + t[3] * t[3] > r2) continue;
    const int dx = t[0] - t[2], dy = t[1] - t[3];
    if (dx * dx + dy * dy < 4) continue;
    const bool dup = std::any_of(out.begin(), out.end(), [&](const std::array<int, 4>& o) {
      return (o == t) || (o[0] == t[2] && o[1] == t[3] && o[2] == t[0] && o[3] == t[1]);
    });
    if (!dup) out.push_back(t);
  }
  return out;
}

std::vector<ko::Test> MakeRotatedTests() {
  const auto base = MakePattern();
  std::vector<ko::Test> out(static_cast<std::size_t>(ko::kAngleBins) * ko::kBits);
  for (int b = 0; b < ko::kAngleBins; ++b) {
    const double a = 6.283185307179586 * b / ko::kAngleBins, c = std::cos(a), s = std::sin(a);
    auto rot = [&](int x, int y, std::int8_t* rx, std::int8_t* ry) {
      *rx = static_cast<std::int8_t>(std::lround(c * x - s * y));
      *ry = static_cast<std::int8_t>(std::lround(s * x + c * y));
    };
    for (int k = 0; k < ko::kBits; ++k) {
      ko::Test& t = out[static_cast<std::size_t>(b) * ko::kBits + k];
      rot(base[k][0], base[k][1], &t.x1, &t.y1);
      rot(base[k][2], base[k][3], &t.x2, &t.y2);
    }
  }
  return out;
}

constexpr int kMinLevelSide = 2 * ko::kEdge + 16;

ko::Pyramid BuildPyramid(int width, int height, const NativeOrbOptions& o) {
  ko::Pyramid P;
  int pw = width, ph = height;
  for (int l = 0; l < o.num_levels; ++l) {
    const double s = std::pow(o.scale_factor, l);
    const int w = static_cast<int>(std::lround(width / s)), h = static_cast<int>(std::lround(height / s));
    if (w < kMinLevelSide || h < kMinLevelSide) break;
    ko::Level& L = P.level[P.num_levels++];
    L.width = w;
    L.height = h;
    L.offset = P.total_pixels;
    P.total_pixels += static_cast<long long>(w) * h;
    L.inv_x16 = static_cast<int>(std::lround(65536.0 * pw / w));
    L.inv_y16 = static_cast<int>(std::lround(65536.0 * ph / h));
    L.scale_x = static_cast<float>(static_cast<double>(width) / w);
    L.scale_y = static_cast<float>(static_cast<double>(height) / h);
    L.cells_x = o.grid_cols > 0 ? o.grid_cols : 1;
    L.cells_y = o.grid_rows > 0 ? o.grid_rows : 1;
    pw = w;
    ph = h;
  }
  if (P.num_levels == 0) return P;
  // Budgets: geometric series with ratio 1 / scale_factor summing to max_features.
  const double f = 1.0 / o.scale_factor;
  const double n0 = o.max_features * (1 - f) / (1 - std::pow(f, P.num_levels));
  int used = 0, seg = 0;
  for (int l = 0; l < P.num_levels; ++l) {
    ko::Level& L = P.level[l];
    int n = l + 1 == P.num_levels ? o.max_features - used : static_cast<int>(std::lround(n0 * std::pow(f, l)));
    n = std::max(0, std::min(n, o.max_features - used));
    used += n;
    const int cells = L.cells_x * L.cells_y;
    L.per_cell = n == 0 ? 0 : std::max(1, n / cells);
    L.segment0 = seg;
    seg += cells;
  }
  return P;
}

Status CheckImage(const cv::Mat& im, const char* where) {
  if (im.empty()) return InvalidArgument(std::string(where) + ": image is empty");
  if (im.depth() != CV_8U || (im.channels() != 1 && im.channels() != 3))
    return InvalidArgument(std::string(where) + ": image must be 8-bit gray or BGR, got type " +
                           std::to_string(im.type()));
  if (static_cast<long long>(im.cols) * im.rows >= (1ll << ko::kScoreShift))
    return InvalidArgument(std::string(where) + ": image " + std::to_string(im.cols) + "x" + std::to_string(im.rows) +
                           " has more than 2^25 pixels");
  return Status::Ok();
}

}  // namespace

struct NativeOrb::State {
  std::vector<ko::Test> tests = MakeRotatedTests();
  std::unique_ptr<bo::Workspace> cpu_ws, cuda_ws;
  std::vector<bo::BestMatch> ab, ba;
  std::optional<Context> cpu_fallback;  // CUDA object matching host-only sets
};

std::vector<std::array<int, 4>> NativeOrb::SamplingPattern() { return MakePattern(); }

Expected<NativeOrb> NativeOrb::Create(const Context& ctx, const NativeOrbOptions& options) {
  if (!ctx.valid()) return InvalidArgument("NativeOrb::Create: the context is empty");
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  NativeOrb o;
  o.ctx_ = ctx;
  o.options_ = options;
  o.state_ = std::make_shared<State>();
  return o;
}

Expected<NativeOrbFeatures> NativeOrb::Detect(const cv::Mat& image) const {
  NRSLAM_RETURN_IF_ERROR(CheckImage(image, "NativeOrb::Detect"));
  cv::Mat g;
  if (image.channels() == 3) cv::cvtColor(image, g, cv::COLOR_BGR2GRAY); else g = image;
  if (!g.isContinuous()) g = g.clone();
  const ko::Pyramid P = BuildPyramid(g.cols, g.rows, options_);
  bo::DetectArgs args;
  args.gray = g.ptr<std::uint8_t>();
  args.pyramid = &P;
  args.fast_threshold = options_.fast_threshold;
  args.max_features = options_.max_features;
  args.tests = state_->tests.data();
  bo::DetectResult r;
  NativeOrbFeatures out;
  out.image_width = g.cols;
  out.image_height = g.rows;
  out.backend = ctx_.backend();
#if NRSLAM_WITH_CUDA
  if (ctx_.is_cuda()) {
    Status s = bo::cuda::Detect(ctx_, args, &state_->cuda_ws, &r);
    if (!s.ok()) return s.Prepend("NativeOrb::Detect");
  } else
#endif
  {
    NRSLAM_RETURN_IF_ERROR(bo::cpu::Detect(ctx_, args, &state_->cpu_ws, &r));
  }
  out.keypoints.resize(r.keypoints.size());
  for (std::size_t i = 0; i < r.keypoints.size(); ++i) {
    const ko::Keypoint& k = r.keypoints[i];
    NativeOrbKeypoint& o = out.keypoints[i];
    o.x = k.x;
    o.y = k.y;
    o.angle_deg = k.angle_deg;
    o.response = k.response;
    o.level = k.level;
    o.size = 31.0f * P.level[k.level].scale_x;
  }
  out.descriptors = std::move(r.descriptors);
  out.device = std::move(r.device);
  return out;
}

Expected<NativeOrbMatches> NativeOrb::Match(const NativeOrbFeatures& a, const NativeOrbFeatures& b,
                                            const NativeOrbMatchOptions& o) const {
  if (o.max_matches < 1)
    return InvalidArgument("NativeOrbMatchOptions.max_matches = " + std::to_string(o.max_matches) + ": must be >= 1");
  if (!(o.ratio > 0 && o.ratio <= 1))
    return InvalidArgument("NativeOrbMatchOptions.ratio = " + std::to_string(o.ratio) + ": must be in (0, 1]");
  if (a.descriptors.size() != a.keypoints.size() || b.descriptors.size() != b.keypoints.size())
    return InvalidArgument("NativeOrb::Match: descriptor and keypoint counts differ");
  const int na = static_cast<int>(a.descriptors.size()), nb = static_cast<int>(b.descriptors.size());
  NativeOrbMatches out;
  out.backend = BackendKind::kCpu;
  if (na < 2 || nb < 2) return out;
  auto& ab = state_->ab;
  auto& ba = state_->ba;
  ab.assign(na, {});
  ba.assign(nb, {});
  bool done = false;
#if NRSLAM_WITH_CUDA
  if (ctx_.is_cuda() && a.device && b.device) {
    const auto* da = static_cast<const bo::DeviceDescriptors*>(a.device.get());
    const auto* db = static_cast<const bo::DeviceDescriptors*>(b.device.get());
    if (da->owner == state_->cuda_ws.get() && db->owner == state_->cuda_ws.get() && da->count == na &&
        db->count == nb) {
      Status s = bo::cuda::Match(ctx_, *da, *db, &state_->cuda_ws, ab.data(), o.mutual_check ? ba.data() : nullptr);
      if (!s.ok()) return s.Prepend("NativeOrb::Match");
      out.backend = BackendKind::kCuda;
      done = true;
    }
  }
#endif
  if (!done) {
    if (ctx_.is_cuda() && !state_->cpu_fallback) state_->cpu_fallback = Context::Cpu();
    const Context& cpu = ctx_.is_cuda() ? *state_->cpu_fallback : ctx_;
    NRSLAM_RETURN_IF_ERROR(bo::cpu::Match(cpu, a.descriptors.data(), na, b.descriptors.data(), nb, ab.data(),
                                          o.mutual_check ? ba.data() : nullptr));
  }
  NativeOrbMatches f = bo::FilterBestMatches(ab.data(), na, o.mutual_check ? ba.data() : nullptr, o);
  f.backend = out.backend;
  return f;
}

namespace backends::orb {

NativeOrbMatches FilterBestMatches(const BestMatch* ab, int na, const BestMatch* ba, const NativeOrbMatchOptions& o) {
  NativeOrbMatches out;
  struct M {
    int a, b, d;
  };
  std::vector<M> kept;
  kept.reserve(na);
  for (int i = 0; i < na; ++i) {
    const BestMatch& m = ab[i];
    if (m.index < 0) continue;
    if (o.ratio < 1 && !(static_cast<double>(m.best) < o.ratio * m.second)) {
      ++out.rejected_ratio;
      continue;
    }
    if (o.mutual_check && ba != nullptr && ba[m.index].index != i) {
      ++out.rejected_mutual;
      continue;
    }
    kept.push_back({i, m.index, m.best});
  }
  std::stable_sort(kept.begin(), kept.end(), [](const M& x, const M& y) { return x.d < y.d; });
  if (static_cast<int>(kept.size()) > o.max_matches) {
    out.capped = static_cast<int>(kept.size()) - o.max_matches;
    kept.resize(o.max_matches);
  }
  for (const M& m : kept) {
    out.index_a.push_back(m.a);
    out.index_b.push_back(m.b);
    out.distance.push_back(m.d);
  }
  return out;
}

}  // namespace backends::orb

}  // namespace nrslam
