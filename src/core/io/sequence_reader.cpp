// Sequence readers: the nrslam format and the external formats listed in docs/sequence_format.md.
#include <algorithm>
#include <cctype>
#include <cmath>
#include <filesystem>
#include <fstream>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include "nrslam/config.hpp"
#if NRSLAM_WITH_VIDEOIO
#include <opencv2/videoio.hpp>
#endif

#include "io/calibration.hpp"
#include "io/io_util.hpp"
#include "io/text_util.hpp"
#include "nrslam/io/ply.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"

namespace fs = std::filesystem;

namespace nrslam::io {
namespace {

constexpr double kNominalRateHz = 30.0;  // timestamps when a format stores none
constexpr double kMaxAssociationGapS = 0.02;  // TUM rgb/depth/groundtruth association

std::string Lower(std::string s) {
  std::transform(s.begin(), s.end(), s.begin(), [](unsigned char c) { return std::tolower(c); });
  return s;
}

bool IsDir(const fs::path& p) {
  std::error_code ec;
  return fs::is_directory(p, ec);
}
bool IsFile(const fs::path& p) {
  std::error_code ec;
  return fs::is_regular_file(p, ec);
}

bool IsImageExt(const std::string& ext) {
  const std::string e = Lower(ext);
  return e == ".png" || e == ".jpg" || e == ".jpeg" || e == ".bmp" || e == ".tif" || e == ".tiff" || e == ".ppm" ||
         e == ".pgm";
}

// Image files in `dir`, sorted by name; other files and folders are ignored.
std::vector<std::string> ListImages(const fs::path& dir) {
  std::vector<std::string> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec))
    if (e.is_regular_file(ec) && IsImageExt(e.path().extension().string())) out.push_back(e.path().string());
  std::sort(out.begin(), out.end());
  return out;
}

// dir/NNNNNN.ext numbered from 000000 without gaps; other files are ignored.
Expected<std::vector<std::string>> ListNumbered(const fs::path& dir, const std::string& ext) {
  std::vector<std::string> names;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator(dir, ec)) {
    if (!e.is_regular_file(ec) || e.path().extension() != ext) continue;
    const std::string stem = e.path().stem().string();
    if (stem.size() == 6 && std::all_of(stem.begin(), stem.end(), [](unsigned char c) { return std::isdigit(c); }))
      names.push_back(stem);
  }
  if (ec) return IoError("cannot list " + dir.string() + ": " + ec.message());
  std::sort(names.begin(), names.end());
  std::vector<std::string> out;
  for (std::size_t i = 0; i < names.size(); ++i) {
    const std::string want = FrameName(static_cast<int>(i));
    if (names[i] != want)
      return IoError((dir / (want + ext)).string() + " is missing (frames must be numbered from 000000 without gaps; "
                     "next found is " + names[i] + ext + ")");
    out.push_back((dir / (want + ext)).string());
  }
  return out;
}

Status CountMismatch(const fs::path& a, std::size_t na, const fs::path& b, std::size_t nb) {
  return IoError("unequal frame counts: " + a.string() + " has " + std::to_string(na) + ", " + b.string() + " has " +
                 std::to_string(nb));
}

Expected<std::vector<double>> ReadTimestamps(const fs::path& path) {
  std::ifstream in(path);
  if (!in) return IoError("cannot read " + path.string());
  std::vector<double> t;
  std::string line;
  int no = 0;
  while (std::getline(in, line)) {
    ++no;
    const auto tok = SplitWhitespace(line);
    if (tok.empty() || tok[0][0] == '#') continue;
    auto v = ParseDouble(tok[0]);
    if (tok.size() != 1 || !v || !std::isfinite(*v))
      return IoError(path.string() + ": line " + std::to_string(no) + ": expected one time in seconds, found '" +
                     line + "'");
    t.push_back(*v);
  }
  return t;
}

Expected<cv::Mat> ReadChecked(const std::string& file, int flags, int expect_type, int width, int height) {
  auto m = ReadImage(file, flags);
  if (!m.ok()) return m.status();
  if (expect_type >= 0 && m->type() != expect_type)
    return IoError("image " + file + " has type " + cv::typeToString(m->type()) + "; expected " +
                   cv::typeToString(expect_type));
  if (width > 0 && (m->cols != width || m->rows != height))
    return IoError("image " + file + " is " + std::to_string(m->cols) + "x" + std::to_string(m->rows) +
                   "; expected " + std::to_string(width) + "x" + std::to_string(height) + " (size mismatch)");
  return m;
}

