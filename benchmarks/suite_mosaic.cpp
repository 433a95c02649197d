// Suite "mosaic": the template map at 640 x 480 (default tissue scene, scan, GT depth and pose,
// no deformation): Integrate per frame while the map grows, Render from the current camera and from
// an overview camera 50 mm farther back; both blendings. Metrics: map size, stage counts and the
// sharpness (gradient energy) of the mosaic against the camera image of the same view.
#include <cstdlib>
#include <random>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include "bench.hpp"

namespace nrslam::bench {
namespace {

struct Frame {
  cv::Mat color, depth;
  SE3 T_wc;
};

double Energy(const cv::Mat& img, const cv::Mat& mask) { return Check(GradientEnergy(img, mask), "energy"); }

// jitter_px > 0: the poses given to Integrate carry a random error of about that many pixels
// (rotation and translation, seeded), as tracking leaves them; the evaluation view is exact.
void RunScene(const SuiteEnv& env, Reporter& rep, const std::string& scene_tag, bool matte, double jitter_px) {
  const int num_frames = env.quick ? 12 : 40;
  sim::TissueSceneOptions so;  // 640 x 480, fx 500
  so.breathing = false;
  if (matte) {
    so.specular_strength = 0;  // no view-dependent highlights to bake into the mosaic
    so.vignetting = 0;
  }
  auto scene = Check(sim::TissueScene::Create(Context::Cpu(), so), "scene");
  // The same scene without sensor noise: a clean reference image of the evaluation view.
  sim::TissueSceneOptions clean_o = so;
  clean_o.noise_sigma = 0;
  auto clean_scene = Check(sim::TissueScene::Create(Context::Cpu(), clean_o), "scene");
  const cv::Mat clean_view = Check(clean_scene.Render(2 * (num_frames / 2)), "render").left;
  std::vector<Frame> frames;
  for (int i = 0; i < num_frames; ++i) {
    auto f = Check(scene.Render(2 * i), "render");
    frames.push_back({f.left, f.gt_depth, *f.gt_T_world_camera});
  }
  const CameraIntrinsics K = scene.rig().left;
  for (const Context& ctx : env.contexts) {
    for (ColorBlending blend : {ColorBlending::kMultiBand, ColorBlending::kLinear}) {
      TemplateMapOptions o;
      o.blending = blend;
      auto map = Check(TemplateMap::Create(ctx, o), "create");
      std::vector<double> integrate_ms;
      std::size_t merged = 0, added = 0;
      std::mt19937 rng(3);
      std::normal_distribution<double> nd(0, 1);
      for (const Frame& f : frames) {
        SE3 T = f.T_wc;
        if (jitter_px > 0) {
          const double r = jitter_px / K.fx, t = jitter_px * so.camera_distance_m / K.fx;
          SE3::Tangent xi;
          xi << t * nd(rng), t * nd(rng), t * nd(rng), r * nd(rng), r * nd(rng), r * nd(rng);
          T = T * SE3::Exp(xi);
        }
        const auto t0 = std::chrono::steady_clock::now();
        Check(map.Integrate(f.color, f.depth, K, T), "integrate");
        Check(ctx.Synchronize(), "sync");
        integrate_ms.push_back(std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - t0).count());
        merged = map.last_stats().merged;
        added = map.last_stats().points_added;
      }
      // The first frame only inserts: time the frames after it.
      integrate_ms.erase(integrate_ms.begin());
      const std::string tag = scene_tag + "_" + std::string(ToString(blend));
      Record ri;
      ri.suite = "mosaic";
      ri.case_name = "integrate_640x480_" + tag;
      ri.backend = std::string(ToString(ctx.backend()));
      ri.device = ctx.device_name();
      ri.items = static_cast<double>(K.width * K.height);
      ri.samples_ms = integrate_ms;
      ri.Metric("frames", static_cast<double>(frames.size()));
      ri.Metric("map_points", static_cast<double>(map.size()));
      ri.Metric("last_merged", static_cast<double>(merged));
      ri.Metric("last_added", static_cast<double>(added));
      ri.Metric("reallocations", static_cast<double>(map.num_reallocations()));

      const Frame& view = frames[frames.size() / 2];
      TemplateRender last;
      Record rr;
      rr.suite = "mosaic";
      rr.case_name = "render_current_640x480_" + tag;
      rr.backend = ri.backend;
      rr.device = ri.device;
      rr.items = static_cast<double>(map.size());
      rr.samples_ms = TimeRepeated(ctx, 1, env.quick ? 3 : 9, [&] { last = Check(map.Render(K, view.T_wc), "render"); });
      const cv::Mat mask = (last.depth_m > 0) & (view.depth > 0);
      // NRSLAM_BENCH_MOSAIC_PNG=DIR writes the renders and the camera image for looking at.
      if (const char* dir = std::getenv("NRSLAM_BENCH_MOSAIC_PNG")) {
        const std::string base = std::string(dir) + "/mosaic_" + rr.backend + "_" + tag;
        cv::imwrite(base + "_current.png", last.color_bgr8);
        cv::imwrite(std::string(dir) + "/mosaic_camera_" + scene_tag + ".png", view.color);
      }
      const double em = Energy(last.color_bgr8, mask), er = Energy(view.color, mask);
      rr.Metric("gradient_energy_mosaic", em);
      rr.Metric("gradient_energy_camera", er);
      rr.Metric("sharpness_ratio", em / er);
      cv::Mat g1, g2, d;
      cv::cvtColor(last.color_bgr8, g1, cv::COLOR_BGR2GRAY);
      cv::cvtColor(view.color, g2, cv::COLOR_BGR2GRAY);
      cv::absdiff(g1, g2, d);
      rr.Metric("mean_abs_grey_error", cv::mean(d, mask)[0]);
      // Detail error against the noise-free image of the same view, on high-passed grey images
      // (minus a sigma-2 px blur): discounts the view-dependent shading (the light moves with the
      // camera) that no mosaic can match, and the reference's own sensor noise.
      cv::Mat f1, f2, b1, b2;
      g1.convertTo(f1, CV_32F);
      cv::Mat gc;
      cv::cvtColor(clean_view, gc, cv::COLOR_BGR2GRAY);
      gc.convertTo(f2, CV_32F);
      cv::GaussianBlur(f1, b1, cv::Size(0, 0), 2.0);
      cv::GaussianBlur(f2, b2, cv::Size(0, 0), 2.0);
      cv::Mat hp = cv::abs((f1 - b1) - (f2 - b2));
      cv::Mat inner;
      cv::erode(mask, inner, cv::Mat::ones(13, 13, CV_8U));
      rr.Metric("highpass_abs_err_vs_clean", cv::mean(hp, inner)[0]);

      const SE3 overview = view.T_wc * SE3(Eigen::Quaterniond::Identity(), Eigen::Vector3d(0, 0, -0.05));
      Record ro;
      ro.suite = "mosaic";
      ro.case_name = "render_overview_640x480_" + tag;
      ro.backend = ri.backend;
      ro.device = ri.device;
      ro.items = static_cast<double>(map.size());
      TemplateRender ov;
      ro.samples_ms = TimeRepeated(ctx, 1, env.quick ? 3 : 9, [&] { ov = Check(map.Render(K, overview), "render"); });
      if (const char* dir = std::getenv("NRSLAM_BENCH_MOSAIC_PNG"))
        cv::imwrite(std::string(dir) + "/mosaic_" + ro.backend + "_" + tag + "_overview.png", ov.color_bgr8);
      rep.Add(std::move(ri));
      rep.Add(std::move(rr));
      rep.Add(std::move(ro));
    }
  }
}

void RunMosaic(const SuiteEnv& env, Reporter& rep) {
  RunScene(env, rep, "tissue", false, 0.0);
  RunScene(env, rep, "tissue_jitter0.7px", false, 0.7);
  RunScene(env, rep, "matte", true, 0.0);
}

}  // namespace

NRSLAM_BENCH_SUITE("mosaic", "template map: planar-TSDF integrate + render at 640x480, multi-band vs linear", RunMosaic);

}  // namespace nrslam::bench
