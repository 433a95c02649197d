// nrslam_stereo_eval: dense stereo of one rectified pair with nrslam's StereoMatcher and, in the
// same run and with the same disparity range, OpenCV's StereoSGBM baseline; both scored against
// ground-truth disparity.
//
//   nrslam_stereo_eval --left L --right R --gt GT [--gt-format png|pgm4|pfm|kitti16|tiff]
//                      [--min-disp A --max-disp B] [--backend auto|cpu|cuda] [--json FILE]
//                      [--out-png FILE] [--paths 4|8] [--repeats N]
//
// GT formats (0 = no GT in all of them): kitti16 uint16 value/256 px; pgm4 8-bit value/4 px;
// png 8-bit value = px; pfm float px, rows stored bottom-up, inf = none; tiff float px.
// Without --gt-format the extension decides (.pfm, .tif/.tiff, .pgm = pgm4, .png 8-bit = png,
// .png 16-bit = kitti16). Without a range: [0, GT max + 1 rounded up to 16).
// Metrics over the pixels with GT: bad-1/2/3 (% with |d - gt| > t, an invalid pixel counts as
// bad), EPE (mean |d - gt|, an invalid pixel contributes gt), density (% of GT pixels with a
// valid estimate). Times are the median of --repeats runs after one warm-up run.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "nrslam/nrslam.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"

namespace {

using nrslam::Expected;
using nrslam::Status;

struct Args {
  std::string left, right, gt, gt_format, backend = "auto", json, out_png;
  bool has_min = false, has_max = false;
  int min_disp = 0, max_disp = 0;
  int paths = nrslam::StereoOptions{}.num_paths;  // the library default
  int repeats = 3;
};

void Usage() {
  std::fprintf(stderr,
               "usage: nrslam_stereo_eval --left L --right R --gt GT [--gt-format png|pgm4|pfm|kitti16|tiff]\n"
               "                          [--min-disp A --max-disp B] [--backend auto|cpu|cuda] [--json FILE]\n"
               "                          [--out-png FILE] [--paths 4|8] [--repeats N]\n");
}

Expected<int> ParseInt(const std::string& flag, const std::string& v) {
  try {
    std::size_t n = 0;
    const int i = std::stoi(v, &n);
    if (n != v.size()) throw std::invalid_argument(v);
    return i;
  } catch (...) {
    return nrslam::InvalidArgument(flag + ": '" + v + "' is not an integer");
  }
}

Expected<Args> ParseArgs(int argc, char** argv) {
  Args a;
  for (int i = 1; i < argc; ++i) {
    const std::string k = argv[i];
    if (k == "--help" || k == "-h") return nrslam::InvalidArgument("help");
    if (i + 1 >= argc) return nrslam::InvalidArgument(k + " needs a value");
    const std::string v = argv[++i];
    if (k == "--left") a.left = v;
    else if (k == "--right") a.right = v;
    else if (k == "--gt") a.gt = v;
    else if (k == "--gt-format") a.gt_format = v;
    else if (k == "--backend") a.backend = v;
    else if (k == "--json") a.json = v;
    else if (k == "--out-png") a.out_png = v;
    else if (k == "--min-disp" || k == "--max-disp" || k == "--paths" || k == "--repeats") {
      auto n = ParseInt(k, v);
      if (!n.ok()) return n.status();
      if (k == "--min-disp") a.min_disp = *n, a.has_min = true;
      else if (k == "--max-disp") a.max_disp = *n, a.has_max = true;
      else if (k == "--paths") a.paths = *n;
      else a.repeats = *n;
    } else {
      return nrslam::InvalidArgument("unknown option " + k);
    }
  }
  if (a.left.empty() || a.right.empty() || a.gt.empty())
    return nrslam::InvalidArgument("--left, --right and --gt are required");
  if (a.repeats < 1) return nrslam::InvalidArgument("--repeats must be >= 1");
  return a;
}

std::string Lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return static_cast<char>(std::tolower(c)); });
  return s;
}