// Redwood .log: per frame a line "id id next" then 4 rows of T_world_camera.
Expected<std::vector<SE3>> ReadRedwoodLog(const fs::path& path) {
  std::ifstream in(path);
  if (!in) return IoError("cannot read " + path.string());
  std::vector<std::vector<double>> rows;
  std::vector<int> row_line;
  std::string line;
  int no = 0;
  while (std::getline(in, line)) {
    ++no;
    const auto tok = SplitWhitespace(line);
    if (tok.empty()) continue;
    std::vector<double> v;
    for (const auto& t : tok) {
      auto d = ParseDouble(t);
      if (!d || !std::isfinite(*d))
        return IoError(path.string() + ": line " + std::to_string(no) + ": '" + t + "' is not a number");
      v.push_back(*d);
    }
    rows.push_back(v);
    row_line.push_back(no);
  }
  if (rows.size() % 5 != 0)
    return IoError(path.string() + ": " + std::to_string(rows.size()) +
                   " non-empty lines; expected 5 per pose (a header and 4 matrix rows)");
  std::vector<SE3> poses;
  for (std::size_t p = 0; p < rows.size(); p += 5) {
    if (rows[p].size() != 3)
      return IoError(path.string() + ": line " + std::to_string(row_line[p]) + ": expected a header 'id id next'");
    Eigen::Matrix4d M;
    for (int r = 0; r < 4; ++r) {
      if (rows[p + 1 + r].size() != 4)
        return IoError(path.string() + ": line " + std::to_string(row_line[p + 1 + r]) + ": expected 4 numbers");
      for (int c = 0; c < 4; ++c) M(r, c) = rows[p + 1 + r][c];
    }
    const Eigen::Matrix3d R = M.topLeftCorner<3, 3>();
    if ((R.transpose() * R - Eigen::Matrix3d::Identity()).cwiseAbs().maxCoeff() > 1e-3 || R.determinant() < 0 ||
        (M.row(3) - Eigen::RowVector4d(0, 0, 0, 1)).cwiseAbs().maxCoeff() > 1e-9)
      return IoError(path.string() + ": pose at line " + std::to_string(row_line[p]) + " is not a rigid transform");
    poses.emplace_back(R, Eigen::Vector3d(M.topRightCorner<3, 1>()));
  }
  return poses;
}

// ---- the reader over per-frame files -------------------------------------------------------

class FileSequenceReader final : public SequenceReader {
 public:
  SequenceInfo info_;
  std::vector<std::string> left, right, color, depth, thermal, gt_depth, gt_canonical, gt_canonical_right,
      gt_temperature;
  std::vector<double> timestamps;
  std::vector<std::optional<SE3>> poses;
  std::optional<StereoRectifier> rectifier;
  std::string canonical_surface;

  const SequenceInfo& info() const override { return info_; }

  Expected<Frame> Read(int index) override {
    if (index < 0 || index >= info_.num_frames)
      return OutOfRange("sequence " + info_.path + ": frame " + std::to_string(index) + " out of range [0, " +
                        std::to_string(info_.num_frames) + ")");
    Frame f;
    f.index = index;
    f.timestamp = timestamps.empty() ? index / kNominalRateHz : timestamps[index];
    const int W = info_.width, H = info_.height;
    auto at = [&](const Status& s) {
      Status t = s;
      return t.Prepend("sequence " + info_.path + ", frame " + std::to_string(index));
    };
    if (info_.kind == SequenceKind::kStereo) {
      // Raw images keep the calibrated size; rectification maps to the same size.
      auto l = ReadChecked(left[index], cv::IMREAD_COLOR, CV_8UC3, W, H);
      if (!l.ok()) return at(l.status());
      auto r = ReadChecked(right[index], cv::IMREAD_COLOR, CV_8UC3, W, H);
      if (!r.ok()) return at(r.status());
      if (rectifier) {
        rectifier->Apply(*l, *r, &f.left, &f.right);
      } else {
        f.left = *l;
        f.right = *r;
      }
    } else {
      auto c = ReadChecked(color[index], cv::IMREAD_COLOR, CV_8UC3, W, H);
      if (!c.ok()) return at(c.status());
      f.color = *c;
      auto d = ReadChecked(depth[index], cv::IMREAD_UNCHANGED, CV_16UC1, W, H);
      if (!d.ok()) return at(d.status());
      d->convertTo(f.depth, CV_32FC1, info_.depth_scale);
    }
    auto optional = [&](const std::vector<std::string>& files, int type, cv::Mat* out) -> Status {
      if (files.empty()) return Status::Ok();
      auto m = ReadChecked(files[index], cv::IMREAD_UNCHANGED, type, W, H);
      if (!m.ok()) return m.status();
      *out = *m;
      return Status::Ok();
    };
    Status s = optional(thermal, CV_32FC1, &f.thermal);
    if (s.ok()) s = optional(gt_depth, CV_32FC1, &f.gt_depth);
    if (s.ok()) s = optional(gt_canonical, CV_32FC3, &f.gt_canonical);
    if (s.ok()) s = optional(gt_canonical_right, CV_32FC3, &f.gt_canonical_right);
    if (s.ok()) s = optional(gt_temperature, CV_32FC1, &f.gt_temperature);
    if (!s.ok()) return at(s);
    if (!poses.empty()) f.gt_T_world_camera = poses[index];
    return f;
  }

