#include <catch2/catch.hpp>
#include <filesystem>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>
#include "nrslam/config.hpp"
#if NRSLAM_WITH_VIDEOIO
#include <opencv2/videoio.hpp>
#endif
#include <random>

#include "io/io_test_util.hpp"
#include "nrslam/io/sequence.hpp"
#include "nrslam/io/trajectory.hpp"

using namespace nrslam;
namespace fs = std::filesystem;

namespace {

StereoRig TestRig(int w = 64, int h = 48) {
  StereoRig rig;
  rig.left = CameraIntrinsics{w, h, 50.0, 50.5, 31.5, 23.25};
  rig.baseline = 0.0045;
  return rig;
}

cv::Mat RandomImage(int w, int h, int type, std::uint64_t seed, double lo, double hi) {
  cv::Mat m(h, w, type);
  cv::RNG rng(seed);
  rng.fill(m, cv::RNG::UNIFORM, lo, hi);
  return m;
}

bool Same(const cv::Mat& a, const cv::Mat& b) {
  if (a.size() != b.size() || a.type() != b.type()) return false;
  return cv::norm(a, b, cv::NORM_INF) == 0;
}

// A stereo nrslam sequence with every GT channel.
std::vector<io::Frame> WriteStereo(const std::string& dir, int n, const StereoRig& rig) {
  auto w = io::SequenceWriter::CreateStereo(dir, rig);
  REQUIRE(w.ok());
  std::vector<io::Frame> frames;
  const int W = rig.left.width, H = rig.left.height;
  for (int i = 0; i < n; ++i) {
    io::Frame f;
    f.index = i;
    f.timestamp = 0.1 + i / 30.0;
    f.left = RandomImage(W, H, CV_8UC3, 10 + i, 0, 256);
    f.right = RandomImage(W, H, CV_8UC3, 100 + i, 0, 256);
    f.gt_depth = RandomImage(W, H, CV_32FC1, 200 + i, 0.05, 0.12);
    f.gt_depth.at<float>(0, 0) = 0.f;
    f.gt_canonical = RandomImage(W, H, CV_32FC3, 300 + i, -0.04, 0.04);
    f.gt_canonical_right = RandomImage(W, H, CV_32FC3, 400 + i, -0.04, 0.04);
    SE3::Tangent xi;
    xi << 0.001 * i, -0.0005 * i, 0.0002 * i, 0.01 * i, 0.002, -0.003 * i;
    f.gt_T_world_camera = SE3::Exp(xi);
    REQUIRE(w->Write(f).ok());
    frames.push_back(f);
  }
  PointCloud surface;
  surface.positions = {{0, 0, 0.08f}, {0.001f, 0, 0.08f}};
  REQUIRE(w->WriteCanonicalSurface(surface).ok());
  REQUIRE(w->Close().ok());
  return frames;
}

}  // namespace