Expected<cv::Mat> ReadPfm(const std::string& path) {
  std::ifstream f(path, std::ios::binary);
  if (!f) return nrslam::IoError(path + ": cannot open");
  std::string magic;
  int w = 0, h = 0;
  double scale = 0;
  f >> magic >> w >> h >> scale;
  if (!f || (magic != "Pf" && magic != "PF") || w <= 0 || h <= 0 || scale == 0)
    return nrslam::IoError(path + ": not a PFM file (bad header)");
  f.get();  // the single whitespace byte after the scale
  const int ch = magic == "PF" ? 3 : 1;
  std::vector<float> data(static_cast<std::size_t>(w) * h * ch);
  f.read(reinterpret_cast<char*>(data.data()), static_cast<std::streamsize>(data.size() * sizeof(float)));
  if (!f) return nrslam::IoError(path + ": truncated PFM data (" + std::to_string(w) + "x" + std::to_string(h) + ")");
  const bool little = scale < 0;
  const bool host_little = [] {
    const std::uint16_t one = 1;
    std::uint8_t b;
    std::memcpy(&b, &one, 1);
    return b == 1;
  }();
  cv::Mat out(h, w, CV_32FC1);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      float v = data[(static_cast<std::size_t>(y) * w + x) * ch];
      if (little != host_little) {
        std::uint32_t u;
        std::memcpy(&u, &v, 4);
        u = __builtin_bswap32(u);
        std::memcpy(&v, &u, 4);
      }
      out.at<float>(h - 1 - y, x) = std::isfinite(v) ? v : 0.0f;  // bottom-up rows; inf = no GT
    }
  return out;
}

// GT disparity in px, CV_32FC1, 0 = none.
Expected<cv::Mat> ReadGt(const std::string& path, std::string format) {
  if (format.empty()) {
    const std::string ext = Lower(path.substr(path.find_last_of('.') + 1));
    if (ext == "pfm") format = "pfm";
    else if (ext == "tif" || ext == "tiff") format = "tiff";
    else if (ext == "pgm") format = "pgm4";
    else if (ext == "png") {
      const cv::Mat probe = cv::imread(path, cv::IMREAD_UNCHANGED);
      format = !probe.empty() && probe.depth() == CV_16U ? "kitti16" : "png";
    } else {
      return nrslam::InvalidArgument(path + ": cannot infer the GT format from the extension; pass --gt-format");
    }
  }
  if (format == "pfm") return ReadPfm(path);
  const cv::Mat raw = cv::imread(path, cv::IMREAD_UNCHANGED);
  if (raw.empty()) return nrslam::IoError(path + ": cannot read the GT image");
  if (raw.channels() != 1)
    return nrslam::InvalidArgument(path + ": GT must have one channel, it has " + std::to_string(raw.channels()));
  cv::Mat gt;
  if (format == "kitti16") {
    if (raw.depth() != CV_16U) return nrslam::InvalidArgument(path + ": kitti16 GT must be 16-bit");
    raw.convertTo(gt, CV_32F, 1.0 / 256.0);
  } else if (format == "pgm4" || format == "png") {
    if (raw.depth() != CV_8U) return nrslam::InvalidArgument(path + ": " + format + " GT must be 8-bit");
    raw.convertTo(gt, CV_32F, format == "pgm4" ? 0.25 : 1.0);
  } else if (format == "tiff") {
    if (raw.depth() != CV_32F) return nrslam::InvalidArgument(path + ": tiff GT must be 32-bit float");
    gt = raw.clone();
    cv::patchNaNs(gt, 0.0);
    for (int y = 0; y < gt.rows; ++y)
      for (int x = 0; x < gt.cols; ++x)
        if (!std::isfinite(gt.at<float>(y, x))) gt.at<float>(y, x) = 0;
  } else {
    return nrslam::InvalidArgument("--gt-format '" + format + "' is not png, pgm4, pfm, kitti16 or tiff");
  }
  return gt;
}

struct Metrics {
  double bad1 = 0, bad2 = 0, bad3 = 0, epe = 0, density = 0;
  long gt_pixels = 0;
};