  Expected<PointCloud> ReadCanonicalSurface() const override {
    if (canonical_surface.empty()) return SequenceReader::ReadCanonicalSurface();
    return ReadPly(canonical_surface);
  }
};

// Sets width/height from frame 0 (when the calibration does not say) and checks them.
Status CheckFirstFrameSize(FileSequenceReader& r, const std::string& first, int calib_w, int calib_h,
                           const std::string& calib_path) {
  auto m = ReadImage(first, cv::IMREAD_UNCHANGED);
  if (!m.ok()) return m.status();
  if (calib_w > 0 && (m->cols != calib_w || m->rows != calib_h))
    return IoError("image " + first + " is " + std::to_string(m->cols) + "x" + std::to_string(m->rows) +
                   " but calibration " + calib_path + " says " + std::to_string(calib_w) + "x" +
                   std::to_string(calib_h) + " (size mismatch)");
  r.info_.width = m->cols;
  r.info_.height = m->rows;
  return Status::Ok();
}

// Stereo rig from a calibration: rectified keys, or full keys (then rectification on load).
Status SetupStereo(FileSequenceReader& r, const CalibrationFile& calib) {
  if (calib.full) {
    auto rect = MakeRectifier(*calib.full, r.info_.width, r.info_.height, calib.path);
    if (!rect.ok()) return rect.status();
    r.info_.rig = rect->rig;
    r.rectifier = std::move(*rect);
  } else {
    auto rig = RectifiedRig(calib, r.info_.width, r.info_.height);
    if (!rig.ok()) return rig.status();
    r.info_.rig = *rig;
  }
  return Status::Ok();
}

// ---- nrslam format ----------------------------------------------------------------------------

Expected<std::unique_ptr<SequenceReader>> OpenNrslam(const fs::path& dir) {
  auto reader = std::make_unique<FileSequenceReader>();
  auto& info = reader->info_;
  info.format = SequenceFormat::kNrslam;
  info.path = dir.string();
  const fs::path calib_path = dir / "calibration.yaml";
  auto calib = LoadCalibration(calib_path.string(), 1.0);
  if (!calib.ok()) return calib.status();
  const bool stereo = IsDir(dir / "left") || IsDir(dir / "right");
  const bool rgbd = IsDir(dir / "color") || IsDir(dir / "depth");
  if (stereo == rgbd)
    return IoError("sequence " + dir.string() +
                   (stereo ? ": has both left/right and color/depth folders"
                           : ": has neither left/ + right/ (stereo) nor color/ + depth/ (RGB-D)"));
  auto both = [&](const char* a, const char* b, std::vector<std::string>* va,
                  std::vector<std::string>* vb) -> Status {
    if (!IsDir(dir / a)) return NotFound("sequence " + dir.string() + ": folder " + (dir / a).string() + " is missing");
    if (!IsDir(dir / b)) return NotFound("sequence " + dir.string() + ": folder " + (dir / b).string() + " is missing");
    auto la = ListNumbered(dir / a, ".png");
    if (!la.ok()) return la.status();
    auto lb = ListNumbered(dir / b, ".png");
    if (!lb.ok()) return lb.status();
    if (la->size() != lb->size()) return CountMismatch(dir / a, la->size(), dir / b, lb->size());
    if (la->empty()) return IoError("sequence " + dir.string() + ": " + (dir / a).string() + " holds no frames");
    *va = std::move(*la);
    *vb = std::move(*lb);
    return Status::Ok();
  };
  if (stereo) {
    info.kind = SequenceKind::kStereo;
    NRSLAM_RETURN_IF_ERROR(both("left", "right", &reader->left, &reader->right));
  } else {
    info.kind = SequenceKind::kRgbd;
    NRSLAM_RETURN_IF_ERROR(both("color", "depth", &reader->color, &reader->depth));
  }
  const std::size_t n = stereo ? reader->left.size() : reader->color.size();
  info.num_frames = static_cast<int>(n);
  NRSLAM_RETURN_IF_ERROR(CheckFirstFrameSize(*reader, stereo ? reader->left[0] : reader->color[0], calib->width,
                                             calib->height, calib_path.string()));
  if (stereo) {
    NRSLAM_RETURN_IF_ERROR(SetupStereo(*reader, *calib));
  } else {
    if (!calib->rectified) return IoError("calibration " + calib_path.string() + ": RGB-D needs fx fy cx cy");
    if (!calib->depth_scale)
      return IoError("calibration " + calib_path.string() + ": RGB-D needs depth_scale (metres per depth unit)");
    info.intrinsics = *calib->rectified;
    info.intrinsics.width = info.width;
    info.intrinsics.height = info.height;
    info.depth_scale = *calib->depth_scale;
  }
  auto optional = [&](const fs::path& sub, std::vector<std::string>* out) -> Status {
    if (!IsDir(sub)) return Status::Ok();
    auto l = ListNumbered(sub, ".tiff");
    if (!l.ok()) return l.status();
    if (l->empty()) return Status::Ok();
    if (l->size() != n) return CountMismatch(stereo ? dir / "left" : dir / "color", n, sub, l->size());
    *out = std::move(*l);
    return Status::Ok();
  };
  NRSLAM_RETURN_IF_ERROR(optional(dir / "thermal", &reader->thermal));
  NRSLAM_RETURN_IF_ERROR(optional(dir / "gt" / "depth", &reader->gt_depth));
  NRSLAM_RETURN_IF_ERROR(optional(dir / "gt" / "canonical", &reader->gt_canonical));
  NRSLAM_RETURN_IF_ERROR(optional(dir / "gt" / "canonical_right", &reader->gt_canonical_right));
  NRSLAM_RETURN_IF_ERROR(optional(dir / "gt" / "temperature", &reader->gt_temperature));
  info.has_thermal = !reader->thermal.empty();
  if (IsFile(dir / "timestamps.txt")) {
    auto t = ReadTimestamps(dir / "timestamps.txt");
    if (!t.ok()) return t.status();
    if (t->size() != n)
      return IoError((dir / "timestamps.txt").string() + " has " + std::to_string(t->size()) + " times for " +
                     std::to_string(n) + " frames");
    reader->timestamps = std::move(*t);
  }
  if (IsFile(dir / "gt" / "poses.txt")) {
    auto p = ReadTumTrajectory((dir / "gt" / "poses.txt").string());
    if (!p.ok()) return p.status();
    if (p->size() != n)
      return IoError((dir / "gt" / "poses.txt").string() + " has " + std::to_string(p->size()) + " poses for " +
                     std::to_string(n) + " frames");
    for (const auto& tp : *p) reader->poses.emplace_back(tp.T_world_camera);
  }
  if (IsFile(dir / "gt" / "canonical_surface.ply")) reader->canonical_surface = (dir / "gt" / "canonical_surface.ply").string();
  info.has_ground_truth = !reader->gt_depth.empty() || !reader->poses.empty() || !reader->gt_canonical.empty() ||
                          !reader->canonical_surface.empty();
  return std::unique_ptr<SequenceReader>(std::move(reader));
}

