// nrslam_seq: opens a recorded sequence (any format nrslam reads), prints what it holds and,
// with --preview, writes PNG previews of one frame (rectified pair, depth and GT depth maps).
//
//   nrslam_seq PATH [--format auto|nrslam|scared|image_folders|side_by_side|tum|redwood]
//                   [--calibration FILE] [--frame N] [--preview OUT_DIR]
#include <cstdio>
#include <filesystem>
#include <opencv2/core.hpp>
#include <string>

#include "nrslam/io/sequence.hpp"
#include "nrslam/io/visualize.hpp"

using namespace nrslam;

namespace {

int Fail(const Status& s) {
  std::fprintf(stderr, "nrslam_seq: %s\n", s.ToString().c_str());
  return 1;
}

Status PreviewDepth(const cv::Mat& depth_m, const std::string& path, const char* title) {
  const cv::Mat mm = depth_m * 1000.0;
  auto range = io::ValueRange(mm, true);
  if (!range.ok()) return range.status();
  io::ColorBarOptions o;
  o.zero_is_invalid = true;
  auto img = io::ColorizeWithBar(mm, range->first, range->second, title, o);
  if (!img.ok()) return img.status();
  return io::WritePng(path, *img);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc < 2 || std::string(argv[1]) == "--help") {
    std::fprintf(stderr,
                 "usage: nrslam_seq PATH [--format F] [--calibration FILE] [--frame N] [--preview OUT_DIR]\n");
    return argc < 2 ? 2 : 0;
  }
  std::string path = argv[1], calibration, preview;
  io::SequenceFormat format = io::SequenceFormat::kAuto;
  int frame = 0;
  for (int i = 2; i < argc; ++i) {
    const std::string a = argv[i];
    if (i + 1 >= argc) return Fail(InvalidArgument("option " + a + " needs a value"));
    const std::string v = argv[++i];
    if (a == "--format") {
      auto f = io::ParseSequenceFormat(v);
      if (!f.ok()) return Fail(f.status());
      format = *f;
    } else if (a == "--calibration") {
      calibration = v;
    } else if (a == "--frame") {
      try {
        frame = std::stoi(v);
      } catch (...) {
        return Fail(InvalidArgument("--frame " + v + " is not an integer"));
      }
    } else if (a == "--preview") {
      preview = v;
    } else {
      return Fail(InvalidArgument("unknown option " + a));
    }
  }
  auto reader = io::OpenSequence(path, format, calibration);
  if (!reader.ok()) return Fail(reader.status());
  const io::SequenceInfo& info = (*reader)->info();
  std::printf("sequence    %s\nformat      %s\nkind        %s\nframes      %d\nsize        %d x %d px\n",
              info.path.c_str(), std::string(io::ToString(info.format)).c_str(),
              info.kind == io::SequenceKind::kStereo ? "stereo" : "rgbd", info.num_frames, info.width, info.height);
  if (info.kind == io::SequenceKind::kStereo)
    std::printf("rectified   fx %.3f fy %.3f cx %.3f cy %.3f px, baseline %.4f mm\n", info.rig.left.fx,
                info.rig.left.fy, info.rig.left.cx, info.rig.left.cy, info.rig.baseline * 1e3);
  else
    std::printf("intrinsics  fx %.3f fy %.3f cx %.3f cy %.3f px, depth_scale %.6g m/unit\n", info.intrinsics.fx,
                info.intrinsics.fy, info.intrinsics.cx, info.intrinsics.cy, info.depth_scale);
  std::printf("ground truth %s, thermal %s\n", info.has_ground_truth ? "yes" : "no", info.has_thermal ? "yes" : "no");
  if (preview.empty()) return 0;

  auto f = (*reader)->Read(frame);
  if (!f.ok()) return Fail(f.status());
  std::error_code ec;
  std::filesystem::create_directories(preview, ec);
  const std::string stem = preview + "/frame" + std::to_string(frame);
  if (info.kind == io::SequenceKind::kStereo) {
    cv::Mat pair;
    cv::hconcat(f->left, f->right, pair);
    // Horizontal lines every 32 px: after rectification a point sits on the same row in both images.
    for (int y = 16; y < pair.rows; y += 32) pair.row(y).setTo(cv::Scalar(0, 255, 0));
    Status s = io::WritePng(stem + "_rectified_pair.png", pair);
    if (!s.ok()) return Fail(s);
  } else {
    Status s = io::WritePng(stem + "_color.png", f->color);
    if (s.ok()) s = PreviewDepth(f->depth, stem + "_depth.png", "depth [mm]");
    if (!s.ok()) return Fail(s);
  }
  if (!f->gt_depth.empty()) {
    Status s = PreviewDepth(f->gt_depth, stem + "_gt_depth.png", "gt depth [mm]");
    if (!s.ok()) return Fail(s);
  }
  std::printf("previews    %s_*.png\n", stem.c_str());
  return 0;
}
