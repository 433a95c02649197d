// Readers on the shared real data (skipped cleanly when the data folder is absent).
#include <catch2/catch.hpp>
#include <filesystem>
#include <opencv2/core.hpp>
#include <opencv2/features2d.hpp>
#include <opencv2/imgcodecs.hpp>

#include "io/io_test_util.hpp"
#include "nrslam/io/sequence.hpp"
#include "support/test_support.hpp"

using namespace nrslam;
namespace fs = std::filesystem;

TEST_CASE("SCARED camp2: rectified on load with the documented f and baseline", "[io][sequence][data]") {
  auto dir = test::DataPath("scared_seq_camp2", "SCARED reader test");
  if (!dir) return;
  auto r = io::OpenSequence(*dir);
  REQUIRE(r.ok());
  const auto& info = (*r)->info();
  REQUIRE(info.format == io::SequenceFormat::kScared);
  REQUIRE(info.kind == io::SequenceKind::kStereo);
  REQUIRE(info.num_frames == 100);
  REQUIRE(info.width == 640);
  REQUIRE(info.height == 512);
  // README: cv2.stereoRectify(alpha=0) gives f = 555.13 px, cx = 320.06, cy = 255.54; baseline 4.133 mm.
  REQUIRE(info.rig.left.fx == Approx(555.13).margin(0.01));
  REQUIRE(info.rig.left.fy == Approx(555.13).margin(0.01));
  REQUIRE(info.rig.left.cx == Approx(320.06).margin(0.01));
  REQUIRE(info.rig.left.cy == Approx(255.54).margin(0.01));
  REQUIRE(info.rig.baseline == Approx(4.1326e-3).margin(0.5e-6));  // metres

  // After rectification matched features lie on the same row and have positive disparity
  // (README: median |dy| ~0.3 px, disparities ~37-53 px).
  for (int index : {0, 99}) {
    auto f = (*r)->Read(index);
    REQUIRE(f.ok());
    REQUIRE(f->left.size() == cv::Size(640, 512));
    REQUIRE(f->right.size() == cv::Size(640, 512));
    auto orb = cv::ORB::create(1500);
    std::vector<cv::KeyPoint> kl, kr;
    cv::Mat dl, dr;
    orb->detectAndCompute(f->left, cv::noArray(), kl, dl);
    orb->detectAndCompute(f->right, cv::noArray(), kr, dr);
    cv::BFMatcher matcher(cv::NORM_HAMMING, true);
    std::vector<cv::DMatch> m;
    matcher.match(dl, dr, m);
    std::vector<double> dy, disp;
    for (const auto& mm : m) {
      if (mm.distance > 40) continue;
      const auto& a = kl[mm.queryIdx].pt;
      const auto& b = kr[mm.trainIdx].pt;
      dy.push_back(std::abs(a.y - b.y));
      disp.push_back(a.x - b.x);
    }
    REQUIRE(dy.size() > 50);
    std::nth_element(dy.begin(), dy.begin() + dy.size() / 2, dy.end());
    std::nth_element(disp.begin(), disp.begin() + disp.size() / 2, disp.end());
    const double med_dy = dy[dy.size() / 2], med_disp = disp[disp.size() / 2];
    INFO("frame " << index << ": " << dy.size() << " matches, median |dy| " << med_dy << " px, median disparity "
                  << med_disp << " px");
    CHECK(med_dy < 1.0);
    CHECK(med_disp > 20.0);
    CHECK(med_disp < 80.0);
  }
}

TEST_CASE("SCARED layout errors name the file", "[io][sequence][data]") {
  auto dir = test::DataPath("scared_seq_camp2", "SCARED error test");
  if (!dir) return;
  test::TempDir tmp("scared");
  fs::create_directories(tmp / "left_image");
  fs::create_directories(tmp / "right_image");
  for (int i = 1; i <= 3; ++i) {
    const std::string name = "frame_0000" + std::to_string(i) + ".jpg";
    fs::copy_file(*dir + "/left_image/" + name, tmp / ("left_image/" + name));
    if (i < 3) fs::copy_file(*dir + "/right_image/" + name, tmp / ("right_image/" + name));
  }
  auto r = io::OpenSequence(tmp.str());
  REQUIRE(r.status().code() == StatusCode::kNotFound);
  REQUIRE_THAT(r.status().message(), Catch::Contains("endoscope_calibration.yaml"));
  fs::copy_file(*dir + "/endoscope_calibration.yaml", tmp / "endoscope_calibration.yaml");
  r = io::OpenSequence(tmp.str());
  REQUIRE_THAT(r.status().message(), Catch::Contains("unequal") && Catch::Contains("right_image"));
}