// ---- two image folders (SCARED and generic) ----------------------------------------------------

Expected<std::unique_ptr<SequenceReader>> OpenStereoFolders(const fs::path& dir, const fs::path& left_dir,
                                                            const fs::path& right_dir, const std::string& calib_path,
                                                            double translation_scale, SequenceFormat format) {
  auto reader = std::make_unique<FileSequenceReader>();
  auto& info = reader->info_;
  info.format = format;
  info.kind = SequenceKind::kStereo;
  info.path = dir.string();
  auto calib = LoadCalibration(calib_path, translation_scale);
  if (!calib.ok()) return calib.status();
  reader->left = ListImages(left_dir);
  reader->right = ListImages(right_dir);
  if (reader->left.size() != reader->right.size())
    return CountMismatch(left_dir, reader->left.size(), right_dir, reader->right.size());
  if (reader->left.empty()) return IoError("sequence " + dir.string() + ": " + left_dir.string() + " holds no images");
  info.num_frames = static_cast<int>(reader->left.size());
  NRSLAM_RETURN_IF_ERROR(CheckFirstFrameSize(*reader, reader->left[0], calib->width, calib->height, calib_path));
  NRSLAM_RETURN_IF_ERROR(SetupStereo(*reader, *calib));
  return std::unique_ptr<SequenceReader>(std::move(reader));
}

// Known left/right folder name pairs for the image-folders format.
const std::pair<const char*, const char*> kStereoFolderPairs[] = {
    {"left", "right"}, {"left_image", "right_image"}, {"left_images", "right_images"},
    {"image_left", "image_right"}, {"cam0", "cam1"}, {"image_0", "image_1"}, {"image_02", "image_03"}, {"L", "R"}};

// A calibration file inside `dir`: the first of these names that exists.
std::string FindCalibrationIn(const fs::path& dir) {
  for (const char* name : {"calibration.yaml", "calibration.yml", "calibration.xml", "calib.yaml", "calib.yml",
                           "stereo_calibration.yaml", "endoscope_calibration.yaml"})
    if (IsFile(dir / name)) return (dir / name).string();
  return "";
}

Expected<std::unique_ptr<SequenceReader>> OpenImageFolders(const fs::path& dir, const std::string& calibration) {
  for (const auto& [l, r] : kStereoFolderPairs) {
    if (!IsDir(dir / l) || !IsDir(dir / r)) continue;
    const std::string calib = calibration.empty() ? FindCalibrationIn(dir) : calibration;
    if (calib.empty())
      return NotFound("sequence " + dir.string() +
                      ": no calibration file (pass one, or put calibration.yaml in the folder)");
    return OpenStereoFolders(dir, dir / l, dir / r, calib, 1.0, SequenceFormat::kImageFolders);
  }
  return NotFound("sequence " + dir.string() + ": no left/right image folder pair (left/right, cam0/cam1, ...)");
}

