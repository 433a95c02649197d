// The strip-parallel host speckle filter against a plain flood fill over the whole image: the
// same pixels invalidated, for any number of strips, with regions that cross strip borders once
// or several times (also U shapes whose arms meet only in another strip).
#include <catch2/catch.hpp>
#include <cmath>
#include <cstring>
#include <limits>
#include <random>
#include <vector>

#include "kernels/stereo_kernels.hpp"
#include "stereo/speckle_filter.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

// The previous single flood fill (the definition of the result).
void ReferenceSpeckle(float* disp, float* conf, std::uint8_t* valid, int w, int h, int window, float range) {
  const std::size_t n = static_cast<std::size_t>(w) * h;
  std::vector<std::int32_t> label(n, 0), stack, members;
  std::int32_t next = 0;
  for (std::size_t s = 0; s < n; ++s) {
    if (!valid[s] || label[s] != 0) continue;
    ++next;
    members.clear();
    stack.assign(1, static_cast<std::int32_t>(s));
    label[s] = next;
    while (!stack.empty()) {
      const std::int32_t i = stack.back();
      stack.pop_back();
      members.push_back(i);
      const int x = i % w, y = i / w;
      auto visit = [&](int j) {
        if (valid[j] && label[j] == 0 && kernels::SpeckleLinked(disp[i], disp[j], range)) {
          label[j] = next;
          stack.push_back(j);
        }
      };
      if (x > 0) visit(i - 1);
      if (x + 1 < w) visit(i + 1);
      if (y > 0) visit(i - w);
      if (y + 1 < h) visit(i + w);
    }
    if (static_cast<int>(members.size()) < window)
      for (const std::int32_t i : members) {
        disp[i] = std::numeric_limits<float>::quiet_NaN();
        conf[i] = 0.0f;
        valid[i] = 0;
      }
  }
}

struct Map {
  int w, h;
  std::vector<float> disp, conf;
  std::vector<std::uint8_t> valid;
};

// Piecewise-constant disparities in random blobs of random sizes, random holes, and vertical
// stripes (long thin regions that cross every strip border).
Map RandomMap(int w, int h, std::uint32_t seed) {
  Map m{w, h, std::vector<float>(static_cast<std::size_t>(w) * h), std::vector<float>(static_cast<std::size_t>(w) * h),
        std::vector<std::uint8_t>(static_cast<std::size_t>(w) * h)};
  std::mt19937 rng(seed);
  std::uniform_real_distribution<float> u(0.f, 1.f);
  for (int y = 0; y < h; ++y)
    for (int x = 0; x < w; ++x) {
      const std::size_t i = static_cast<std::size_t>(y) * w + x;
      // Cells of varying size, each its own disparity level (levels 3 px apart: not linked).
      const int cell = (x / (3 + (y / 7) % 9)) * 131 + (y / (2 + (x / 11) % 7)) * 17;
      float d = 3.0f * static_cast<float>(cell % 23);
      if ((x / 5) % 6 == 0) d = 100.0f + 0.5f * static_cast<float>(y % 4);  // stripes, linked along y
      m.disp[i] = d + 0.5f * u(rng);
      m.conf[i] = 0.5f;
      m.valid[i] = u(rng) < 0.85f ? 255 : 0;
      if (!m.valid[i]) m.disp[i] = std::numeric_limits<float>::quiet_NaN();
    }
  // A U shape: two arms in the lower strips joined at the bottom, open at the top.
  for (int y = h / 4; y < h - 2; ++y)
    for (int x : {w / 3, 2 * w / 3}) {
      const std::size_t i = static_cast<std::size_t>(y) * w + x;
      m.disp[i] = 200.0f;
      m.valid[i] = 255;
    }
  for (int x = w / 3; x <= 2 * w / 3; ++x) {
    const std::size_t i = static_cast<std::size_t>(h - 2) * w + x;
    m.disp[i] = 200.0f;
    m.valid[i] = 255;
  }
  return m;
}

bool SameResult(const Map& a, const Map& b) {
  for (std::size_t i = 0; i < a.disp.size(); ++i) {
    if (a.valid[i] != b.valid[i] || std::memcmp(&a.conf[i], &b.conf[i], sizeof(float)) != 0) return false;
    if (a.valid[i] && std::memcmp(&a.disp[i], &b.disp[i], sizeof(float)) != 0) return false;
    if (!a.valid[i] && !(std::isnan(a.disp[i]) && std::isnan(b.disp[i]))) return false;
  }
  return true;
}

}  // namespace

TEST_CASE("Speckle filter: strips in parallel give the whole-image flood fill's result", "[stereo]") {
  const Context ctx = test::CpuContext();
  struct Case {
    int w, h, window;
    float range;
  };
  const Case cases[] = {{97, 80, 100, 2.0f}, {160, 123, 30, 1.0f}, {64, 40, 400, 2.0f}, {33, 200, 8, 0.7f}};
  detail::SpeckleWorkspace ws;  // re-used across sizes and strip counts
  for (const Case& c : cases) {
    const Map input = RandomMap(c.w, c.h, static_cast<std::uint32_t>(c.w * 7 + c.h));
    Map ref = input;
    ReferenceSpeckle(ref.disp.data(), ref.conf.data(), ref.valid.data(), c.w, c.h, c.window, c.range);
    long removed = 0;
    for (std::size_t i = 0; i < ref.valid.size(); ++i) removed += input.valid[i] != ref.valid[i];
    CHECK(removed > 0);  // the cases do remove regions
    for (int strips : {0, 1, 2, 3, 5, 8}) {
      Map m = input;
      detail::SpeckleFilter(ctx, m.disp.data(), m.conf.data(), m.valid.data(), c.w, c.h, c.window, c.range, &ws,
                            strips);
      INFO(c.w << "x" << c.h << " window " << c.window << ", " << strips << " strips");
      CHECK(SameResult(ref, m));
    }
  }
  // Window 0 leaves the map as it is.
  Map m = RandomMap(40, 40, 3);
  const Map before = m;
  detail::SpeckleFilter(ctx, m.disp.data(), m.conf.data(), m.valid.data(), 40, 40, 0, 2.0f, &ws, 2);
  CHECK(SameResult(before, m));
}
