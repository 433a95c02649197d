// Internal: image file helpers for the io module.
#pragma once

#include <opencv2/core/mat.hpp>
#include <string>

#include "nrslam/core/status.hpp"

namespace nrslam::io {

// "000042"
std::string FrameName(int index);
// cv::imwrite with errors as Status (naming the file).
Status WriteImage(const std::string& path, const cv::Mat& image);
// cv::imread(flags) with errors as Status: NotFound when absent, IoError when undecodable.
Expected<cv::Mat> ReadImage(const std::string& path, int flags);

}  // namespace nrslam::io