Expected<std::unique_ptr<SequenceReader>> OpenScared(const fs::path& dir, const std::string& calibration) {
  if (!IsDir(dir / "left_image")) return NotFound("SCARED sequence " + dir.string() + ": left_image/ is missing");
  if (!IsDir(dir / "right_image")) return NotFound("SCARED sequence " + dir.string() + ": right_image/ is missing");
  std::string calib = calibration;
  if (calib.empty()) {
    for (const char* name : {"endoscope_calibration.yaml", "calibration.yaml", "stereo_calibration.yaml"})
      if (IsFile(dir / name)) {
        calib = (dir / name).string();
        break;
      }
  }
  if (calib.empty())
    return NotFound("SCARED sequence " + dir.string() + ": calibration " + (dir / "endoscope_calibration.yaml").string() +
                    " is missing");
  // SCARED calibrations are in millimetres.
  return OpenStereoFolders(dir, dir / "left_image", dir / "right_image", calib, 1e-3, SequenceFormat::kScared);
}

// ---- RGB-D: Redwood / Open3D and TUM -------------------------------------------------------

Status RgbdIntrinsics(FileSequenceReader& r, const std::string& calibration, double default_depth_scale) {
  auto& info = r.info_;
  info.depth_scale = default_depth_scale;
  if (!calibration.empty()) {
    auto c = LoadCalibration(calibration, 1.0);
    if (!c.ok()) return c.status();
    if (!c->rectified) return IoError("calibration " + calibration + ": RGB-D needs fx fy cx cy");
    if (c->width > 0 && (c->width != info.width || c->height != info.height))
      return IoError("calibration " + calibration + " is for " + std::to_string(c->width) + "x" +
                     std::to_string(c->height) + " but the images are " + std::to_string(info.width) + "x" +
                     std::to_string(info.height) + " (size mismatch)");
    info.intrinsics = *c->rectified;
    if (c->depth_scale) info.depth_scale = *c->depth_scale;
  }
  info.intrinsics.width = info.width;
  info.intrinsics.height = info.height;
  Status s = info.intrinsics.Validate();
  if (!s.ok()) return s.Prepend("sequence " + info.path + ": intrinsics");
  return Status::Ok();
}

// Open3D PinholeCameraIntrinsic JSON: width, height, intrinsic_matrix (9 numbers, column-major).
Expected<CameraIntrinsics> ReadOpen3dIntrinsics(const fs::path& path) {
  cv::FileStorage fs;
  try {
    if (!fs.open(path.string(), cv::FileStorage::READ | cv::FileStorage::FORMAT_JSON))
      return IoError("camera file " + path.string() + ": cannot be opened or parsed");
    CameraIntrinsics k;
    if (!fs["width"].isInt() || !fs["height"].isInt())
      return IoError("camera file " + path.string() + ": width/height missing or not integers");
    k.width = static_cast<int>(fs["width"]);
    k.height = static_cast<int>(fs["height"]);
    cv::FileNode m = fs["intrinsic_matrix"];
    std::vector<double> v;
    if (m.isSeq())
      for (const auto& e : m) v.push_back(static_cast<double>(e));
    if (v.size() != 9) return IoError("camera file " + path.string() + ": intrinsic_matrix must hold 9 numbers");
    k.fx = v[0];
    k.fy = v[4];
    k.cx = v[6];
    k.cy = v[7];
    Status s = k.Validate();
    if (!s.ok()) return s.Prepend("camera file " + path.string());
    return k;
  } catch (const cv::Exception& e) {
    return IoError("camera file " + path.string() + ": cannot be parsed: " + e.what());
  }
}

