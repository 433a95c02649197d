// The CPU speckle filter (strip-parallel union-find) against a plain flood fill, on random
// disparity maps with many small and a few large regions, at several thread counts.
#include <catch2/catch.hpp>

#include <cmath>
#include <random>
#include <vector>

#include "stereo/speckle_filter.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

// The definition: 4-connected regions of valid pixels with |d_a - d_b| <= range between
// neighbours; regions smaller than `window` are invalidated.
void FloodFillReference(std::vector<float>& disp, std::vector<float>& conf, std::vector<std::uint8_t>& valid, int w,
                        int h, int window, float range) {
  std::vector<int> label(disp.size(), 0), stack, members;
  int next = 0;
  for (int s = 0; s < w * h; ++s) {
    if (!valid[s] || label[s]) continue;
    ++next;
    members.clear();
    stack = {s};
    label[s] = next;
    while (!stack.empty()) {
      const int i = stack.back();
      stack.pop_back();
      members.push_back(i);
      const int x = i % w, y = i / w;
      for (const int j : {x > 0 ? i - 1 : -1, x + 1 < w ? i + 1 : -1, y > 0 ? i - w : -1, y + 1 < h ? i + w : -1})
        if (j >= 0 && valid[j] && !label[j] && std::fabs(disp[j] - disp[i]) <= range) {
          label[j] = next;
          stack.push_back(j);
        }
    }
    if (static_cast<int>(members.size()) < window)
      for (const int i : members) {
        disp[i] = std::nanf("");
        conf[i] = 0;
        valid[i] = 0;
      }
  }
}

}  // namespace

TEST_CASE("speckle filter: strip-parallel union-find equals the flood fill", "[stereo]") {
  for (const auto& [w, h, seed] : {std::tuple{97, 61, 1}, std::tuple{320, 240, 2}, std::tuple{5, 300, 3},
                                   std::tuple{400, 3, 4}}) {
    std::mt19937 rng(seed);
    std::uniform_real_distribution<float> u(0, 1);
    std::vector<float> disp(w * h), conf(w * h, 0.5f);
    std::vector<std::uint8_t> valid(w * h);
    // Smooth plateaus with steps, speckle noise and holes.
    for (int y = 0; y < h; ++y)
      for (int x = 0; x < w; ++x) {
        const int i = y * w + x;
        float d = 10.0f + 20.0f * std::floor((x / 23 + y / 17) % 3) + 0.3f * u(rng);
        if (u(rng) < 0.15f) d += 5.0f + 10.0f * u(rng);
        disp[i] = d;
        valid[i] = u(rng) < 0.9f ? 255 : 0;
        if (!valid[i]) disp[i] = std::nanf("");
      }
    for (const int window : {1, 4, 100, 2000}) {
      for (const float range : {0.5f, 2.0f}) {
        auto d_ref = disp, c_ref = conf;
        auto v_ref = valid;
        FloodFillReference(d_ref, c_ref, v_ref, w, h, window, range);
        for (const int threads : {1, 2, 3}) {
          auto d = disp, c = conf;
          auto v = valid;
          stereo::SpeckleWork work;
          stereo::SpeckleFilter(Context::Cpu(threads), d.data(), c.data(), v.data(), w, h, window, range, &work);
          INFO(w << "x" << h << " window " << window << " range " << range << " threads " << threads);
          CHECK(v == v_ref);
          long same = 0;
          for (int i = 0; i < w * h; ++i)
            same += (std::isnan(d[i]) && std::isnan(d_ref[i])) || d[i] == d_ref[i];
          CHECK(same == w * h);
          CHECK(c == c_ref);
        }
      }
    }
  }
}
