#include "nrslam/io/visualize.hpp"

#include <algorithm>
#include <cmath>
#include <cstdio>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include <vector>

#include "validate.hpp"

namespace nrslam::io {
namespace {

int CvColormap(Colormap c) {
  switch (c) {
    case Colormap::kTurbo: return cv::COLORMAP_TURBO;
    case Colormap::kViridis: return cv::COLORMAP_VIRIDIS;
    case Colormap::kInferno: return cv::COLORMAP_INFERNO;
    case Colormap::kJet: return cv::COLORMAP_JET;
    case Colormap::kGray: return -1;
  }
  return cv::COLORMAP_TURBO;
}

Expected<cv::Mat> ToFloat(const cv::Mat& values, const char* where) {
  if (values.empty()) return InvalidArgument(std::string(where) + ": the value image is empty");
  if (values.channels() != 1)
    return InvalidArgument(std::string(where) + ": the value image has " + std::to_string(values.channels()) +
                           " channels; expected 1");
  const int d = values.depth();
  if (d != CV_32F && d != CV_64F && d != CV_16U && d != CV_8U)
    return InvalidArgument(std::string(where) + ": unsupported value type " + cv::typeToString(values.type()));
  cv::Mat f;
  values.convertTo(f, CV_32F);
  return f;
}

bool Valid(float v, bool zero_invalid) { return std::isfinite(v) && !(zero_invalid && v == 0.f); }

std::string FormatValue(double v, double range) {
  int decimals = static_cast<int>(std::ceil(2.0 - std::log10(std::max(range, 1e-12))));
  decimals = std::clamp(decimals, 0, 6);
  char buf[48];
  std::snprintf(buf, sizeof(buf), "%.*f", decimals, v);
  return buf;
}

// One row of the colour map for t in [0, 1] (BGR).
cv::Vec3b MapColor(float t, int cmap) {
  const auto g = static_cast<std::uint8_t>(std::lround(std::clamp(t, 0.f, 1.f) * 255.f));
  if (cmap < 0) return {g, g, g};
  cv::Mat one(1, 1, CV_8UC1, cv::Scalar(g)), out;
  cv::applyColorMap(one, out, cmap);
  return out.at<cv::Vec3b>(0, 0);
}

}  // namespace

Status ColorBarOptions::Validate() const {
  NRSLAM_OPTION_GE("ColorBarOptions", bar_width_px, 4);
  NRSLAM_OPTION_GE("ColorBarOptions", num_labels, 2);
  return Status::Ok();
}

Expected<cv::Mat> ColorizeWithBar(const cv::Mat& values, float vmin, float vmax, std::string_view label,
                                  const ColorBarOptions& options) {
  const char* where = "ColorizeWithBar";
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  if (!std::isfinite(vmin) || !std::isfinite(vmax) || !(vmin < vmax))
    return InvalidArgument(std::string(where) + ": range [" + std::to_string(vmin) + ", " + std::to_string(vmax) +
                           "] must be finite with vmin < vmax");
  auto fv = ToFloat(values, where);
  if (!fv.ok()) return fv.status();
  const cv::Mat& v = *fv;
  const int W = v.cols, H = v.rows;
  const int cmap = CvColormap(options.colormap);

  // The map: values -> 8 bit -> colour map; invalid pixels painted afterwards.
  cv::Mat u8(H, W, CV_8UC1);
  cv::Mat invalid(H, W, CV_8UC1, cv::Scalar(0));
  std::size_t n_invalid = 0;
  const float inv_range = 1.f / (vmax - vmin);
  for (int r = 0; r < H; ++r) {
    const float* s = v.ptr<float>(r);
    auto* d = u8.ptr<std::uint8_t>(r);
    auto* m = invalid.ptr<std::uint8_t>(r);
    for (int c = 0; c < W; ++c) {
      if (!Valid(s[c], options.zero_is_invalid)) {
        m[c] = 255;
        d[c] = 0;
        ++n_invalid;
        continue;
      }
      const float t = std::clamp((s[c] - vmin) * inv_range, 0.f, 1.f);
      d[c] = static_cast<std::uint8_t>(std::lround(t * 255.f));
    }
  }
  cv::Mat colored;
  if (cmap < 0) cv::cvtColor(u8, colored, cv::COLOR_GRAY2BGR);
  else cv::applyColorMap(u8, colored, cmap);
  const cv::Scalar inv_bgr(options.invalid_color.b, options.invalid_color.g, options.invalid_color.r);
  colored.setTo(inv_bgr, invalid);

  // Layout: title strip on top; map on the left; bar and labels on the right.
  const double font_scale = 0.4;
  const int font = cv::FONT_HERSHEY_SIMPLEX;
  int baseline = 0;
  const cv::Size digit = cv::getTextSize("0", font, font_scale, 1, &baseline);
  const int line_h = digit.height + baseline + 4;
  const int title_h = line_h + 6;
  const int pad = 8;
  std::vector<std::string> labels;
  int label_w = 0;
  for (int i = 0; i < options.num_labels; ++i) {
    const double val = vmax - (vmax - vmin) * i / (options.num_labels - 1);
    labels.push_back(FormatValue(val, vmax - vmin));
    label_w = std::max(label_w, cv::getTextSize(labels.back(), font, font_scale, 1, &baseline).width);
  }
  char inv_text[48];
  std::snprintf(inv_text, sizeof(inv_text), "invalid %.1f%%", 100.0 * n_invalid / std::max<std::size_t>(1, v.total()));
  if (options.show_invalid_fraction)
    label_w = std::max(label_w, cv::getTextSize(inv_text, font, font_scale, 1, &baseline).width);
  const int swatch_h = options.show_invalid_fraction ? line_h + 6 : 0;
  const int body_h = std::max(H, 8 * line_h + swatch_h);
  const int bar_x = W + pad;
  const int canvas_w = bar_x + options.bar_width_px + 4 + label_w + pad;
  const std::string title(label);
  const int title_w = cv::getTextSize(title, font, font_scale, 1, &baseline).width + 2 * pad;
  cv::Mat canvas(title_h + body_h + pad, std::max(canvas_w, title_w), CV_8UC3, cv::Scalar(40, 40, 40));
  colored.copyTo(canvas(cv::Rect(0, title_h, W, H)));
  cv::putText(canvas, title, {pad / 2, title_h - 6}, font, font_scale, cv::Scalar(255, 255, 255), 1, cv::LINE_AA);

  const int bar_top = title_h + digit.height / 2 + 2;
  const int bar_h = body_h - swatch_h - digit.height - 4;
  for (int y = 0; y < bar_h; ++y) {
    const float t = 1.f - static_cast<float>(y) / std::max(1, bar_h - 1);
    const cv::Vec3b col = MapColor(t, cmap);
    cv::line(canvas, {bar_x, bar_top + y}, {bar_x + options.bar_width_px - 1, bar_top + y},
             cv::Scalar(col[0], col[1], col[2]));
  }
  cv::rectangle(canvas, cv::Rect(bar_x - 1, bar_top - 1, options.bar_width_px + 2, bar_h + 2),
                cv::Scalar(200, 200, 200));
  for (int i = 0; i < options.num_labels; ++i) {
    const int y = bar_top + (bar_h - 1) * i / (options.num_labels - 1);
    cv::line(canvas, {bar_x + options.bar_width_px, y}, {bar_x + options.bar_width_px + 3, y}, cv::Scalar(255, 255, 255));
    cv::putText(canvas, labels[i], {bar_x + options.bar_width_px + 5, y + digit.height / 2}, font, font_scale,
                cv::Scalar(255, 255, 255), 1, cv::LINE_AA);
  }
  if (options.show_invalid_fraction) {
    const int y = bar_top + bar_h + 6;
    cv::rectangle(canvas, cv::Rect(bar_x, y, options.bar_width_px, line_h - 2), inv_bgr, cv::FILLED);
    cv::rectangle(canvas, cv::Rect(bar_x - 1, y - 1, options.bar_width_px + 2, line_h), cv::Scalar(200, 200, 200));
    cv::putText(canvas, inv_text, {bar_x + options.bar_width_px + 5, y + digit.height + 1}, font, font_scale,
                cv::Scalar(255, 255, 255), 1, cv::LINE_AA);
  }
  return canvas;
}

Expected<std::pair<float, float>> ValueRange(const cv::Mat& values, bool zero_is_invalid, double lo_percent,
                                             double hi_percent) {
  if (!(lo_percent >= 0 && lo_percent <= hi_percent && hi_percent <= 100))
    return InvalidArgument("ValueRange: percentiles must satisfy 0 <= lo <= hi <= 100");
  auto fv = ToFloat(values, "ValueRange");
  if (!fv.ok()) return fv.status();
  std::vector<float> valid;
  valid.reserve(fv->total());
  for (int r = 0; r < fv->rows; ++r) {
    const float* s = fv->ptr<float>(r);
    for (int c = 0; c < fv->cols; ++c)
      if (Valid(s[c], zero_is_invalid)) valid.push_back(s[c]);
  }
  if (valid.empty()) return InvalidArgument("ValueRange: no valid pixel");
  auto pick = [&](double p) {
    const auto k = static_cast<std::size_t>(std::lround(p / 100.0 * (valid.size() - 1)));
    std::nth_element(valid.begin(), valid.begin() + k, valid.end());
    return valid[k];
  };
  float lo = pick(lo_percent), hi = pick(hi_percent);
  if (!(lo < hi)) hi = lo + std::max(1e-6f, std::abs(lo) * 1e-6f);
  return std::pair<float, float>(lo, hi);
}

Status WritePng(const std::string& path, const cv::Mat& image) {
  if (image.empty()) return InvalidArgument("WritePng(" + path + "): the image is empty");
  const int d = image.depth(), ch = image.channels();
  if ((d != CV_8U && d != CV_16U) || (ch != 1 && ch != 3 && ch != 4))
    return InvalidArgument("WritePng(" + path + "): type " + cv::typeToString(image.type()) +
                           " cannot be stored as PNG (8/16-bit, 1, 3 or 4 channels)");
  try {
    if (!cv::imwrite(path, image)) return IoError("WritePng(" + path + "): cannot write the file");
  } catch (const cv::Exception& e) {
    return IoError("WritePng(" + path + "): " + e.what());
  }
  return Status::Ok();
}

}  // namespace nrslam::io