Expected<std::unique_ptr<SequenceReader>> OpenRedwood(const fs::path& dir, const std::string& calibration) {
  auto reader = std::make_unique<FileSequenceReader>();
  auto& info = reader->info_;
  info.format = SequenceFormat::kRedwood;
  info.kind = SequenceKind::kRgbd;
  info.path = dir.string();
  const fs::path color_dir = IsDir(dir / "color") ? dir / "color" : dir / "image";
  if (!IsDir(color_dir)) return NotFound("Redwood sequence " + dir.string() + ": color/ is missing");
  if (!IsDir(dir / "depth")) return NotFound("Redwood sequence " + dir.string() + ": depth/ is missing");
  reader->color = ListImages(color_dir);
  reader->depth = ListImages(dir / "depth");
  if (reader->color.size() != reader->depth.size())
    return CountMismatch(color_dir, reader->color.size(), dir / "depth", reader->depth.size());
  if (reader->color.empty()) return IoError("Redwood sequence " + dir.string() + ": no images in " + color_dir.string());
  info.num_frames = static_cast<int>(reader->color.size());
  NRSLAM_RETURN_IF_ERROR(CheckFirstFrameSize(*reader, reader->color[0], 0, 0, ""));
  // Intrinsics: explicit calibration, else an Open3D camera json in the folder, else PrimeSense defaults.
  info.intrinsics = CameraIntrinsics{info.width, info.height, 525.0, 525.0, 319.5, 239.5};
  if (calibration.empty()) {
    std::vector<fs::path> jsons;
    std::error_code ec;
    for (const auto& e : fs::directory_iterator(dir, ec))
      if (e.is_regular_file(ec) && e.path().extension() == ".json" &&
          e.path().filename().string().rfind("camera", 0) == 0)
        jsons.push_back(e.path());
    std::sort(jsons.begin(), jsons.end());
    if (!jsons.empty()) {
      auto k = ReadOpen3dIntrinsics(jsons[0]);
      if (!k.ok()) return k.status();
      if (k->width != info.width || k->height != info.height)
        return IoError("camera file " + jsons[0].string() + " is for " + std::to_string(k->width) + "x" +
                       std::to_string(k->height) + " but the images are " + std::to_string(info.width) + "x" +
                       std::to_string(info.height) + " (size mismatch)");
      info.intrinsics = *k;
    }
  }
  NRSLAM_RETURN_IF_ERROR(RgbdIntrinsics(*reader, calibration, 0.001));
  for (const char* log : {"trajectory.log", "odometry.log"}) {
    if (!IsFile(dir / log)) continue;
    auto p = ReadRedwoodLog(dir / log);
    if (!p.ok()) return p.status();
    if (p->size() != reader->color.size())
      return IoError((dir / log).string() + " has " + std::to_string(p->size()) + " poses for " +
                     std::to_string(reader->color.size()) + " frames");
    for (const auto& T : *p) reader->poses.emplace_back(T);
    info.has_ground_truth = true;
    break;
  }
  return std::unique_ptr<SequenceReader>(std::move(reader));
}

struct TimedFile {
  double t = 0;
  std::string value;
};

// TUM list files: "timestamp filename" (or, for groundtruth, the rest of the line).
Expected<std::vector<TimedFile>> ReadTumList(const fs::path& path) {
  std::ifstream in(path);
  if (!in) return NotFound("TUM list " + path.string() + " cannot be read");
  std::vector<TimedFile> out;
  std::string line;
  int no = 0;
  while (std::getline(in, line)) {
    ++no;
    const auto tok = SplitWhitespace(line);
    if (tok.empty() || tok[0][0] == '#') continue;
    auto t = ParseDouble(tok[0]);
    if (tok.size() != 2 || !t)
      return IoError(path.string() + ": line " + std::to_string(no) + ": expected 'timestamp filename'");
    out.push_back({*t, tok[1]});
  }
  return out;
}

Expected<std::unique_ptr<SequenceReader>> OpenTum(const fs::path& dir, const std::string& calibration) {
  auto reader = std::make_unique<FileSequenceReader>();
  auto& info = reader->info_;
  info.format = SequenceFormat::kTum;
  info.kind = SequenceKind::kRgbd;
  info.path = dir.string();
  std::vector<std::pair<TimedFile, TimedFile>> pairs;  // rgb, depth
  fs::path assoc;
  for (const char* name : {"associations.txt", "associate.txt", "association.txt"})
    if (IsFile(dir / name)) assoc = dir / name;
  if (!assoc.empty()) {
    std::ifstream in(assoc);
    std::string line;
    int no = 0;
    while (std::getline(in, line)) {
      ++no;
      const auto tok = SplitWhitespace(line);
      if (tok.empty() || tok[0][0] == '#') continue;
      auto t1 = ParseDouble(tok[0]);
      auto t2 = tok.size() == 4 ? ParseDouble(tok[2]) : std::nullopt;
      if (!t1 || !t2)
        return IoError(assoc.string() + ": line " + std::to_string(no) + ": expected 't rgb_file t depth_file'");
      // Either order: the file under depth/ is the depth.
      TimedFile a{*t1, tok[1]}, b{*t2, tok[3]};
      if (a.value.rfind("depth", 0) == 0) std::swap(a, b);
      pairs.emplace_back(a, b);
    }
  } else {
    auto rgb = ReadTumList(dir / "rgb.txt");
    if (!rgb.ok()) return rgb.status();
    auto dep = ReadTumList(dir / "depth.txt");
    if (!dep.ok()) return dep.status();
    if (dep->empty()) return IoError((dir / "depth.txt").string() + " lists no frames");
    for (const auto& c : *rgb) {
      auto best = std::min_element(dep->begin(), dep->end(), [&](const TimedFile& a, const TimedFile& b) {
        return std::abs(a.t - c.t) < std::abs(b.t - c.t);
      });
      if (std::abs(best->t - c.t) <= kMaxAssociationGapS) pairs.emplace_back(c, *best);
    }
  }
  if (pairs.empty()) return IoError("TUM sequence " + dir.string() + ": no associated rgb/depth pairs");
  for (const auto& [c, d] : pairs) {
    reader->color.push_back((dir / c.value).string());
    reader->depth.push_back((dir / d.value).string());
    reader->timestamps.push_back(c.t);
  }
  info.num_frames = static_cast<int>(pairs.size());
  NRSLAM_RETURN_IF_ERROR(CheckFirstFrameSize(*reader, reader->color[0], 0, 0, ""));
  // TUM's documented default intrinsics for its ROS-registered images, unless a calibration is given.
  info.intrinsics = CameraIntrinsics{info.width, info.height, 525.0, 525.0, 319.5, 239.5};
  NRSLAM_RETURN_IF_ERROR(RgbdIntrinsics(*reader, calibration, 1.0 / 5000.0));
  if (IsFile(dir / "groundtruth.txt")) {
    auto gt = ReadTumTrajectory((dir / "groundtruth.txt").string());
    if (!gt.ok()) return gt.status();
    if (!gt->empty()) {
      std::vector<std::optional<SE3>> poses;
      bool all = true;
      for (double t : reader->timestamps) {
        auto best = std::min_element(gt->begin(), gt->end(), [&](const TimedPose& a, const TimedPose& b) {
          return std::abs(a.timestamp - t) < std::abs(b.timestamp - t);
        });
        if (std::abs(best->timestamp - t) <= kMaxAssociationGapS) poses.emplace_back(best->T_world_camera);
        else all = false;
      }
      // A pose for every frame, or none (frames outside the motion-capture range have no pose).
      if (all) {
        reader->poses = std::move(poses);
        info.has_ground_truth = true;
      }
    }
  }
  return std::unique_ptr<SequenceReader>(std::move(reader));
}

