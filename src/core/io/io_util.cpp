#include "io/io_util.hpp"

#include <cstdio>
#include <filesystem>
#include <opencv2/imgcodecs.hpp>
#include <vector>

namespace nrslam::io {

std::string FrameName(int index) {
  char buf[16];
  std::snprintf(buf, sizeof(buf), "%06d", index);
  return buf;
}

Status WriteImage(const std::string& path, const cv::Mat& image) {
  try {
    std::vector<int> params;
    const std::string ext = std::filesystem::path(path).extension().string();
    // OpenCV's default for float32 3-channel TIFF is lossy SGILOG; LZW keeps every bit.
    if (ext == ".tiff" || ext == ".tif") params = {cv::IMWRITE_TIFF_COMPRESSION, 5};
    if (!cv::imwrite(path, image, params)) return IoError("cannot write image " + path);
  } catch (const cv::Exception& e) {
    return IoError("cannot write image " + path + ": " + e.what());
  }
  return Status::Ok();
}

Expected<cv::Mat> ReadImage(const std::string& path, int flags) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) return NotFound("image " + path + " does not exist");
  cv::Mat m;
  try {
    m = cv::imread(path, flags);
  } catch (const cv::Exception& e) {
    return IoError("cannot decode image " + path + ": " + e.what());
  }
  if (m.empty()) return IoError("cannot decode image " + path + " (unreadable or not an image)");
  return m;
}

}  // namespace nrslam::io
