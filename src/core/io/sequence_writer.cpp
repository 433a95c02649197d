// Writer of the nrslam sequence format (docs/sequence_format.md).
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>

#include "io/io_util.hpp"
#include "io/text_util.hpp"
#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"

namespace fs = std::filesystem;

namespace nrslam::io {

struct SequenceWriter::Impl {
  std::string dir;
  SequenceKind kind = SequenceKind::kStereo;
  int width = 0, height = 0;
  double depth_scale = 0;
  int next_index = 0;
  bool closed = false;
  std::ofstream timestamps;
  std::ofstream poses;
  double last_timestamp = -INFINITY;
  // Optional channels: decided by frame 0, every later frame must match.
  bool has_thermal = false, has_gt_depth = false, has_gt_canonical = false, has_gt_canonical_right = false,
       has_gt_temperature = false, has_gt_pose = false;
};

SequenceWriter::SequenceWriter() : impl_(std::make_unique<Impl>()) {}
SequenceWriter::SequenceWriter(SequenceWriter&&) noexcept = default;
SequenceWriter& SequenceWriter::operator=(SequenceWriter&&) noexcept = default;
SequenceWriter::~SequenceWriter() {
  if (impl_) (void)Close();
}

namespace {

Status PrepareDir(const std::string& dir, const std::vector<std::string>& subdirs) {
  std::error_code ec;
  for (const auto& sub : subdirs) {
    const fs::path p = fs::path(dir) / sub;
    if (fs::exists(p, ec) && fs::is_directory(p, ec) && !fs::is_empty(p, ec))
      return FailedPrecondition("SequenceWriter: " + p.string() +
                                " already holds files; remove the old sequence first");
  }
  for (const auto& sub : subdirs) {
    fs::create_directories(fs::path(dir) / sub, ec);
    if (ec) return IoError("SequenceWriter: cannot create " + (fs::path(dir) / sub).string() + ": " + ec.message());
  }
  return Status::Ok();
}

Status WriteCalibration(const std::string& path, const CameraIntrinsics& k, const char* extra_key, double extra) {
  try {
    cv::FileStorage fs(path, cv::FileStorage::WRITE);
    if (!fs.isOpened()) return IoError("SequenceWriter: cannot write " + path);
    fs << "image_width" << k.width << "image_height" << k.height << "fx" << k.fx << "fy" << k.fy << "cx" << k.cx
       << "cy" << k.cy << extra_key << extra;
    fs.release();
  } catch (const cv::Exception& e) {
    return IoError("SequenceWriter: cannot write " + path + ": " + e.what());
  }
  return Status::Ok();
}

}  // namespace

Expected<SequenceWriter> SequenceWriter::CreateStereo(const std::string& dir, const StereoRig& rig) {
  Status s = rig.Validate();
  if (!s.ok()) return s.Prepend("SequenceWriter::CreateStereo(" + dir + ")");
  NRSLAM_RETURN_IF_ERROR(PrepareDir(dir, {"left", "right"}));
  NRSLAM_RETURN_IF_ERROR(WriteCalibration((fs::path(dir) / "calibration.yaml").string(), rig.left, "baseline",
                                          rig.baseline));
  SequenceWriter w;
  w.impl_->dir = dir;
  w.impl_->kind = SequenceKind::kStereo;
  w.impl_->width = rig.left.width;
  w.impl_->height = rig.left.height;
  return w;
}

Expected<SequenceWriter> SequenceWriter::CreateRgbd(const std::string& dir, const CameraIntrinsics& intrinsics,
                                                    double depth_scale) {
  Status s = intrinsics.Validate();
  if (!s.ok()) return s.Prepend("SequenceWriter::CreateRgbd(" + dir + ")");
  if (!(depth_scale > 0) || !std::isfinite(depth_scale))
    return InvalidArgument("SequenceWriter::CreateRgbd(" + dir + "): depth_scale = " + std::to_string(depth_scale) +
                           ": must be > 0 and finite (metres per stored unit)");
  NRSLAM_RETURN_IF_ERROR(PrepareDir(dir, {"color", "depth"}));
  NRSLAM_RETURN_IF_ERROR(WriteCalibration((fs::path(dir) / "calibration.yaml").string(), intrinsics, "depth_scale",
                                          depth_scale));
  SequenceWriter w;
  w.impl_->dir = dir;
  w.impl_->kind = SequenceKind::kRgbd;
  w.impl_->width = intrinsics.width;
  w.impl_->height = intrinsics.height;
  w.impl_->depth_scale = depth_scale;
  return w;
}

Status SequenceWriter::Write(const Frame& frame) {
  Impl& m = *impl_;
  const std::string where = "SequenceWriter::Write(" + m.dir + ", frame " + std::to_string(frame.index) + ")";
  if (m.closed) return FailedPrecondition(where + ": the writer is closed");
  if (frame.index != m.next_index)
    return InvalidArgument(where + ": frames must be written in order; expected index " +
                           std::to_string(m.next_index));
  if (!std::isfinite(frame.timestamp) || frame.timestamp < m.last_timestamp)
    return InvalidArgument(where + ": timestamp " + std::to_string(frame.timestamp) +
                           " is not finite or decreases");

  auto check = [&](const cv::Mat& img, const char* name, std::initializer_list<int> types) -> Status {
    if (img.empty()) return InvalidArgument(where + ": " + name + " image is empty");
    bool type_ok = false;
    for (int t : types) type_ok |= img.type() == t;
    if (!type_ok) return InvalidArgument(where + ": " + name + " image has type " + cv::typeToString(img.type()) +
                                         "; expected " + cv::typeToString(*types.begin()));
    if (img.cols != m.width || img.rows != m.height)
      return InvalidArgument(where + ": " + name + " image is " + std::to_string(img.cols) + "x" +
                             std::to_string(img.rows) + "; the calibration says " + std::to_string(m.width) + "x" +
                             std::to_string(m.height));
    return Status::Ok();
  };
  auto optional_channel = [&](const cv::Mat& img, const char* name, bool* has) -> Status {
    if (frame.index == 0) *has = !img.empty();
    if (*has != !img.empty())
      return InvalidArgument(where + ": " + name + (*has ? " is missing but frame 0 had it"
                                                          : " is present but frame 0 did not have it"));
    return Status::Ok();
  };

  const std::string name = FrameName(frame.index);
  std::vector<std::pair<std::string, cv::Mat>> files;  // relative path, image
  if (m.kind == SequenceKind::kStereo) {
    NRSLAM_RETURN_IF_ERROR(check(frame.left, "left", {CV_8UC3, CV_8UC1}));
    NRSLAM_RETURN_IF_ERROR(check(frame.right, "right", {CV_8UC3, CV_8UC1}));
    files.emplace_back("left/" + name + ".png", frame.left);
    files.emplace_back("right/" + name + ".png", frame.right);
  } else {
    NRSLAM_RETURN_IF_ERROR(check(frame.color, "color", {CV_8UC3, CV_8UC1}));
    NRSLAM_RETURN_IF_ERROR(check(frame.depth, "depth", {CV_32FC1}));
    cv::Mat d16(frame.depth.size(), CV_16UC1);
    const double max_depth = 65535.0 * m.depth_scale;
    for (int r = 0; r < frame.depth.rows; ++r) {
      const float* src = frame.depth.ptr<float>(r);
      auto* dst = d16.ptr<std::uint16_t>(r);
      for (int c = 0; c < frame.depth.cols; ++c) {
        const float z = src[c];
        if (!std::isfinite(z) || z < 0)
          return InvalidArgument(where + ": depth at pixel (" + std::to_string(c) + ", " + std::to_string(r) +
                                 ") is " + std::to_string(z) + "; use 0 for no depth");
        if (z > max_depth)
          return InvalidArgument(where + ": depth " + std::to_string(z) + " m at pixel (" + std::to_string(c) + ", " +
                                 std::to_string(r) + ") exceeds the uint16 range of depth_scale " +
                                 std::to_string(m.depth_scale));
        dst[c] = static_cast<std::uint16_t>(std::lround(z / m.depth_scale));
      }
    }
    files.emplace_back("color/" + name + ".png", frame.color);
    files.emplace_back("depth/" + name + ".png", d16);
  }
  NRSLAM_RETURN_IF_ERROR(optional_channel(frame.thermal, "thermal", &m.has_thermal));
  NRSLAM_RETURN_IF_ERROR(optional_channel(frame.gt_depth, "gt_depth", &m.has_gt_depth));
  NRSLAM_RETURN_IF_ERROR(optional_channel(frame.gt_canonical, "gt_canonical", &m.has_gt_canonical));
  NRSLAM_RETURN_IF_ERROR(optional_channel(frame.gt_canonical_right, "gt_canonical_right", &m.has_gt_canonical_right));
  NRSLAM_RETURN_IF_ERROR(optional_channel(frame.gt_temperature, "gt_temperature", &m.has_gt_temperature));
  if (frame.index == 0) m.has_gt_pose = frame.gt_T_world_camera.has_value();
  if (m.has_gt_pose != frame.gt_T_world_camera.has_value())
    return InvalidArgument(where + ": gt_T_world_camera is " +
                           (m.has_gt_pose ? "missing but frame 0 had it" : "present but frame 0 did not have it"));
  if (m.has_thermal) {
    NRSLAM_RETURN_IF_ERROR(check(frame.thermal, "thermal", {CV_32FC1}));
    files.emplace_back("thermal/" + name + ".tiff", frame.thermal);
  }
  if (m.has_gt_depth) {
    NRSLAM_RETURN_IF_ERROR(check(frame.gt_depth, "gt_depth", {CV_32FC1}));
    files.emplace_back("gt/depth/" + name + ".tiff", frame.gt_depth);
  }
  if (m.has_gt_canonical) {
    NRSLAM_RETURN_IF_ERROR(check(frame.gt_canonical, "gt_canonical", {CV_32FC3}));
    files.emplace_back("gt/canonical/" + name + ".tiff", frame.gt_canonical);
  }
  if (m.has_gt_canonical_right) {
    NRSLAM_RETURN_IF_ERROR(check(frame.gt_canonical_right, "gt_canonical_right", {CV_32FC3}));
    files.emplace_back("gt/canonical_right/" + name + ".tiff", frame.gt_canonical_right);
  }
  if (m.has_gt_temperature) {
    NRSLAM_RETURN_IF_ERROR(check(frame.gt_temperature, "gt_temperature", {CV_32FC1}));
    files.emplace_back("gt/temperature/" + name + ".tiff", frame.gt_temperature);
  }

  for (const auto& [rel, img] : files) {
    const fs::path p = fs::path(m.dir) / rel;
    std::error_code ec;
    fs::create_directories(p.parent_path(), ec);
    if (ec) return IoError(where + ": cannot create " + p.parent_path().string() + ": " + ec.message());
    NRSLAM_RETURN_IF_ERROR(WriteImage(p.string(), img));
  }

  if (!m.timestamps.is_open()) {
    m.timestamps.open(fs::path(m.dir) / "timestamps.txt", std::ios::trunc);
    if (!m.timestamps) return IoError(where + ": cannot write " + (fs::path(m.dir) / "timestamps.txt").string());
  }
  m.timestamps << ShortestDouble(frame.timestamp) << '\n';
  if (m.has_gt_pose) {
    if (!m.poses.is_open()) {
      std::error_code ec;
      fs::create_directories(fs::path(m.dir) / "gt", ec);
      m.poses.open(fs::path(m.dir) / "gt" / "poses.txt", std::ios::trunc);
      if (!m.poses) return IoError(where + ": cannot write " + (fs::path(m.dir) / "gt" / "poses.txt").string());
      m.poses << "# timestamp tx ty tz qx qy qz qw  (T_world_camera, seconds, metres)\n";
    }
    const SE3& T = *frame.gt_T_world_camera;
    const auto& t = T.translation();
    const auto& q = T.rotation();
    if (!t.allFinite() || !q.coeffs().allFinite()) return InvalidArgument(where + ": gt_T_world_camera is not finite");
    m.poses << ShortestDouble(frame.timestamp) << ' ' << ShortestDouble(t.x()) << ' ' << ShortestDouble(t.y()) << ' '
            << ShortestDouble(t.z()) << ' ' << ShortestDouble(q.x()) << ' ' << ShortestDouble(q.y()) << ' '
            << ShortestDouble(q.z()) << ' ' << ShortestDouble(q.w()) << '\n';
  }
  m.last_timestamp = frame.timestamp;
  ++m.next_index;
  return Status::Ok();
}

Status SequenceWriter::WriteCanonicalSurface(const PointCloud& surface) {
  Impl& m = *impl_;
  std::error_code ec;
  fs::create_directories(fs::path(m.dir) / "gt", ec);
  if (ec) return IoError("SequenceWriter: cannot create " + (fs::path(m.dir) / "gt").string() + ": " + ec.message());
  return WritePly((fs::path(m.dir) / "gt" / "canonical_surface.ply").string(), surface);
}

Status SequenceWriter::Close() {
  if (!impl_) return FailedPrecondition("SequenceWriter::Close: moved-from writer");
  Impl& m = *impl_;
  if (m.closed) return Status::Ok();
  m.closed = true;
  Status s;
  if (m.timestamps.is_open()) {
    m.timestamps.flush();
    if (!m.timestamps) s = IoError("SequenceWriter: write of " + m.dir + "/timestamps.txt failed");
    m.timestamps.close();
  }
  if (m.poses.is_open()) {
    m.poses.flush();
    if (!m.poses && s.ok()) s = IoError("SequenceWriter: write of " + m.dir + "/gt/poses.txt failed");
    m.poses.close();
  }
  return s;
}

}  // namespace nrslam::io