TEST_CASE("Redwood sample: sizes, intrinsics, millimetre depth and log poses", "[io][sequence][data]") {
  auto dir = test::DataPath("open3d_rgbd_sample", "Redwood reader test");
  if (!dir) return;
  auto r = io::OpenSequence(*dir);
  REQUIRE(r.ok());
  const auto& info = (*r)->info();
  REQUIRE(info.format == io::SequenceFormat::kRedwood);
  REQUIRE(info.kind == io::SequenceKind::kRgbd);
  REQUIRE(info.num_frames == 5);
  REQUIRE(info.width == 640);
  REQUIRE(info.height == 480);
  REQUIRE(info.intrinsics.fx == 525.0);
  REQUIRE(info.intrinsics.fy == 525.0);
  REQUIRE(info.intrinsics.cx == 319.5);
  REQUIRE(info.intrinsics.cy == 239.5);
  REQUIRE(info.depth_scale == 0.001);
  REQUIRE(info.has_ground_truth);
  const cv::Mat raw = cv::imread(*dir + "/depth/00002.png", cv::IMREAD_UNCHANGED);
  auto f = (*r)->Read(2);
  REQUIRE(f.ok());
  REQUIRE(f->color.size() == cv::Size(640, 480));
  REQUIRE(f->depth.type() == CV_32FC1);
  cv::Mat expected;
  raw.convertTo(expected, CV_32FC1, 0.001);
  REQUIRE(cv::norm(f->depth, expected, cv::NORM_INF) < 1e-6);
  double mn = 0, mx = 0;
  cv::minMaxLoc(f->depth, &mn, &mx);
  REQUIRE(mn == 0);  // holes stay 0
  REQUIRE(mx < 3.0);  // README: max ~2.7 m
  REQUIRE(mx > 1.0);
  // Poses come from trajectory.log (preferred over odometry.log); its first pose, as stored:
  auto f0 = (*r)->Read(0);
  REQUIRE(f0->gt_T_world_camera.has_value());
  const Eigen::Vector3d t0 = f0->gt_T_world_camera->translation();
  REQUIRE(t0.x() == Approx(-0.31057997014702826));
  REQUIRE(t0.y() == Approx(0.5730122438481298));
  REQUIRE(t0.z() == Approx(2.1264800183565487));
  REQUIRE(f0->gt_T_world_camera->rotation_matrix()(0, 0) == Approx(-0.2739592186924325).margin(1e-9));
  // The camera moves little between frames of this sample.
  REQUIRE(f0->gt_T_world_camera->DistanceTo(*f->gt_T_world_camera) < 0.2);
}

TEST_CASE("TUM layout built from the TUM sample frame: depth scale 5000 and association", "[io][sequence][data]") {
  auto dir = test::DataPath("open3d_rgbd_sample", "TUM reader test");
  if (!dir) return;
  test::TempDir tmp("tum");
  fs::create_directories(tmp / "rgb");
  fs::create_directories(tmp / "depth");
  const std::string c = *dir + "/other_formats/TUM_color.png", d = *dir + "/other_formats/TUM_depth.png";
  std::string rgb_txt = "# color images\n# file: 'x.bag'\n# timestamp filename\n";
  std::string depth_txt = "# depth maps\n# file: 'x.bag'\n# timestamp filename\n";
  std::string gt = "# timestamp tx ty tz qx qy qz qw\n";
  for (int i = 0; i < 3; ++i) {
    const std::string t = std::to_string(1305031102 + i) + ".175304";
    const std::string td = std::to_string(1305031102 + i) + ".160407";  // 15 ms apart, as in TUM
    fs::copy_file(c, tmp / ("rgb/" + t + ".png"));
    fs::copy_file(d, tmp / ("depth/" + td + ".png"));
    rgb_txt += t + " rgb/" + t + ".png\n";
    depth_txt += td + " depth/" + td + ".png\n";
    gt += t + " " + std::to_string(0.1 * i) + " 0 0 0 0 0 1\n";
  }
  depth_txt += "1305031200.0 depth/unmatched.png\n";  // no colour frame near it: not associated
  test::WriteText(tmp / "rgb.txt", rgb_txt);
  test::WriteText(tmp / "depth.txt", depth_txt);
  test::WriteText(tmp / "groundtruth.txt", gt);
  auto r = io::OpenSequence(tmp.str());
  REQUIRE(r.ok());
  const auto& info = (*r)->info();
  REQUIRE(info.format == io::SequenceFormat::kTum);
  REQUIRE(info.num_frames == 3);
  REQUIRE(info.depth_scale == Approx(1.0 / 5000.0));
  REQUIRE(info.intrinsics.fx == 525.0);
  REQUIRE(info.has_ground_truth);
  auto f = (*r)->Read(1);
  REQUIRE(f.ok());
  REQUIRE(f->timestamp == Approx(1305031103.175304));
  const cv::Mat raw = cv::imread(d, cv::IMREAD_UNCHANGED);
  REQUIRE(raw.type() == CV_16UC1);
  cv::Mat expected;
  raw.convertTo(expected, CV_32FC1, 1.0 / 5000.0);
  REQUIRE(cv::norm(f->depth, expected, cv::NORM_INF) < 1e-6);
  REQUIRE(f->gt_T_world_camera->translation().x() == Approx(0.1));

  SECTION("bad line in rgb.txt") {
    test::WriteText(tmp / "rgb.txt", rgb_txt + "oops\n");
    REQUIRE_THAT(io::OpenSequence(tmp.str()).status().message(), Catch::Contains("rgb.txt") && Catch::Contains("line 7"));
  }
  SECTION("missing depth.txt") {
    fs::remove(tmp / "depth.txt");
    REQUIRE_THAT(io::OpenSequence(tmp.str()).status().message(), Catch::Contains("depth.txt"));
  }
}