Metrics Score(const cv::Mat& disp, const cv::Mat& valid, const cv::Mat& gt) {
  Metrics m;
  long n = 0, b1 = 0, b2 = 0, b3 = 0, nv = 0;
  double epe = 0;
  for (int y = 0; y < gt.rows; ++y)
    for (int x = 0; x < gt.cols; ++x) {
      const float g = gt.at<float>(y, x);
      if (!(g > 0)) continue;
      ++n;
      double e;
      if (valid.at<std::uint8_t>(y, x)) {
        ++nv;
        e = std::fabs(disp.at<float>(y, x) - g);
      } else {
        e = g;
        ++b1, ++b2, ++b3;
        epe += e;
        continue;
      }
      epe += e;
      b1 += e > 1.0;
      b2 += e > 2.0;
      b3 += e > 3.0;
    }
  m.gt_pixels = n;
  if (n == 0) return m;
  m.bad1 = 100.0 * b1 / n;
  m.bad2 = 100.0 * b2 / n;
  m.bad3 = 100.0 * b3 / n;
  m.epe = epe / n;
  m.density = 100.0 * nv / n;
  return m;
}

double Median(std::vector<double> v) {
  std::sort(v.begin(), v.end());
  return v[v.size() / 2];
}

// Blue -> cyan -> green -> yellow -> red for t in [0, 1].
cv::Vec3b Colour(double t) {
  t = std::clamp(t, 0.0, 1.0);
  const double r = std::clamp(std::min(4 * t - 2, -4 * t + 5), 0.0, 1.0);
  const double g = std::clamp(std::min(4 * t, -4 * t + 4), 0.0, 1.0);
  const double b = std::clamp(std::min(4 * t + 1, -4 * t + 3), 0.0, 1.0);
  return {static_cast<uchar>(255 * b), static_cast<uchar>(255 * g), static_cast<uchar>(255 * r)};
}

// Colour-mapped image of `v` over [lo, hi] (invalid/no-data black) with a labelled bar below.
cv::Mat ColourMap(const cv::Mat& v, const cv::Mat& mask, double lo, double hi, const std::string& title) {
  const int bar_h = 34;
  cv::Mat out(v.rows + bar_h, v.cols, CV_8UC3, cv::Scalar(0, 0, 0));
  for (int y = 0; y < v.rows; ++y)
    for (int x = 0; x < v.cols; ++x)
      if (mask.at<std::uint8_t>(y, x)) out.at<cv::Vec3b>(y, x) = Colour((v.at<float>(y, x) - lo) / (hi - lo));
  out.rowRange(v.rows, out.rows).setTo(cv::Scalar(255, 255, 255));
  const int x0 = 40, x1 = std::max(x0 + 10, v.cols - 40);
  for (int x = x0; x < x1; ++x)
    for (int y = v.rows + 4; y < v.rows + 14; ++y)
      out.at<cv::Vec3b>(y, x) = Colour(static_cast<double>(x - x0) / (x1 - x0 - 1));
  auto label = [&](const std::string& s, int x) {
    cv::putText(out, s, {x, v.rows + 28}, cv::FONT_HERSHEY_SIMPLEX, 0.4, cv::Scalar(0, 0, 0), 1, cv::LINE_AA);
  };
  std::ostringstream a, b;
  a.precision(3);
  b.precision(3);
  a << lo;
  b << hi;
  label(a.str(), 2);
  label(b.str(), std::max(0, x1 - 10));
  label(title, std::max(0, v.cols / 2 - 60));
  return out;
}

std::string JsonEscape(const std::string& s) {
  std::string o;
  for (char c : s) {
    if (c == '"' || c == '\\') o += '\\';
    o += c;
  }
  return o;
}

struct Record {
  std::string method;
  Metrics m;
  double ms = 0;
  std::vector<std::pair<std::string, std::string>> params;  // value already JSON-encoded
};