TEST_CASE("nrslam stereo sequence with gt round-trips through the reader", "[io][sequence]") {
  test::TempDir tmp("seq");
  const StereoRig rig = TestRig();
  const auto written = WriteStereo(tmp / "s", 3, rig);
  auto r = io::OpenSequence(tmp / "s");
  REQUIRE(r.ok());
  const auto& info = (*r)->info();
  REQUIRE(info.kind == io::SequenceKind::kStereo);
  REQUIRE(info.format == io::SequenceFormat::kNrslam);
  REQUIRE(info.num_frames == 3);
  REQUIRE(info.width == 64);
  REQUIRE(info.height == 48);
  REQUIRE(info.rig.left.fx == rig.left.fx);
  REQUIRE(info.rig.left.fy == rig.left.fy);
  REQUIRE(info.rig.left.cx == rig.left.cx);
  REQUIRE(info.rig.left.cy == rig.left.cy);
  REQUIRE(info.rig.baseline == rig.baseline);
  REQUIRE(info.has_ground_truth);
  // Read out of order: nothing depends on sequential access.
  for (int i : {2, 0, 1}) {
    auto f = (*r)->Read(i);
    REQUIRE(f.ok());
    const io::Frame& w = written[i];
    REQUIRE(f->index == i);
    REQUIRE(f->timestamp == w.timestamp);
    REQUIRE(Same(f->left, w.left));
    REQUIRE(Same(f->right, w.right));
    REQUIRE(Same(f->gt_depth, w.gt_depth));
    REQUIRE(Same(f->gt_canonical, w.gt_canonical));
    REQUIRE(Same(f->gt_canonical_right, w.gt_canonical_right));
    REQUIRE(f->color.empty());
    REQUIRE(f->gt_T_world_camera.has_value());
    REQUIRE(f->gt_T_world_camera->DistanceTo(*w.gt_T_world_camera) < 1e-12);
    REQUIRE(f->gt_T_world_camera->AngleTo(*w.gt_T_world_camera) < 1e-9);
  }
  auto surf = (*r)->ReadCanonicalSurface();
  REQUIRE(surf.ok());
  REQUIRE(surf->size() == 2);
  REQUIRE((*r)->Read(3).status().code() == StatusCode::kOutOfRange);
  REQUIRE((*r)->Read(-1).status().code() == StatusCode::kOutOfRange);
}

TEST_CASE("nrslam RGB-D sequence round-trips; depth quantised within depth_scale", "[io][sequence]") {
  test::TempDir tmp("seq");
  const CameraIntrinsics k{40, 30, 35.0, 35.0, 19.5, 14.5};
  const double scale = 1.0 / 5000.0;
  std::vector<io::Frame> written;
  {
    auto w = io::SequenceWriter::CreateRgbd(tmp / "d", k, scale);
    REQUIRE(w.ok());
    for (int i = 0; i < 2; ++i) {
      io::Frame f;
      f.index = i;
      f.timestamp = i * 0.5;
      f.color = RandomImage(40, 30, CV_8UC3, i, 0, 256);
      f.depth = RandomImage(40, 30, CV_32FC1, 50 + i, 0.3, 2.0);
      f.depth.at<float>(3, 4) = 0.f;  // no depth
      f.thermal = RandomImage(40, 30, CV_32FC1, 60 + i, 20, 1500);
      f.gt_temperature = RandomImage(40, 30, CV_32FC1, 70 + i, 20, 1500);
      f.gt_depth = f.depth.clone();
      REQUIRE(w->Write(f).ok());
      written.push_back(f);
    }
    // Close() via the destructor.
  }
  auto r = io::OpenSequence(tmp / "d");
  REQUIRE(r.ok());
  const auto& info = (*r)->info();
  REQUIRE(info.kind == io::SequenceKind::kRgbd);
  REQUIRE(info.num_frames == 2);
  REQUIRE(info.depth_scale == scale);
  REQUIRE(info.intrinsics.fx == 35.0);
  REQUIRE(info.has_thermal);
  for (int i = 0; i < 2; ++i) {
    auto f = (*r)->Read(i);
    REQUIRE(f.ok());
    REQUIRE(f->timestamp == written[i].timestamp);
    REQUIRE(Same(f->color, written[i].color));
    REQUIRE(f->depth.type() == CV_32FC1);
    const double err = cv::norm(f->depth, written[i].depth, cv::NORM_INF);
    REQUIRE(err <= scale / 2 + 1e-7);
    REQUIRE(err > 0);  // really quantised, not stored as float
    REQUIRE(f->depth.at<float>(3, 4) == 0.f);
    REQUIRE(Same(f->thermal, written[i].thermal));
    REQUIRE(Same(f->gt_temperature, written[i].gt_temperature));
    REQUIRE(Same(f->gt_depth, written[i].gt_depth));
    REQUIRE_FALSE(f->gt_T_world_camera.has_value());
  }
}

