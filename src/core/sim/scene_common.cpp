#include "sim/scene_common.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <atomic>
#include <cmath>

#include "context_impl.hpp"
#include "sim/texture.hpp"

namespace nrslam::sim::detail {

cv::Mat ShadeLinear(const Context& ctx, const Hits& hits, const Eigen::Vector3d& eye, const Eigen::Vector3d& light,
                    const cv::Mat& albedo, const ShadingParams& p, RenderStats* stats, const MaterialFn* material,
                    std::vector<float>* specular_levels) {
  if (specular_levels) specular_levels->assign(static_cast<std::size_t>(hits.width) * hits.height, 0.0f);
  const int w = hits.width, h = hits.height;
  cv::Mat out(h, w, CV_32FC3);
  const double cx = (w - 1) * 0.5, cy = (h - 1) * 0.5;
  const double r2max = cx * cx + cy * cy;
  std::atomic<long> highlights{0}, valid{0};
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
      long hl = 0, va = 0;
      for (int y = r.begin(); y < r.end(); ++y) {
        cv::Vec3f* row = out.ptr<cv::Vec3f>(y);
        for (int x = 0; x < w; ++x) {
          const int k = y * w + x;
          const double vig = 1.0 - p.vignetting * ((x - cx) * (x - cx) + (y - cy) * (y - cy)) / r2max;
          if (!hits.valid(k)) {
            row[x] = cv::Vec3f::all(static_cast<float>(p.background * vig));
            continue;
          }
          ++va;
          const Eigen::Vector3d& P = hits.point[k];
          const Eigen::Vector3d& N = hits.normal[k];
          const Eigen::Vector3d Lv = light - P;
          const double dist = Lv.norm();
          const Eigen::Vector3d l = Lv / dist;
          const Eigen::Vector3d v = (eye - P).normalized();
          const Eigen::Vector3d hv = (l + v).normalized();
          const double ndl = std::max(0.0, N.dot(l));
          const double ndh = std::max(0.0, N.dot(hv));
          const double falloff = (p.reference_distance * p.reference_distance) / (dist * dist);
          cv::Vec3f a;
          double ks = p.specular, shin = p.shininess;
          if (material) {
            (*material)(k, &a, &ks, &shin);
          } else {
            a = SampleBilinear(albedo, (hits.sx[k] - p.tex_x0) / p.texel, (hits.sy[k] - p.tex_y0) / p.texel);
          }
          const double spec = ndl > 0 ? ks * std::pow(ndh, shin) : 0.0;
          const double diffuse = p.ambient + (1.0 - p.ambient) * ndl;
          const double s255 = 255.0 * spec * falloff * vig;
          if (s255 >= 40.0) ++hl;
          if (specular_levels) (*specular_levels)[static_cast<std::size_t>(k)] = static_cast<float>(s255);
          for (int c = 0; c < 3; ++c) row[x][c] = static_cast<float>(255.0 * a[c] * diffuse * falloff * vig + s255);
        }
      }
      highlights += hl;
      valid += va;
    });
  });
  if (stats) {
    stats->highlight_fraction = static_cast<double>(highlights.load()) / (static_cast<double>(w) * h);
    stats->valid_fraction = static_cast<double>(valid.load()) / (static_cast<double>(w) * h);
  }
  return out;
}

cv::Mat Finish(const Context& ctx, const cv::Mat& linear, const ShadingParams& p, RenderStats* stats) {
  const int w = linear.cols, h = linear.rows;
  cv::Mat out(h, w, CV_8UC3);
  std::atomic<long long> sum{0};
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
      long long s = 0;
      for (int y = r.begin(); y < r.end(); ++y) {
        const cv::Vec3f* in = linear.ptr<cv::Vec3f>(y);
        cv::Vec3b* o = out.ptr<cv::Vec3b>(y);
        for (int x = 0; x < w; ++x) {
          const std::uint64_t k = static_cast<std::uint64_t>(y) * w + x;
          for (int c = 0; c < 3; ++c) {
            const double n = p.noise_sigma > 0 ? p.noise_sigma * Gaussian(p.seed, p.frame, p.view * 3 + c, k) : 0.0;
            const long v = std::lround(in[x][c] + n);
            o[x][c] = static_cast<std::uint8_t>(std::clamp(v, 0L, 255L));
            s += o[x][c];
          }
        }
      }
      sum += s;
    });
  });
  if (stats) stats->mean_grey = static_cast<double>(sum.load()) / (3.0 * w * h);
  return out;
}

}  // namespace nrslam::sim::detail
