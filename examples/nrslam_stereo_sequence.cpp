// nrslam_stereo_sequence: dense depth on the first frames of a raw (unrectified) stereo
// recording. Rectifies with cv::stereoRectify (alpha 0) from an OpenCV FileStorage calibration
// (M1 D1 M2 D2 R T, T in millimetres), runs StereoMatcher and writes colour-mapped disparity
// PNGs; prints density, median depth and time per frame.
//
//   nrslam_stereo_sequence --left-dir DIR --right-dir DIR --calib FILE.yaml [--frames N]
//                          [--first I] [--pattern frame_%05d.jpg] [--min-disp A --max-disp B]
//                          [--backend auto|cpu|cuda] [--out-dir DIR] [--ply FILE]
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <fstream>
#include <string>
#include <vector>

#include <opencv2/calib3d.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "nrslam/nrslam.hpp"
#include "nrslam/stereo/stereo_matcher.hpp"

namespace {

int Fail(const std::string& m) {
  std::fprintf(stderr, "nrslam_stereo_sequence: %s\n", m.c_str());
  return 1;
}

cv::Vec3b Colour(double t) {
  t = std::clamp(t, 0.0, 1.0);
  const double r = std::clamp(std::min(4 * t - 2, -4 * t + 5), 0.0, 1.0);
  const double g = std::clamp(std::min(4 * t, -4 * t + 4), 0.0, 1.0);
  const double b = std::clamp(std::min(4 * t + 1, -4 * t + 3), 0.0, 1.0);
  return {static_cast<uchar>(255 * b), static_cast<uchar>(255 * g), static_cast<uchar>(255 * r)};
}

void WritePly(const std::string& path, const nrslam::PointCloud& c) {
  std::ofstream f(path);
  f << "ply\nformat ascii 1.0\nelement vertex " << c.size()
    << "\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\n"
       "property uchar blue\nend_header\n";
  for (std::size_t i = 0; i < c.size(); ++i)
    f << c.positions[i].x() << " " << c.positions[i].y() << " " << c.positions[i].z() << " " << int(c.colors[i].r)
      << " " << int(c.colors[i].g) << " " << int(c.colors[i].b) << "\n";
}

}  // namespace