TEST_CASE("nrslam format with a full calibration is rectified on load", "[io][sequence]") {
  test::TempDir tmp("seq");
  const std::string dir = tmp / "full";
  fs::create_directories(dir + "/left");
  fs::create_directories(dir + "/right");
  for (int i = 0; i < 2; ++i) {
    cv::imwrite(dir + "/left/00000" + std::to_string(i) + ".png", RandomImage(80, 60, CV_8UC3, i, 0, 256));
    cv::imwrite(dir + "/right/00000" + std::to_string(i) + ".png", RandomImage(80, 60, CV_8UC3, 9 + i, 0, 256));
  }
  test::WriteText(dir + "/notes.txt", "unknown files are ignored\n");
  fs::create_directories(dir + "/extra_folder");
  cv::FileStorage fsw(dir + "/calibration.yaml", cv::FileStorage::WRITE);
  const cv::Mat K = (cv::Mat_<double>(3, 3) << 70, 0, 40, 0, 70, 30, 0, 0, 1);
  fsw << "image_width" << 80 << "image_height" << 60 << "K1" << K << "D1" << cv::Mat::zeros(1, 5, CV_64F) << "K2" << K
      << "D2" << cv::Mat::zeros(1, 5, CV_64F) << "R" << cv::Mat::eye(3, 3, CV_64F) << "T"
      << (cv::Mat_<double>(3, 1) << -0.005, 0, 0);
  fsw.release();
  auto r = io::OpenSequence(dir);
  REQUIRE(r.ok());
  REQUIRE((*r)->info().rig.baseline == Approx(0.005).epsilon(1e-9));
  REQUIRE((*r)->info().rig.left.width == 80);
  REQUIRE((*r)->info().rig.left.fx > 0);
  auto f = (*r)->Read(1);
  REQUIRE(f.ok());
  REQUIRE(f->left.size() == cv::Size(80, 60));
}

