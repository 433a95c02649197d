// nrslam: non-owning image views that accept cv::Mat.
#pragma once

#include <cstddef>
#include <cstdint>
#include <opencv2/core/mat.hpp>
#include <string>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

enum class PixelFormat { kUnknown, kGray8, kRgb8, kBgr8, kDepth16, kFloat32 };
NRSLAM_EXPORT std::string_view ToString(PixelFormat f);
NRSLAM_EXPORT int BytesPerPixel(PixelFormat f);

// A read-only view of host image memory. Rows may be padded (stride_bytes >= width * bpp).
// The viewed memory must outlive the view.
struct NRSLAM_EXPORT ImageView {
  const std::uint8_t* data = nullptr;
  int width = 0;
  int height = 0;
  std::size_t stride_bytes = 0;
  PixelFormat format = PixelFormat::kUnknown;

  ImageView() = default;
  ImageView(const void* d, int w, int h, std::size_t stride, PixelFormat f)
      : data(static_cast<const std::uint8_t*>(d)), width(w), height(h), stride_bytes(stride), format(f) {}
  // CV_8UC1 -> kGray8, CV_8UC3 -> kBgr8 (OpenCV's order), CV_16UC1 -> kDepth16, CV_32FC1 ->
  // kFloat32; any other type gives format kUnknown, which Validate() rejects.
  explicit ImageView(const cv::Mat& m);

  bool empty() const { return data == nullptr || width <= 0 || height <= 0; }
  // Not empty, a known format, stride large enough. `what` names the image in the message.
  Status Validate(std::string_view what = "image") const;
  // A cv::Mat header over the same memory (no copy).
  cv::Mat AsMat() const;

  template <typename T>
  const T* row(int y) const {
    return reinterpret_cast<const T*>(data + static_cast<std::size_t>(y) * stride_bytes);
  }
};

}  // namespace nrslam