std::string RecordJson(const Record& r) {
  std::ostringstream os;
  os.precision(6);
  os << "{\"method\": \"" << r.method << "\", \"bad1\": " << r.m.bad1 << ", \"bad2\": " << r.m.bad2
     << ", \"bad3\": " << r.m.bad3 << ", \"epe\": " << r.m.epe << ", \"density\": " << r.m.density
     << ", \"ms\": " << r.ms << ", \"params\": {";
  for (std::size_t i = 0; i < r.params.size(); ++i)
    os << (i ? ", " : "") << "\"" << r.params[i].first << "\": " << r.params[i].second;
  os << "}}";
  return os.str();
}

std::string Str(const std::string& s) {
  std::string o = JsonEscape(s);
  o.insert(o.begin(), '"');
  o.push_back('"');
  return o;
}
template <typename T>
std::string Num(T v) {
  std::ostringstream os;
  os << v;
  return os.str();
}

int Fail(const Status& s) {
  std::fprintf(stderr, "nrslam_stereo_eval: %s\n", s.ToString().c_str());
  return s.code() == nrslam::StatusCode::kInvalidArgument ? 2 : 1;
}

}  // namespace

int main(int argc, char** argv) {
  auto args_or = ParseArgs(argc, argv);
  if (!args_or.ok()) {
    Usage();
    if (args_or.status().message() == "help") return 0;
    return Fail(args_or.status());
  }
  const Args a = *args_or;
  cv::Mat left = cv::imread(a.left, cv::IMREAD_UNCHANGED);
  cv::Mat right = cv::imread(a.right, cv::IMREAD_UNCHANGED);
  if (left.empty()) return Fail(nrslam::IoError(a.left + ": cannot read the left image"));
  if (right.empty()) return Fail(nrslam::IoError(a.right + ": cannot read the right image"));
  for (cv::Mat* m : {&left, &right})
    if (m->channels() == 4) cv::cvtColor(*m, *m, cv::COLOR_BGRA2BGR);
  auto gt_or = ReadGt(a.gt, a.gt_format);
  if (!gt_or.ok()) return Fail(gt_or.status());
  const cv::Mat gt = *gt_or;
  if (gt.size() != left.size())
    return Fail(nrslam::InvalidArgument(a.gt + ": GT is " + std::to_string(gt.cols) + "x" + std::to_string(gt.rows) +
                                        " but the left image is " + std::to_string(left.cols) + "x" +
                                        std::to_string(left.rows)));
  double gt_max = 0;
  cv::minMaxLoc(gt, nullptr, &gt_max);
  const int min_disp = a.has_min ? a.min_disp : 0;
  const int max_disp = a.has_max ? a.max_disp : ((static_cast<int>(std::ceil(gt_max)) + 1 + 15) / 16) * 16;

  auto kind = nrslam::ParseBackendKind(a.backend);
  if (!kind.ok()) return Fail(kind.status());
  nrslam::ContextOptions co;
  co.backend = *kind;
  auto ctx = nrslam::Context::Create(co);
  if (!ctx.ok()) return Fail(ctx.status());

  nrslam::StereoOptions opt;
  opt.min_disparity = min_disp;
  opt.max_disparity = max_disp;
  opt.num_paths = a.paths;
  auto matcher = nrslam::StereoMatcher::Create(*ctx, opt);
  if (!matcher.ok()) return Fail(matcher.status());

  std::printf("pair %s | %s, %dx%d, %d channel(s), GT %s (max %.2f px), range [%d, %d)\n", a.left.c_str(),
              a.right.c_str(), left.cols, left.rows, left.channels(), a.gt.c_str(), gt_max, min_disp, max_disp);

  // nrslam
  nrslam::StereoResult res;
  std::vector<double> times;
  for (int i = 0; i <= a.repeats; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    auto r = matcher->Compute(left, right);
    const auto t1 = std::chrono::steady_clock::now();
    if (!r.ok()) return Fail(r.status());
    if (i > 0) times.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
    res = std::move(r).value();
  }
  Record ours;
  ours.method = "nrslam";
  ours.m = Score(res.disparity, res.valid, gt);
  ours.ms = Median(times);
  ours.params = {{"backend", Str(std::string(nrslam::ToString(res.backend)))},
                 {"device", Str(ctx->device_name())},
                 {"min_disparity", Num(opt.min_disparity)},
                 {"max_disparity", Num(opt.max_disparity)},
                 {"census", Str("9x7")},
                 {"num_paths", Num(opt.num_paths)},
                 {"p1", Num(opt.p1)},
                 {"p2", Num(opt.p2)},
                 {"p2_edge_gamma", Num(opt.p2_edge_gamma)},
                 {"uniqueness_ratio", Num(opt.uniqueness_ratio)},
                 {"subpixel", Str(std::string(nrslam::ToString(opt.subpixel)))},
                 {"left_right_check", opt.left_right_check ? "true" : "false"},
                 {"lr_max_diff", Num(opt.lr_max_diff)},
                 {"speckle_window", Num(opt.speckle_window)},
                 {"speckle_range", Num(opt.speckle_range)},
                 {"saturation_level", Num(opt.saturation_level)},
                 {"min_texture", Num(opt.min_texture)},
                 {"repeats", Num(a.repeats)}};

  // OpenCV StereoSGBM baseline, same range (numDisparities rounded up to a multiple of 16 as
  // OpenCV requires; disparities outside [min, max) are then marked invalid).
  const int cn = left.channels();
  const int num_disp_cv = ((max_disp - min_disp + 15) / 16) * 16;
  auto sgbm = cv::StereoSGBM::create(min_disp, num_disp_cv, 5, 8 * cn * 25, 32 * cn * 25, 1, 0, 10, 100, 2,
                                     cv::StereoSGBM::MODE_SGBM_3WAY);
  cv::Mat raw;
  times.clear();
  for (int i = 0; i <= a.repeats; ++i) {
    const auto t0 = std::chrono::steady_clock::now();
    sgbm->compute(left, right, raw);
    const auto t1 = std::chrono::steady_clock::now();
    if (i > 0) times.push_back(std::chrono::duration<double, std::milli>(t1 - t0).count());
  }
  cv::Mat sgbm_disp(raw.size(), CV_32FC1), sgbm_valid(raw.size(), CV_8UC1);
  for (int y = 0; y < raw.rows; ++y)
    for (int x = 0; x < raw.cols; ++x) {
      const short v = raw.at<short>(y, x);
      const float d = v / 16.0f;
      const bool ok = v >= min_disp * 16 && d < max_disp;
      sgbm_valid.at<std::uint8_t>(y, x) = ok ? 255 : 0;
      sgbm_disp.at<float>(y, x) = ok ? d : NAN;
    }
  Record cvr;
  cvr.method = "opencv_sgbm";
  cvr.m = Score(sgbm_disp, sgbm_valid, gt);
  cvr.ms = Median(times);
  cvr.params = {{"backend", Str("cpu")},
                {"threads", Num(cv::getNumThreads())},
                {"mode", Str("SGBM_3WAY")},
                {"minDisparity", Num(min_disp)},
                {"numDisparities", Num(num_disp_cv)},
                {"blockSize", "5"},
                {"cn", Num(cn)},
                {"P1", Num(8 * cn * 25)},
                {"P2", Num(32 * cn * 25)},
                {"disp12MaxDiff", "1"},
                {"preFilterCap", "0"},
                {"uniquenessRatio", "10"},
                {"speckleWindowSize", "100"},
                {"speckleRange", "2"},
                {"repeats", Num(a.repeats)}};

  std::printf("opencv_sgbm params: mode SGBM_3WAY, minDisparity %d, numDisparities %d, blockSize 5, P1 %d, P2 %d, "
              "uniquenessRatio 10, speckleWindowSize 100, speckleRange 2, disp12MaxDiff 1, preFilterCap 0, "
              "threads %d\n",
              min_disp, num_disp_cv, 8 * cn * 25, 32 * cn * 25, cv::getNumThreads());
  std::printf("nrslam params: %d paths, P1 %d, P2 %d, gamma %d, uniqueness %d, sub-pixel %s, LR %d, speckle %d/%.1f, "
              "backend %s (%s)\n",
              opt.num_paths, opt.p1, opt.p2, opt.p2_edge_gamma, opt.uniqueness_ratio,
              std::string(nrslam::ToString(opt.subpixel)).c_str(), opt.left_right_check ? 1 : 0, opt.speckle_window,
              opt.speckle_range, std::string(nrslam::ToString(res.backend)).c_str(), ctx->device_name().c_str());
  std::printf("%-12s %8s %8s %8s %8s %9s %10s\n", "method", "bad1%", "bad2%", "bad3%", "EPE", "density%", "ms");
  for (const Record* r : {&ours, &cvr})
    std::printf("%-12s %8.2f %8.2f %8.2f %8.3f %9.2f %10.1f\n", r->method.c_str(), r->m.bad1, r->m.bad2, r->m.bad3,
                r->m.epe, r->m.density, r->ms);
  std::printf("GT pixels %ld\n", ours.m.gt_pixels);

  if (!a.json.empty()) {
    std::ofstream f(a.json);
    if (!f) return Fail(nrslam::IoError(a.json + ": cannot write"));
    f << "{\"left\": " << Str(a.left) << ", \"right\": " << Str(a.right) << ", \"gt\": " << Str(a.gt)
      << ", \"width\": " << left.cols << ", \"height\": " << left.rows << ", \"min_disp\": " << min_disp
      << ", \"max_disp\": " << max_disp << ", \"gt_pixels\": " << ours.m.gt_pixels << ",\n \"records\": [\n  "
      << RecordJson(ours) << ",\n  " << RecordJson(cvr) << "\n]}\n";
    if (!f) return Fail(nrslam::IoError(a.json + ": write failed"));
    std::printf("wrote %s\n", a.json.c_str());
  }
  if (!a.out_png.empty()) {
    const std::string stem = a.out_png.size() > 4 && Lower(a.out_png.substr(a.out_png.size() - 4)) == ".png"
                                 ? a.out_png.substr(0, a.out_png.size() - 4)
                                 : a.out_png;
    const double hi = std::max<double>(max_disp, min_disp + 1);
    cv::Mat err(gt.size(), CV_32FC1, cv::Scalar(0)), err_mask(gt.size(), CV_8UC1, cv::Scalar(0));
    cv::Mat err_cv = err.clone(), err_cv_mask = err_mask.clone();
    for (int y = 0; y < gt.rows; ++y)
      for (int x = 0; x < gt.cols; ++x) {
        const float g = gt.at<float>(y, x);
        if (!(g > 0)) continue;
        err_mask.at<std::uint8_t>(y, x) = err_cv_mask.at<std::uint8_t>(y, x) = 255;
        // Invalid pixels show as the largest error.
        err.at<float>(y, x) = res.valid.at<std::uint8_t>(y, x) ? std::fabs(res.disparity.at<float>(y, x) - g) : 4.f;
        err_cv.at<float>(y, x) = sgbm_valid.at<std::uint8_t>(y, x) ? std::fabs(sgbm_disp.at<float>(y, x) - g) : 4.f;
      }
    const std::vector<std::pair<std::string, cv::Mat>> outs = {
        {a.out_png, ColourMap(res.disparity, res.valid, min_disp, hi, "nrslam disparity px")},
        {stem + "_error.png", ColourMap(err, err_mask, 0, 4, "nrslam |error| px (invalid=4)")},
        {stem + "_sgbm.png", ColourMap(sgbm_disp, sgbm_valid, min_disp, hi, "opencv_sgbm disparity px")},
        {stem + "_sgbm_error.png", ColourMap(err_cv, err_cv_mask, 0, 4, "opencv_sgbm |error| px (invalid=4)")}};
    for (const auto& [path, img] : outs) {
      if (!cv::imwrite(path, img)) return Fail(nrslam::IoError(path + ": cannot write"));
      std::printf("wrote %s\n", path.c_str());
    }
  }
  return 0;
}