// ---- side-by-side video -----------------------------------------------------------------------

#if NRSLAM_WITH_VIDEOIO
class SideBySideReader final : public SequenceReader {
 public:
  SequenceInfo info_;
  cv::VideoCapture cap;
  int next = 0;  // the frame the capture delivers next
  double fps = kNominalRateHz;
  std::optional<StereoRectifier> rectifier;

  const SequenceInfo& info() const override { return info_; }

  Expected<Frame> Read(int index) override {
    const std::string at = "side-by-side video " + info_.path + ", frame " + std::to_string(index);
    if (index < 0 || index >= info_.num_frames)
      return OutOfRange(at + ": out of range [0, " + std::to_string(info_.num_frames) + ")");
    cv::Mat img;
    try {
      if (index != next) cap.set(cv::CAP_PROP_POS_FRAMES, index);
      if (!cap.read(img) || img.empty()) {
        next = -1;
        return IoError(at + ": cannot be decoded");
      }
    } catch (const cv::Exception& e) {
      return IoError(at + ": " + e.what());
    }
    next = index + 1;
    if (img.cols != 2 * info_.width || img.rows != info_.height)
      return IoError(at + ": is " + std::to_string(img.cols) + "x" + std::to_string(img.rows) + "; expected " +
                     std::to_string(2 * info_.width) + "x" + std::to_string(info_.height));
    if (img.type() == CV_8UC1) cv::cvtColor(img, img, cv::COLOR_GRAY2BGR);
    Frame f;
    f.index = index;
    f.timestamp = index / fps;
    const cv::Mat l = img(cv::Rect(0, 0, info_.width, info_.height)).clone();
    const cv::Mat r = img(cv::Rect(info_.width, 0, info_.width, info_.height)).clone();
    if (rectifier) rectifier->Apply(l, r, &f.left, &f.right);
    else {
      f.left = l;
      f.right = r;
    }
    return f;
  }
};

