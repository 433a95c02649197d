#include "io/calibration.hpp"

#include <cmath>
#include <filesystem>
#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>

namespace nrslam::io {
namespace {

Status KeyError(const std::string& path, const std::string& key, const std::string& what) {
  return IoError("calibration " + path + ": " + key + " " + what);
}

// A number stored as real or int.
Expected<std::optional<double>> ReadNumber(const cv::FileStorage& fs, const std::string& path, const std::string& key) {
  cv::FileNode n = fs[key];
  if (n.empty() || n.isNone()) return std::optional<double>();
  if (!n.isReal() && !n.isInt()) return KeyError(path, key, "is not a number");
  const double v = static_cast<double>(n);
  if (!std::isfinite(v)) return KeyError(path, key, "is not finite");
  return std::optional<double>(v);
}

// A matrix stored as !!opencv-matrix or as a flat sequence of numbers.
Expected<cv::Mat> ReadMatrix(const cv::FileStorage& fs, const std::string& path, const std::string& key, int rows,
                             int cols) {
  cv::FileNode n = fs[key];
  cv::Mat m;
  if (n.isMap()) {
    n >> m;
  } else if (n.isSeq()) {
    std::vector<double> v;
    for (const auto& e : n) {
      if (!e.isReal() && !e.isInt()) return KeyError(path, key, "has a non-number entry");
      v.push_back(static_cast<double>(e));
    }
    m = cv::Mat(v, true);
  } else {
    return KeyError(path, key, "is not a matrix");
  }
  if (m.empty()) return KeyError(path, key, "is empty");
  m.convertTo(m, CV_64F);
  if (rows > 0) {
    if (m.total() != static_cast<std::size_t>(rows * cols))
      return KeyError(path, key, "has " + std::to_string(m.total()) + " entries; expected " + std::to_string(rows) +
                                     "x" + std::to_string(cols));
    m = m.reshape(1, rows).clone();
  }
  if (!cv::checkRange(m)) return KeyError(path, key, "has non-finite entries");
  return m;
}

}  // namespace

Expected<CalibrationFile> LoadCalibration(const std::string& path, double default_translation_scale) {
  std::error_code ec;
  if (!std::filesystem::is_regular_file(path, ec)) return NotFound("calibration file " + path + " does not exist");
  cv::FileStorage fs;
  try {
    if (!fs.open(path, cv::FileStorage::READ)) return IoError("calibration " + path + ": cannot be opened or parsed");
  } catch (const cv::Exception& e) {
    return IoError("calibration " + path + ": cannot be parsed: " + e.what());
  }
  CalibrationFile c;
  c.path = path;
  try {
    double tscale = default_translation_scale;
    if (!fs["translation_unit"].empty()) {
      const std::string u = static_cast<std::string>(fs["translation_unit"]);
      if (u == "m") tscale = 1.0;
      else if (u == "mm") tscale = 1e-3;
      else return KeyError(path, "translation_unit", "= '" + u + "': must be \"m\" or \"mm\"");
    }
    for (const char* key : {"image_width", "image_height"}) {
      auto v = ReadNumber(fs, path, key);
      if (!v.ok()) return v.status();
      if (*v) {
        if (**v <= 0 || **v != std::floor(**v)) return KeyError(path, key, "must be a positive integer");
        (std::string(key) == "image_width" ? c.width : c.height) = static_cast<int>(**v);
      }
    }
    std::optional<double> f[4];
    const char* names[4] = {"fx", "fy", "cx", "cy"};
    int found = 0;
    for (int k = 0; k < 4; ++k) {
      auto v = ReadNumber(fs, path, names[k]);
      if (!v.ok()) return v.status();
      f[k] = *v;
      found += f[k].has_value();
    }
    if (found != 0 && found != 4) return IoError("calibration " + path + ": needs all of fx, fy, cx, cy (found " +
                                                 std::to_string(found) + " of 4)");
    if (found == 4) {
      CameraIntrinsics k;
      k.width = c.width;
      k.height = c.height;
      k.fx = *f[0];
      k.fy = *f[1];
      k.cx = *f[2];
      k.cy = *f[3];
      if (k.fx <= 0 || k.fy <= 0) return IoError("calibration " + path + ": fx and fy must be > 0");
      c.rectified = k;
    }
    auto b = ReadNumber(fs, path, "baseline");
    if (!b.ok()) return b.status();
    if (*b) {
      if (**b <= 0) return KeyError(path, "baseline", "must be > 0");
      c.baseline = **b * tscale;
    }
    auto ds = ReadNumber(fs, path, "depth_scale");
    if (!ds.ok()) return ds.status();
    if (*ds) {
      if (**ds <= 0) return KeyError(path, "depth_scale", "must be > 0 (metres per stored depth unit)");
      c.depth_scale = **ds;
    }
    auto key_of = [&](const char* a, const char* b2) -> std::string {
      if (!fs[a].empty()) return a;
      if (!fs[b2].empty()) return b2;
      return "";
    };
    const std::string k1 = key_of("K1", "M1"), k2 = key_of("K2", "M2");
    const bool any_full = !k1.empty() || !k2.empty() || !fs["D1"].empty() || !fs["D2"].empty() || !fs["R"].empty() ||
                          !fs["T"].empty();
    if (any_full) {
      for (const char* key : {"D1", "D2", "R", "T"})
        if (fs[key].empty()) return KeyError(path, key, "is missing (full calibration needs K1 D1 K2 D2 R T)");
      if (k1.empty()) return KeyError(path, "K1", "is missing (full calibration needs K1 D1 K2 D2 R T)");
      if (k2.empty()) return KeyError(path, "K2", "is missing (full calibration needs K1 D1 K2 D2 R T)");
      FullStereoCalibration full;
      auto K1 = ReadMatrix(fs, path, k1, 3, 3);
      if (!K1.ok()) return K1.status();
      auto K2 = ReadMatrix(fs, path, k2, 3, 3);
      if (!K2.ok()) return K2.status();
      auto D1 = ReadMatrix(fs, path, "D1", 0, 0);
      if (!D1.ok()) return D1.status();
      auto D2 = ReadMatrix(fs, path, "D2", 0, 0);
      if (!D2.ok()) return D2.status();
      auto R = ReadMatrix(fs, path, "R", 3, 3);
      if (!R.ok()) return R.status();
      auto T = ReadMatrix(fs, path, "T", 3, 1);
      if (!T.ok()) return T.status();
      for (const auto& [name, D] : {std::pair<std::string, cv::Mat>{"D1", *D1}, {"D2", *D2}}) {
        const std::size_t n = D.total();
        if (n != 4 && n != 5 && n != 8 && n != 12 && n != 14)
          return KeyError(path, name, "has " + std::to_string(n) + " coefficients; expected 4, 5, 8, 12 or 14");
      }
      for (const auto& [name, K] : {std::pair<std::string, cv::Mat>{k1, *K1}, {k2, *K2}}) {
        if (K.at<double>(0, 0) <= 0 || K.at<double>(1, 1) <= 0 || K.at<double>(2, 2) != 1.0 ||
            K.at<double>(1, 0) != 0 || K.at<double>(2, 0) != 0 || K.at<double>(2, 1) != 0)
          return KeyError(path, name, "is not a camera matrix [fx s cx; 0 fy cy; 0 0 1] with fx, fy > 0");
      }
      const cv::Mat RtR = R->t() * *R;
      if (cv::norm(RtR - cv::Mat::eye(3, 3, CV_64F), cv::NORM_INF) > 1e-3 || cv::determinant(*R) < 0)
        return KeyError(path, "R", "is not a rotation matrix (R^T R != I or det < 0)");
      full.K1 = *K1;
      full.K2 = *K2;
      full.D1 = D1->reshape(1, 1).clone();
      full.D2 = D2->reshape(1, 1).clone();
      full.R = *R;
      full.T = *T * tscale;
      const double tn = cv::norm(full.T);
      if (tn <= 0) return KeyError(path, "T", "is zero (the cameras coincide)");
      if (tn > 2.0)
        return KeyError(path, "T", "has length " + std::to_string(tn) +
                                       " m; expected metres (set translation_unit: \"mm\" for millimetres)");
      c.full = full;
    }
  } catch (const cv::Exception& e) {
    return IoError("calibration " + path + ": " + e.what());
  }
  if (!c.rectified && !c.full && !c.depth_scale)
    return IoError("calibration " + path +
                   ": has neither fx fy cx cy (rectified or RGB-D) nor K1 D1 K2 D2 R T (full stereo)");
  return c;
}

void StereoRectifier::Apply(const cv::Mat& left_raw, const cv::Mat& right_raw, cv::Mat* left, cv::Mat* right) const {
  cv::remap(left_raw, *left, map1x, map1y, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
  cv::remap(right_raw, *right, map2x, map2y, cv::INTER_LINEAR, cv::BORDER_CONSTANT);
}

Expected<StereoRectifier> MakeRectifier(const FullStereoCalibration& c, int width, int height,
                                        const std::string& calibration_path) {
  StereoRectifier r;
  const cv::Size size(width, height);
  cv::Mat R1, R2, P1, P2, Q;
  try {
    cv::stereoRectify(c.K1, c.D1, c.K2, c.D2, size, c.R, c.T, R1, R2, P1, P2, Q, cv::CALIB_ZERO_DISPARITY, 0.0, size);
    cv::initUndistortRectifyMap(c.K1, c.D1, R1, P1, size, CV_32FC1, r.map1x, r.map1y);
    cv::initUndistortRectifyMap(c.K2, c.D2, R2, P2, size, CV_32FC1, r.map2x, r.map2y);
  } catch (const cv::Exception& e) {
    return IoError("calibration " + calibration_path + ": stereo rectification failed: " + e.what());
  }
  const double f = P1.at<double>(0, 0);
  if (std::abs(P2.at<double>(1, 3)) > 1e-9 * std::abs(f) + 1e-12)
    return IoError("calibration " + calibration_path +
                   ": the cameras are stacked vertically; nrslam needs a horizontal stereo rig");
  const double baseline = -P2.at<double>(0, 3) / P2.at<double>(0, 0);
  if (!(baseline > 0))
    return IoError("calibration " + calibration_path + ": T puts the right camera left of the left camera (baseline " +
                   std::to_string(baseline) + " m); left and right may be swapped");
  r.rig.left.width = width;
  r.rig.left.height = height;
  r.rig.left.fx = f;
  r.rig.left.fy = P1.at<double>(1, 1);
  r.rig.left.cx = P1.at<double>(0, 2);
  r.rig.left.cy = P1.at<double>(1, 2);
  r.rig.baseline = baseline;
  Status s = r.rig.Validate();
  if (!s.ok()) return s.Prepend("calibration " + calibration_path + ": rectified rig");
  return r;
}

Expected<StereoRig> RectifiedRig(const CalibrationFile& c, int width, int height) {
  if (!c.rectified) return IoError("calibration " + c.path + ": has no fx fy cx cy");
  if (!c.baseline) return IoError("calibration " + c.path + ": baseline is missing (metres)");
  StereoRig rig;
  rig.left = *c.rectified;
  rig.left.width = width;
  rig.left.height = height;
  rig.baseline = *c.baseline;
  Status s = rig.Validate();
  if (!s.ok()) return s.Prepend("calibration " + c.path);
  return rig;
}

}  // namespace nrslam::io