TEST_CASE("sequence bad inputs are typed errors naming the file", "[io][sequence]") {
  test::TempDir tmp("seq");
  const std::string dir = tmp / "s";
  WriteStereo(dir, 3, TestRig());

  SECTION("missing calibration") {
    fs::remove(dir + "/calibration.yaml");
    auto r = io::OpenSequence(dir, io::SequenceFormat::kNrslam);
    REQUIRE(r.status().code() == StatusCode::kNotFound);
    REQUIRE_THAT(r.status().message(), Catch::Contains("calibration.yaml"));
  }
  SECTION("bad yaml") {
    test::WriteText(dir + "/calibration.yaml", "%YAML:1.0\nfx: [1, 2\n  cy: {\n");
    auto r = io::OpenSequence(dir);
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("calibration.yaml"));
  }
  SECTION("incomplete calibration") {
    test::WriteText(dir + "/calibration.yaml", "%YAML:1.0\nimage_width: 64\nimage_height: 48\nfx: 50\nfy: 50\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("fx, fy, cx, cy"));
  }
  SECTION("missing baseline") {
    test::WriteText(dir + "/calibration.yaml",
                    "%YAML:1.0\nimage_width: 64\nimage_height: 48\nfx: 50\nfy: 50\ncx: 30\ncy: 20\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("baseline"));
  }
  SECTION("calibration size differs from the images") {
    test::WriteText(dir + "/calibration.yaml",
                    "%YAML:1.0\nimage_width: 640\nimage_height: 480\nfx: 50\nfy: 50\ncx: 30\ncy: 20\nbaseline: 0.004\n");
    auto r = io::OpenSequence(dir);
    REQUIRE_THAT(r.status().message(), Catch::Contains("000000.png") && Catch::Contains("size mismatch"));
  }
  SECTION("T in millimetres where metres are expected") {
    test::WriteText(dir + "/calibration.yaml",
                    "%YAML:1.0\nK1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nK2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                    "D1: [0, 0, 0, 0, 0]\nD2: [0, 0, 0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-4.1, 0, 0]\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("T has length") && Catch::Contains("mm"));
  }
  SECTION("left and right swapped in the calibration") {
    test::WriteText(dir + "/calibration.yaml",
                    "%YAML:1.0\nK1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nK2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                    "D1: [0, 0, 0, 0, 0]\nD2: [0, 0, 0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [0.004, 0, 0]\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("swapped"));
  }
  SECTION("R not a rotation") {
    test::WriteText(dir + "/calibration.yaml",
                    "%YAML:1.0\nK1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nK2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                    "D1: [0, 0, 0, 0, 0]\nD2: [0, 0, 0, 0, 0]\nR: [2, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-0.004, 0, 0]\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("R is not a rotation"));
  }
  SECTION("unequal left/right counts") {
    fs::remove(dir + "/right/000002.png");
    auto r = io::OpenSequence(dir);
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("unequal") && Catch::Contains("right"));
  }
  SECTION("gap in the numbering") {
    fs::remove(dir + "/left/000001.png");
    fs::remove(dir + "/right/000001.png");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("left/000001.png is missing"));
  }
  SECTION("size mismatch in a later frame") {
    cv::imwrite(dir + "/right/000002.png", RandomImage(32, 48, CV_8UC3, 1, 0, 256));
    auto r = io::OpenSequence(dir);
    REQUIRE(r.ok());
    REQUIRE((*r)->Read(1).ok());
    auto f = (*r)->Read(2);
    REQUIRE(f.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(f.status().message(), Catch::Contains("right/000002.png") && Catch::Contains("size mismatch"));
  }
  SECTION("unreadable image") {
    test::WriteText(dir + "/left/000001.png", "not a png");
    auto r = io::OpenSequence(dir);
    REQUIRE(r.ok());
    REQUIRE_THAT((*r)->Read(1).status().message(), Catch::Contains("left/000001.png"));
  }
  SECTION("timestamps count differs") {
    test::WriteText(dir + "/timestamps.txt", "0\n0.1\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("timestamps.txt has 2 times for 3"));
  }
  SECTION("bad line in gt/poses.txt") {
    test::WriteText(dir + "/gt/poses.txt", "0 0 0 0 0 0 0 1\n1 0 0 0 0 0 0\n2 0 0 0 0 0 0 1\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("poses.txt") && Catch::Contains("line 2"));
  }
  SECTION("gt channel count differs") {
    fs::remove(dir + "/gt/depth/000001.tiff");
    fs::remove(dir + "/gt/depth/000002.tiff");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("unequal") && Catch::Contains("gt/depth"));
  }
  SECTION("missing right folder") {
    std::filesystem::remove_all(dir + "/right");
    auto r = io::OpenSequence(dir, io::SequenceFormat::kNrslam);
    REQUIRE(r.status().code() == StatusCode::kNotFound);
    REQUIRE_THAT(r.status().message(), Catch::Contains("right") && Catch::Contains("missing"));
  }
  SECTION("unknown layout and missing path") {
    fs::create_directories(tmp / "empty");
    REQUIRE_THAT(io::OpenSequence(tmp / "empty").status().message(), Catch::Contains("not recognised"));
    REQUIRE(io::OpenSequence(tmp / "nope").status().code() == StatusCode::kNotFound);
  }
}

TEST_CASE("SequenceWriter rejects bad frames", "[io][sequence]") {
  test::TempDir tmp("seq");
  auto w = io::SequenceWriter::CreateStereo(tmp / "w", TestRig());
  REQUIRE(w.ok());
  io::Frame f;
  f.left = RandomImage(64, 48, CV_8UC3, 1, 0, 256);
  f.right = RandomImage(64, 48, CV_8UC3, 2, 0, 256);
  io::Frame g = f;
  g.index = 1;
  REQUIRE_THAT(w->Write(g).message(), Catch::Contains("expected index 0"));
  g = f;
  g.right = RandomImage(60, 48, CV_8UC3, 2, 0, 256);
  REQUIRE_THAT(w->Write(g).message(), Catch::Contains("right image is 60x48"));
  g = f;
  g.left = cv::Mat();
  REQUIRE_THAT(w->Write(g).message(), Catch::Contains("left image is empty"));
  REQUIRE(w->Write(f).ok());
  g = f;
  g.index = 1;
  g.gt_depth = RandomImage(64, 48, CV_32FC1, 3, 0.05, 0.1);
  REQUIRE_THAT(w->Write(g).message(), Catch::Contains("gt_depth is present but frame 0"));
  REQUIRE(w->Close().ok());
  g.gt_depth = cv::Mat();
  REQUIRE(w->Write(g).code() == StatusCode::kFailedPrecondition);

  // A second writer into the same folder would mix sequences.
  REQUIRE(io::SequenceWriter::CreateStereo(tmp / "w", TestRig()).status().code() == StatusCode::kFailedPrecondition);
  StereoRig bad = TestRig();
  bad.baseline = -1;
  REQUIRE_THAT(io::SequenceWriter::CreateStereo(tmp / "w2", bad).status().message(), Catch::Contains("baseline"));
  REQUIRE(io::SequenceWriter::CreateRgbd(tmp / "w3", TestRig().left, 0).status().code() ==
          StatusCode::kInvalidArgument);

  auto d = io::SequenceWriter::CreateRgbd(tmp / "w4", TestRig().left, 0.001);
  REQUIRE(d.ok());
  io::Frame h;
  h.color = RandomImage(64, 48, CV_8UC3, 1, 0, 256);
  h.depth = cv::Mat(48, 64, CV_32FC1, cv::Scalar(1.0f));
  h.depth.at<float>(5, 6) = 70.f;  // > 65535 * 0.001 m
  REQUIRE_THAT(d->Write(h).message(), Catch::Contains("exceeds the uint16 range"));
  h.depth.at<float>(5, 6) = NAN;
  REQUIRE_THAT(d->Write(h).message(), Catch::Contains("pixel (6, 5)"));
}

TEST_CASE("ParseSequenceFormat and ToString agree", "[io][sequence]") {
  for (auto f : {io::SequenceFormat::kAuto, io::SequenceFormat::kNrslam, io::SequenceFormat::kScared,
                 io::SequenceFormat::kImageFolders, io::SequenceFormat::kSideBySide, io::SequenceFormat::kTum,
                 io::SequenceFormat::kRedwood}) {
    auto p = io::ParseSequenceFormat(io::ToString(f));
    REQUIRE(p.ok());
    REQUIRE(*p == f);
  }
  REQUIRE(*io::ParseSequenceFormat("Side-By-Side") == io::SequenceFormat::kSideBySide);
  REQUIRE(io::ParseSequenceFormat("kitti").status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("image folders + calibration file", "[io][sequence]") {
  test::TempDir tmp("seq");
  const std::string dir = tmp / "f";
  fs::create_directories(dir + "/cam0");
  fs::create_directories(dir + "/cam1");
  for (int i = 0; i < 4; ++i) {
    cv::imwrite(dir + "/cam0/img_" + std::to_string(i) + ".jpg", RandomImage(64, 48, CV_8UC3, i, 0, 256));
    cv::imwrite(dir + "/cam1/img_" + std::to_string(i) + ".jpg", RandomImage(64, 48, CV_8UC3, 7 + i, 0, 256));
  }
  test::WriteText(dir + "/cam0/readme.txt", "ignored\n");
  const std::string calib = tmp / "rig.yaml";
  test::WriteText(calib, "%YAML:1.0\nimage_width: 64\nimage_height: 48\nfx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\n"
                         "baseline: 4.5\ntranslation_unit: \"mm\"\n");
  SECTION("no calibration found") {
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("no calibration"));
  }
  SECTION("explicit calibration") {
    auto r = io::OpenSequence(dir, io::SequenceFormat::kAuto, calib);
    REQUIRE(r.ok());
    REQUIRE((*r)->info().format == io::SequenceFormat::kImageFolders);
    REQUIRE((*r)->info().num_frames == 4);
    REQUIRE((*r)->info().rig.baseline == Approx(0.0045));
    auto f = (*r)->Read(3);
    REQUIRE(f.ok());
    REQUIRE(f->left.size() == cv::Size(64, 48));
    REQUIRE(f->timestamp == Approx(3 / 30.0));
  }
  SECTION("unequal counts") {
    fs::remove(dir + "/cam1/img_3.jpg");
    auto r = io::OpenSequence(dir, io::SequenceFormat::kImageFolders, calib);
    REQUIRE_THAT(r.status().message(), Catch::Contains("unequal") && Catch::Contains("cam1"));
  }
  SECTION("missing calibration file named") {
    auto r = io::OpenSequence(dir, io::SequenceFormat::kImageFolders, tmp / "missing.yaml");
    REQUIRE(r.status().code() == StatusCode::kNotFound);
    REQUIRE_THAT(r.status().message(), Catch::Contains("missing.yaml"));
  }
}

#if NRSLAM_WITH_VIDEOIO
TEST_CASE("side-by-side stereo video", "[io][sequence]") {
  test::TempDir tmp("seq");
  const std::string video = tmp / "pair.avi";
  std::vector<cv::Mat> lefts, rights;
  {
    cv::VideoWriter vw(video, cv::VideoWriter::fourcc('M', 'J', 'P', 'G'), 25.0, cv::Size(128, 48));
    if (!vw.isOpened()) {
      WARN("SKIPPED: this OpenCV cannot write MJPG .avi");
      return;
    }
    for (int i = 0; i < 5; ++i) {
      cv::Mat l(48, 64, CV_8UC3, cv::Scalar(40 * i, 100, 200 - 30 * i));
      cv::Mat r(48, 64, CV_8UC3, cv::Scalar(10, 20 * i, 90));
      cv::circle(l, {20 + 3 * i, 24}, 8, cv::Scalar(255, 255, 255), -1);
      cv::Mat both;
      cv::hconcat(l, r, both);
      vw.write(both);
      lefts.push_back(l);
      rights.push_back(r);
    }
  }
  SECTION("no calibration") {
    REQUIRE_THAT(io::OpenSequence(video).status().message(), Catch::Contains("no calibration"));
  }
  SECTION("calibration next to the video") {
    test::WriteText(tmp / "pair.yaml",
                    "%YAML:1.0\nimage_width: 64\nimage_height: 48\nfx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nbaseline: 0.005\n");
    auto r = io::OpenSequence(video);
    REQUIRE(r.ok());
    const auto& info = (*r)->info();
    REQUIRE(info.format == io::SequenceFormat::kSideBySide);
    REQUIRE(info.num_frames == 5);
    REQUIRE(info.width == 64);
    REQUIRE(info.height == 48);
    for (int i : {0, 1, 4, 2}) {  // sequential and seeking
      auto f = (*r)->Read(i);
      REQUIRE(f.ok());
      REQUIRE(f->left.size() == cv::Size(64, 48));
      // MJPG is lossy: compare the mean absolute difference.
      REQUIRE(cv::norm(f->left, lefts[i], cv::NORM_L1) / f->left.total() / 3 < 6.0);
      REQUIRE(cv::norm(f->right, rights[i], cv::NORM_L1) / f->right.total() / 3 < 6.0);
      REQUIRE(f->timestamp == Approx(i / 25.0));
    }
    REQUIRE((*r)->Read(5).status().code() == StatusCode::kOutOfRange);
  }
  SECTION("full calibration: halves rectified on load") {
    cv::FileStorage fsw(tmp / "pair.yaml", cv::FileStorage::WRITE);
    const cv::Mat K = (cv::Mat_<double>(3, 3) << 50, 0, 32, 0, 50, 24, 0, 0, 1);
    fsw << "K1" << K << "D1" << cv::Mat::zeros(1, 5, CV_64F) << "K2" << K << "D2" << cv::Mat::zeros(1, 5, CV_64F)
        << "R" << cv::Mat::eye(3, 3, CV_64F) << "T" << (cv::Mat_<double>(3, 1) << -0.004, 0, 0);
    fsw.release();
    auto r = io::OpenSequence(video);
    REQUIRE(r.ok());
    REQUIRE((*r)->info().rig.baseline == Approx(0.004));
    auto f = (*r)->Read(0);
    REQUIRE(f.ok());
    REQUIRE(f->left.size() == cv::Size(64, 48));
  }
  SECTION("calibration for another size") {
    test::WriteText(tmp / "pair.yaml",
                    "%YAML:1.0\nimage_width: 128\nimage_height: 48\nfx: 50\nfy: 50\ncx: 31.5\ncy: 23.5\nbaseline: 0.005\n");
    REQUIRE_THAT(io::OpenSequence(video).status().message(),
                 Catch::Contains("pair.yaml") && Catch::Contains("size mismatch"));
  }
}

#endif

TEST_CASE("Redwood and TUM layouts: bad inputs name the file", "[io][sequence]") {
  test::TempDir tmp("rgbd");
  const std::string dir = tmp / "r";
  std::filesystem::create_directories(dir + "/color");
  std::filesystem::create_directories(dir + "/depth");
  for (int i = 0; i < 2; ++i) {
    cv::imwrite(dir + "/color/0000" + std::to_string(i) + ".jpg", RandomImage(40, 30, CV_8UC3, i, 0, 256));
    cv::imwrite(dir + "/depth/0000" + std::to_string(i) + ".png", RandomImage(40, 30, CV_16UC1, i, 0, 3000));
  }
  const std::string pose = "1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n";
  SECTION("good folder with camera json and log") {
    test::WriteText(dir + "/camera_intrinsic.json",
                    "{\"width\": 40, \"height\": 30, \"intrinsic_matrix\": [30.0, 0, 0, 0, 31.0, 0, 19.5, 14.5, 1]}");
    test::WriteText(dir + "/odometry.log", "0 0 1\n" + pose + "1 1 2\n" + pose);
    auto r = io::OpenSequence(dir);
    REQUIRE(r.ok());
    REQUIRE((*r)->info().format == io::SequenceFormat::kRedwood);
    REQUIRE((*r)->info().intrinsics.fy == 31.0);
    REQUIRE((*r)->info().intrinsics.cx == 19.5);
    auto f = (*r)->Read(1);
    REQUIRE(f.ok());
    REQUIRE(f->gt_T_world_camera.has_value());
  }
  SECTION("unequal colour/depth counts") {
    std::filesystem::remove(dir + "/depth/00001.png");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("unequal") && Catch::Contains("depth"));
  }
  SECTION("camera json for another size") {
    test::WriteText(dir + "/camera_primesense.json",
                    "{\"width\": 640, \"height\": 480, \"intrinsic_matrix\": [525, 0, 0, 0, 525, 0, 319.5, 239.5, 1]}");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(),
                 Catch::Contains("camera_primesense.json") && Catch::Contains("size mismatch"));
  }
  SECTION("bad camera json") {
    test::WriteText(dir + "/camera.json", "{\"width\": 40, \"height\": ");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("camera.json"));
  }
  SECTION("log with a pose per frame missing") {
    test::WriteText(dir + "/trajectory.log", "0 0 1\n" + pose);
    REQUIRE_THAT(io::OpenSequence(dir).status().message(),
                 Catch::Contains("trajectory.log has 1 poses for 2 frames"));
  }
  SECTION("log with a non-rigid matrix") {
    test::WriteText(dir + "/trajectory.log", "0 0 1\n" + pose + "1 1 2\n2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n");
    REQUIRE_THAT(io::OpenSequence(dir).status().message(),
                 Catch::Contains("trajectory.log") && Catch::Contains("line 6") && Catch::Contains("rigid"));
  }
  SECTION("8-bit depth in the frame") {
    cv::imwrite(dir + "/depth/00001.png", RandomImage(40, 30, CV_8UC1, 1, 0, 255));
    auto r = io::OpenSequence(dir);
    REQUIRE(r.ok());
    REQUIRE_THAT((*r)->Read(1).status().message(), Catch::Contains("00001.png") && Catch::Contains("CV_16UC1"));
  }
  SECTION("TUM associations file") {
    const std::string t = tmp / "t";
    std::filesystem::create_directories(t + "/rgb");
    std::filesystem::create_directories(t + "/depth");
    cv::imwrite(t + "/rgb/1.5.png", RandomImage(40, 30, CV_8UC3, 1, 0, 256));
    cv::imwrite(t + "/depth/1.49.png", RandomImage(40, 30, CV_16UC1, 1, 0, 3000));
    test::WriteText(t + "/associations.txt", "1.5 rgb/1.5.png 1.49 depth/1.49.png\n");
    auto r = io::OpenSequence(t);
    REQUIRE(r.ok());
    REQUIRE((*r)->info().num_frames == 1);
    auto f = (*r)->Read(0);
    REQUIRE(f.ok());
    REQUIRE(f->timestamp == 1.5);
    test::WriteText(t + "/associations.txt", "1.5 rgb/1.5.png\n");
    REQUIRE_THAT(io::OpenSequence(t).status().message(),
                 Catch::Contains("associations.txt") && Catch::Contains("line 1"));
  }
}