Expected<std::unique_ptr<SequenceReader>> OpenSideBySide(const fs::path& file, const std::string& calibration) {
  std::string calib = calibration;
  if (calib.empty()) {
    for (const char* ext : {".yaml", ".yml", ".xml"}) {
      fs::path p = file;
      p.replace_extension(ext);
      if (IsFile(p)) {
        calib = p.string();
        break;
      }
    }
    if (calib.empty()) calib = FindCalibrationIn(file.parent_path());
  }
  if (calib.empty())
    return NotFound("side-by-side video " + file.string() +
                    ": no calibration file (pass one, or put " + fs::path(file).replace_extension(".yaml").string() +
                    " next to it)");
  auto c = LoadCalibration(calib, 1.0);
  if (!c.ok()) return c.status();
  auto reader = std::make_unique<SideBySideReader>();
  auto& info = reader->info_;
  info.format = SequenceFormat::kSideBySide;
  info.kind = SequenceKind::kStereo;
  info.path = file.string();
  try {
    if (!reader->cap.open(file.string())) return IoError("side-by-side video " + file.string() + ": cannot be opened");
    const int w = static_cast<int>(reader->cap.get(cv::CAP_PROP_FRAME_WIDTH));
    const int h = static_cast<int>(reader->cap.get(cv::CAP_PROP_FRAME_HEIGHT));
    int n = static_cast<int>(reader->cap.get(cv::CAP_PROP_FRAME_COUNT));
    const double fps = reader->cap.get(cv::CAP_PROP_FPS);
    if (fps > 0 && std::isfinite(fps)) reader->fps = fps;
    if (n <= 0) {  // some containers do not say: count by decoding once
      cv::Mat tmp;
      n = 0;
      while (reader->cap.grab()) ++n;
      reader->cap.set(cv::CAP_PROP_POS_FRAMES, 0);
    }
    if (n <= 0 || w <= 0 || h <= 0) return IoError("side-by-side video " + file.string() + ": holds no frames");
    if (w % 2 != 0)
      return IoError("side-by-side video " + file.string() + ": width " + std::to_string(w) +
                     " is odd; left and right halves must be equal");
    info.width = w / 2;
    info.height = h;
    info.num_frames = n;
  } catch (const cv::Exception& e) {
    return IoError("side-by-side video " + file.string() + ": " + e.what());
  }
  if (c->width > 0 && (c->width != info.width || c->height != info.height))
    return IoError("calibration " + calib + " is for " + std::to_string(c->width) + "x" + std::to_string(c->height) +
                   " but each half of " + file.string() + " is " + std::to_string(info.width) + "x" +
                   std::to_string(info.height) + " (size mismatch)");
  if (c->full) {
    auto rect = MakeRectifier(*c->full, info.width, info.height, calib);
    if (!rect.ok()) return rect.status();
    info.rig = rect->rig;
    reader->rectifier = std::move(*rect);
  } else {
    auto rig = RectifiedRig(*c, info.width, info.height);
    if (!rig.ok()) return rig.status();
    info.rig = *rig;
  }
  return std::unique_ptr<SequenceReader>(std::move(reader));
}
#else
Expected<std::unique_ptr<SequenceReader>> OpenSideBySide(const fs::path& file, const std::string&) {
  return Unavailable("side-by-side video " + file.string() +
                     ": this nrslam was built without OpenCV videoio (NRSLAM_WITH_VIDEOIO=OFF)");
}
#endif

Expected<SequenceFormat> Detect(const fs::path& p) {
  if (IsFile(p)) return SequenceFormat::kSideBySide;
  if (!IsDir(p)) return NotFound("sequence path " + p.string() + " does not exist");
  const bool calib = IsFile(p / "calibration.yaml");
  if (calib && ((IsDir(p / "left") && IsDir(p / "right")) || (IsDir(p / "color") && IsDir(p / "depth"))))
    return SequenceFormat::kNrslam;
  if (IsDir(p / "left_image") && IsDir(p / "right_image")) return SequenceFormat::kScared;
  if (IsDir(p / "rgb") && IsDir(p / "depth")) return SequenceFormat::kTum;
  if ((IsDir(p / "color") || IsDir(p / "image")) && IsDir(p / "depth")) return SequenceFormat::kRedwood;
  for (const auto& [l, r] : kStereoFolderPairs)
    if (IsDir(p / l) && IsDir(p / r)) return SequenceFormat::kImageFolders;
  return NotFound("sequence " + p.string() +
                  ": format not recognised (looked for calibration.yaml + left/right or color/depth, "
                  "left_image/right_image, rgb/depth, color/depth, or a left/right folder pair)");
}

}  // namespace

Expected<std::unique_ptr<SequenceReader>> OpenSequence(const std::string& path, SequenceFormat format,
                                                       const std::string& calibration) {
  const fs::path p(path);
  if (format == SequenceFormat::kAuto) {
    auto f = Detect(p);
    if (!f.ok()) return f.status();
    format = *f;
  }
  if (format != SequenceFormat::kSideBySide && !IsDir(p))
    return NotFound("sequence folder " + path + " does not exist");
  if (format == SequenceFormat::kSideBySide && !IsFile(p)) return NotFound("video file " + path + " does not exist");
  try {
    switch (format) {
      case SequenceFormat::kNrslam: return OpenNrslam(p);
      case SequenceFormat::kScared: return OpenScared(p, calibration);
      case SequenceFormat::kImageFolders: return OpenImageFolders(p, calibration);
      case SequenceFormat::kSideBySide: return OpenSideBySide(p, calibration);
      case SequenceFormat::kTum: return OpenTum(p, calibration);
      case SequenceFormat::kRedwood: return OpenRedwood(p, calibration);
      case SequenceFormat::kAuto: break;
    }
  } catch (const cv::Exception& e) {
    return IoError("sequence " + path + ": " + e.what());
  } catch (const std::filesystem::filesystem_error& e) {
    return IoError("sequence " + path + ": " + e.what());
  }
  return InternalError("OpenSequence: unhandled format");
}

}  // namespace nrslam::io