int main(int argc, char** argv) {
  std::string left_dir, right_dir, calib, out_dir, pattern = "frame_%05d.jpg", backend = "auto", ply;
  int frames = 5, first = 1, min_disp = 0, max_disp = 96;
  for (int i = 1; i + 1 < argc; i += 2) {
    const std::string k = argv[i], v = argv[i + 1];
    if (k == "--left-dir") left_dir = v;
    else if (k == "--right-dir") right_dir = v;
    else if (k == "--calib") calib = v;
    else if (k == "--out-dir") out_dir = v;
    else if (k == "--pattern") pattern = v;
    else if (k == "--backend") backend = v;
    else if (k == "--ply") ply = v;
    else if (k == "--frames") frames = std::stoi(v);
    else if (k == "--first") first = std::stoi(v);
    else if (k == "--min-disp") min_disp = std::stoi(v);
    else if (k == "--max-disp") max_disp = std::stoi(v);
    else return Fail("unknown option " + k);
  }
  if (left_dir.empty() || right_dir.empty() || calib.empty())
    return Fail("usage: --left-dir DIR --right-dir DIR --calib FILE.yaml [--frames N] [--out-dir DIR]");
  cv::FileStorage fs(calib, cv::FileStorage::READ);
  if (!fs.isOpened()) return Fail(calib + ": cannot open the calibration");
  cv::Mat M1, D1, M2, D2, R, T;
  fs["M1"] >> M1;
  fs["D1"] >> D1;
  fs["M2"] >> M2;
  fs["D2"] >> D2;
  fs["R"] >> R;
  fs["T"] >> T;
  if (M1.empty() || D1.empty() || M2.empty() || D2.empty() || R.empty() || T.empty())
    return Fail(calib + ": needs M1, D1, M2, D2, R and T");
  for (cv::Mat* m : {&M1, &D1, &M2, &D2, &R, &T}) m->convertTo(*m, CV_64F);
  T = T.reshape(1, 3);

  auto kind = nrslam::ParseBackendKind(backend);
  if (!kind.ok()) return Fail(kind.status().ToString());
  nrslam::ContextOptions co;
  co.backend = *kind;
  auto ctx = nrslam::Context::Create(co);
  if (!ctx.ok()) return Fail(ctx.status().ToString());
  nrslam::StereoOptions opt;
  opt.min_disparity = min_disp;
  opt.max_disparity = max_disp;
  auto matcher = nrslam::StereoMatcher::Create(*ctx, opt);
  if (!matcher.ok()) return Fail(matcher.status().ToString());

  cv::Mat map1x, map1y, map2x, map2y, P1, P2, R1, R2, Q;
  for (int f = first; f < first + frames; ++f) {
    char name[256];
    std::snprintf(name, sizeof(name), pattern.c_str(), f);
    const cv::Mat l = cv::imread(left_dir + "/" + name, cv::IMREAD_COLOR);
    const cv::Mat r = cv::imread(right_dir + "/" + name, cv::IMREAD_COLOR);
    if (l.empty() || r.empty()) return Fail(std::string("frame ") + std::to_string(f) + ": cannot read " + name);
    if (map1x.empty()) {
      cv::stereoRectify(M1, D1, M2, D2, l.size(), R, T, R1, R2, P1, P2, Q, cv::CALIB_ZERO_DISPARITY, 0);
      cv::initUndistortRectifyMap(M1, D1, R1, P1, l.size(), CV_32FC1, map1x, map1y);
      cv::initUndistortRectifyMap(M2, D2, R2, P2, l.size(), CV_32FC1, map2x, map2y);
      std::printf("rectified: f %.2f px, cx %.2f, cy %.2f, baseline %.4f mm\n", P1.at<double>(0, 0),
                  P1.at<double>(0, 2), P1.at<double>(1, 2), -P2.at<double>(0, 3) / P2.at<double>(0, 0));
    }
    cv::Mat lr, rr;
    cv::remap(l, lr, map1x, map1y, cv::INTER_LINEAR);
    cv::remap(r, rr, map2x, map2y, cv::INTER_LINEAR);
    const auto t0 = std::chrono::steady_clock::now();
    auto res = matcher->Compute(lr, rr);
    const auto t1 = std::chrono::steady_clock::now();
    if (!res.ok()) return Fail("frame " + std::to_string(f) + ": " + res.status().ToString());
    nrslam::StereoRig rig;
    rig.left = {l.cols, l.rows, P1.at<double>(0, 0), P1.at<double>(1, 1), P1.at<double>(0, 2), P1.at<double>(1, 2)};
    rig.baseline = -P2.at<double>(0, 3) / P2.at<double>(0, 0) / 1000.0;  // mm -> m
    auto depth = nrslam::DisparityToDepth(*res, rig);
    if (!depth.ok()) return Fail(depth.status().ToString());
    std::vector<float> z;
    for (int y = 0; y < depth->rows; ++y)
      for (int x = 0; x < depth->cols; ++x)
        if (depth->at<float>(y, x) > 0) z.push_back(depth->at<float>(y, x));
    std::sort(z.begin(), z.end());
    const double ms = std::chrono::duration<double, std::milli>(t1 - t0).count();
    std::printf("frame %d: %s, density %.1f %%, median depth %.1f mm (5-95%%: %.1f-%.1f), %.1f ms\n", f,
                std::string(nrslam::ToString(res->backend)).c_str(), 100 * res->valid_fraction,
                z.empty() ? 0.0 : 1000 * z[z.size() / 2], z.empty() ? 0.0 : 1000 * z[z.size() / 20],
                z.empty() ? 0.0 : 1000 * z[z.size() * 19 / 20], ms);
    if (!out_dir.empty()) {
      cv::Mat vis(res->disparity.size(), CV_8UC3, cv::Scalar(0, 0, 0));
      for (int y = 0; y < vis.rows; ++y)
        for (int x = 0; x < vis.cols; ++x)
          if (res->valid.at<std::uint8_t>(y, x))
            vis.at<cv::Vec3b>(y, x) = Colour((res->disparity.at<float>(y, x) - min_disp) / double(max_disp - min_disp));
      cv::Mat both;
      cv::hconcat(lr, vis, both);
      const std::string out = out_dir + "/disparity_" + std::to_string(f) + ".png";
      if (!cv::imwrite(out, both)) return Fail(out + ": cannot write");
    }
    if (!ply.empty() && f == first) {
      auto cloud = nrslam::DisparityToPointCloud(*res, rig, nrslam::ImageView(lr));
      if (!cloud.ok()) return Fail(cloud.status().ToString());
      WritePly(ply, *cloud);
      std::printf("wrote %s (%zu points)\n", ply.c_str(), cloud->size());
    }
  }
  return 0;
}