TEST_CASE("full calibration with a missing key is an error naming the key", "[io][sequence]") {
  test::TempDir tmp("cal");
  const std::string dir = tmp / "s";
  std::filesystem::create_directories(dir + "/left_image");
  std::filesystem::create_directories(dir + "/right_image");
  cv::imwrite(dir + "/left_image/frame_00001.png", RandomImage(64, 48, CV_8UC3, 1, 0, 256));
  cv::imwrite(dir + "/right_image/frame_00001.png", RandomImage(64, 48, CV_8UC3, 2, 0, 256));
  test::WriteText(dir + "/endoscope_calibration.yaml",
                  "%YAML:1.0\nM1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nM2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                  "D1: [0, 0, 0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-4.5, 0, 0]\n");
  REQUIRE_THAT(io::OpenSequence(dir).status().message(),
               Catch::Contains("endoscope_calibration.yaml") && Catch::Contains("D2 is missing"));
  test::WriteText(dir + "/endoscope_calibration.yaml",
                  "%YAML:1.0\nM1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nM2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                  "D1: [0, 0, 0, 0, 0]\nD2: [0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-4.5, 0, 0]\n");
  REQUIRE_THAT(io::OpenSequence(dir).status().message(), Catch::Contains("D2 has 3 coefficients"));
  test::WriteText(dir + "/endoscope_calibration.yaml",
                  "%YAML:1.0\nM1: [50, 0, 32, 0, 50, 24, 0, 0, 1]\nM2: [50, 0, 32, 0, 50, 24, 0, 0, 1]\n"
                  "D1: [0, 0, 0, 0, 0]\nD2: [0, 0, 0, 0, 0]\nR: [1, 0, 0, 0, 1, 0, 0, 0, 1]\nT: [-4.5, 0, 0]\n");
  auto r = io::OpenSequence(dir);
  REQUIRE(r.ok());
  REQUIRE((*r)->info().rig.baseline == Approx(0.0045));  // millimetres converted
}
