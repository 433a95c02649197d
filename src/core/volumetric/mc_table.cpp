// Generation of the marching-cubes case table (see kernels/mc_table.hpp).
#include "kernels/mc_table.hpp"

#include <array>
#include <cstdlib>
#include <vector>

namespace nrslam::kernels {
namespace {

int EdgeOf(int c0, int c1) {
  const int diff = c0 ^ c1;
  const int axis = diff == 1 ? 0 : (diff == 2 ? 1 : 2);
  const int lo = c0 & c1;  // the corner with the axis bit clear
  const int b = (axis + 1) % 3, c = (axis + 2) % 3;
  return 4 * axis + ((lo >> b) & 1) + 2 * ((lo >> c) & 1);
}

// The two faces (axis, side) of a cube edge, as 2 * axis + side.
void EdgeFaces(int e, int f[2]) {
  const int a = e >> 2;
  const int b = (a + 1) % 3, c = (a + 2) % 3;
  f[0] = 2 * b + (e & 1);
  f[1] = 2 * c + ((e >> 1) & 1);
}
bool ShareFace(int e0, int e1) {
  int f0[2], f1[2];
  EdgeFaces(e0, f0);
  EdgeFaces(e1, f1);
  return f0[0] == f1[0] || f0[0] == f1[1] || f0[1] == f1[0] || f0[1] == f1[1];
}

McTable Build() {
  McTable t{};
  for (int cube = 0; cube < 256; ++cube) {
    std::array<int, 12> next;
    next.fill(-1);
    for (int axis = 0; axis < 3; ++axis) {
      for (int side = 0; side < 2; ++side) {
        const int b = (axis + 1) % 3, c = (axis + 2) % 3;
        // Face corners in the (b, c) plane, counter-clockwise seen from +axis (b x c = axis).
        const int base = side << axis;
        std::array<int, 4> fc = {base, base | (1 << b), base | (1 << b) | (1 << c), base | (1 << c)};
        if (side == 0) std::swap(fc[1], fc[3]);  // seen from -axis: reverse the order
        std::array<bool, 4> in;
        for (int k = 0; k < 4; ++k) in[k] = (cube >> fc[k]) & 1;
        // Each maximal cyclic run of inside corners gives a segment from the edge entering the run
        // to the edge leaving it.
        for (int k = 0; k < 4; ++k) {
          const int prev = (k + 3) % 4;
          if (!in[k] || in[prev]) continue;  // k starts a run
          int end = k;
          while (in[(end + 1) % 4]) end = (end + 1) % 4;
          const int e_in = EdgeOf(fc[prev], fc[k]);
          const int e_out = EdgeOf(fc[end], fc[(end + 1) % 4]);
          if (next[e_in] != -1) std::abort();  // the construction guarantees one segment per edge
          next[e_in] = e_out;
        }
      }
    }
    // Chain the segments into loops and fan-triangulate them.
    std::array<bool, 12> used{};
    int n = 0;
    for (int e = 0; e < 12; ++e) {
      if (next[e] == -1 || used[e]) continue;
      std::vector<int> loop;
      int cur = e;
      while (!used[cur]) {
        used[cur] = true;
        loop.push_back(cur);
        cur = next[cur];
        if (cur == -1) std::abort();
      }
      // Fan apex: one whose diagonals never join two vertices on the same cube face (such a
      // diagonal could coincide with a diagonal of the neighbouring cell: a non-manifold edge).
      const std::size_t L = loop.size();
      std::size_t apex = 0;
      for (std::size_t s = 0; s < L; ++s) {
        bool ok = true;
        for (std::size_t k = 2; k + 1 < L && ok; ++k) ok = !ShareFace(loop[s], loop[(s + k) % L]);
        if (ok) {
          apex = s;
          break;
        }
      }
      for (std::size_t k = 1; k + 1 < L; ++k) {
        if (n >= kMcMaxTriangles) std::abort();
        // The loops wind counter-clockwise seen from the outside (+D) side.
        t.edges[cube][3 * n + 0] = static_cast<std::int8_t>(loop[apex]);
        t.edges[cube][3 * n + 1] = static_cast<std::int8_t>(loop[(apex + k) % L]);
        t.edges[cube][3 * n + 2] = static_cast<std::int8_t>(loop[(apex + k + 1) % L]);
        ++n;
      }
    }
    t.count[cube] = static_cast<std::int8_t>(n);
  }
  return t;
}

}  // namespace

const McTable& MarchingCubesTable() {
  static const McTable table = Build();
  return table;
}

}  // namespace nrslam::kernels
