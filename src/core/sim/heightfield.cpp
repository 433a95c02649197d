#include "sim/heightfield.hpp"

#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>

#include <algorithm>
#include <cmath>
#include <limits>

#include "context_impl.hpp"

namespace nrslam::sim::detail {

namespace {

constexpr int kBandRows = 16;
constexpr double kNear = 1e-3;  // metres

struct ProjectedVertex {
  double u = 0, v = 0, inv_z = 0;
  bool ok = false;
};

}  // namespace

Eigen::Matrix3d LookAt(const Eigen::Vector3d& eye, const Eigen::Vector3d& target, const Eigen::Vector3d& down) {
  const Eigen::Vector3d z = (target - eye).normalized();
  Eigen::Vector3d y = down - down.dot(z) * z;
  y.normalize();
  const Eigen::Vector3d x = y.cross(z);
  Eigen::Matrix3d r;
  r.col(0) = x;
  r.col(1) = y;
  r.col(2) = z;
  return r;
}

std::uint64_t Hash64(std::uint64_t a, std::uint64_t b, std::uint64_t c, std::uint64_t d) {
  auto mix = [](std::uint64_t z) {
    z += 0x9e3779b97f4a7c15ULL;
    z = (z ^ (z >> 30)) * 0xbf58476d1ce4e5b9ULL;
    z = (z ^ (z >> 27)) * 0x94d049bb133111ebULL;
    return z ^ (z >> 31);
  };
  std::uint64_t h = mix(a);
  h = mix(h ^ b);
  h = mix(h ^ c);
  return mix(h ^ d);
}

double Uniform01(std::uint64_t h) { return (static_cast<double>(h >> 11) + 0.5) * (1.0 / 9007199254740992.0); }

double Gaussian(std::uint64_t a, std::uint64_t b, std::uint64_t c, std::uint64_t d) {
  // Irwin-Hall: the sum of four 16-bit uniforms, standardised (unit variance, bounded at +-3.46).
  const std::uint64_t h = Hash64(a, b, c, d);
  const double sum = static_cast<double>((h & 0xffff) + ((h >> 16) & 0xffff) + ((h >> 32) & 0xffff) + (h >> 48));
  return (sum / 65535.0 - 2.0) * 1.7320508075688772;
}

void CastHeightField(const Context& ctx, const HeightField& field, const Domain& domain, double t, const View& view,
                     Hits* hits) {
  const int w = view.K.width, h = view.K.height;
  const std::size_t npix = static_cast<std::size_t>(w) * static_cast<std::size_t>(h);
  hits->width = w;
  hits->height = h;
  hits->depth.resize(npix);
  std::fill(hits->depth.begin(), hits->depth.end(), 0.0);
  // Only depth needs clearing: the other channels are read where depth > 0.
  hits->sx.resize(npix);
  hits->sy.resize(npix);
  hits->normal.resize(npix);
  hits->point.resize(npix);

  const int nx = domain.nx(), ny = domain.ny();
  const int vx = nx + 1, vy = ny + 1;
  const Eigen::Matrix3d R_cs = view.R_scene_camera.transpose();
  const CameraIntrinsics& K = view.K;

  // 1. Mesh vertices on the deformed surface, projected.
  std::vector<ProjectedVertex> verts(static_cast<std::size_t>(vx) * vy);  // ~1 MB, cheap next to the pixels
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, vy), [&](const tbb::blocked_range<int>& r) {
      for (int j = r.begin(); j < r.end(); ++j) {
        for (int i = 0; i < vx; ++i) {
          const double x = domain.x0 + i * domain.cell, y = domain.y0 + j * domain.cell;
          double gx, gy;
          const Eigen::Vector3d p(x, y, field.Height(x, y, t, &gx, &gy));
          const Eigen::Vector3d pc = R_cs * (p - view.c_scene);
          ProjectedVertex& pv = verts[static_cast<std::size_t>(j) * vx + i];
          if (pc.z() > kNear) {
            pv.u = K.fx * pc.x() / pc.z() + K.cx;
            pv.v = K.fy * pc.y() / pc.z() + K.cy;
            pv.inv_z = 1.0 / pc.z();
            pv.ok = true;
          }
        }
      }
    });
  });

  // 2. Rasterise per band of rows: z-buffer of 1/z (linear in screen space) with the start depth.
  const int nbands = (h + kBandRows - 1) / kBandRows;
  std::vector<double>& zbuf = hits->zbuf;  // 1/z, larger = nearer; 0 = empty
  zbuf.resize(npix);
  std::fill(zbuf.begin(), zbuf.end(), 0.0);
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, nbands), [&](const tbb::blocked_range<int>& r) {
      for (int band = r.begin(); band < r.end(); ++band) {
        const int row0 = band * kBandRows, row1 = std::min(h, row0 + kBandRows);
        for (int j = 0; j < ny; ++j) {
          for (int i = 0; i < nx; ++i) {
            const std::size_t a = static_cast<std::size_t>(j) * vx + i;
            const std::size_t idx[4] = {a, a + 1, a + vx, a + vx + 1};
            const ProjectedVertex* q[4] = {&verts[idx[0]], &verts[idx[1]], &verts[idx[2]], &verts[idx[3]]};
            if (!q[0]->ok || !q[1]->ok || !q[2]->ok || !q[3]->ok) continue;
            const double vmin = std::min({q[0]->v, q[1]->v, q[2]->v, q[3]->v});
            const double vmax = std::max({q[0]->v, q[1]->v, q[2]->v, q[3]->v});
            if (vmax < row0 - 0.5 || vmin > row1 - 0.5) continue;
            const double umin = std::min({q[0]->u, q[1]->u, q[2]->u, q[3]->u});
            const double umax = std::max({q[0]->u, q[1]->u, q[2]->u, q[3]->u});
            if (umax < -0.5 || umin > w - 0.5) continue;
            const int tris[2][3] = {{0, 1, 3}, {0, 3, 2}};
            for (const auto& tri : tris) {
              const ProjectedVertex& A = *q[tri[0]];
              const ProjectedVertex& B = *q[tri[1]];
              const ProjectedVertex& C = *q[tri[2]];
              const double area = (B.u - A.u) * (C.v - A.v) - (B.v - A.v) * (C.u - A.u);
              if (std::abs(area) < 1e-12) continue;
              const int u0 = std::max(0, static_cast<int>(std::ceil(std::min({A.u, B.u, C.u}))));
              const int u1 = std::min(w - 1, static_cast<int>(std::floor(std::max({A.u, B.u, C.u}))));
              const int v0 = std::max(row0, static_cast<int>(std::ceil(std::min({A.v, B.v, C.v}))));
              const int v1 = std::min(row1 - 1, static_cast<int>(std::floor(std::max({A.v, B.v, C.v}))));
              for (int pv = v0; pv <= v1; ++pv) {
                for (int pu = u0; pu <= u1; ++pu) {
                  const double w0 = ((B.u - pu) * (C.v - pv) - (B.v - pv) * (C.u - pu)) / area;
                  const double w1 = ((C.u - pu) * (A.v - pv) - (C.v - pv) * (A.u - pu)) / area;
                  const double w2 = 1.0 - w0 - w1;
                  const double eps = -1e-9;
                  if (w0 < eps || w1 < eps || w2 < eps) continue;
                  const double iz = w0 * A.inv_z + w1 * B.inv_z + w2 * C.inv_z;
                  double& zb = zbuf[static_cast<std::size_t>(pv) * w + pu];
                  if (iz > zb) zb = iz;
                }
              }
            }
          }
        }
      }
    });
  });

  // 3. Newton along each pixel ray to the analytic surface.
  const double max_jump = 3.0 * domain.cell;
  ctx.impl().Run([&] {
    tbb::parallel_for(tbb::blocked_range<int>(0, h), [&](const tbb::blocked_range<int>& r) {
      for (int pv = r.begin(); pv < r.end(); ++pv) {
        for (int pu = 0; pu < w; ++pu) {
          const std::size_t k = static_cast<std::size_t>(pv) * w + pu;
          if (zbuf[k] <= 0) continue;
          const Eigen::Vector3d d = view.R_scene_camera * Eigen::Vector3d((pu - K.cx) / K.fx, (pv - K.cy) / K.fy, 1.0);
          const Eigen::Vector3d& o = view.c_scene;
          const double s_start = 1.0 / zbuf[k];
          double s = s_start;
          double gx = 0, gy = 0;
          bool converged = false;
          for (int it = 0; it < 12; ++it) {
            const double x = o.x() + s * d.x(), y = o.y() + s * d.y();
            const double f = o.z() + s * d.z() - field.Height(x, y, t, &gx, &gy);
            const double df = d.z() - gx * d.x() - gy * d.y();
            if (std::abs(df) < 1e-9) break;
            const double step = f / df;
            s -= step;
            if (std::abs(step) < 1e-8) {
              converged = true;
              break;
            }
          }
          const Eigen::Vector3d p = o + s * d;
          const Eigen::Vector3d p_start = o + s_start * d;
          // A Newton run that left the visible triangle's neighbourhood or the domain keeps no hit
          // (it could have reached a hidden sheet); such pixels are rare and reported as "none".
          if (!converged || (p - p_start).head<2>().norm() > max_jump || p.x() < domain.x0 || p.x() > domain.x1 ||
              p.y() < domain.y0 || p.y() > domain.y1 || s <= kNear)
            continue;
          // The gradient of the last Newton step is that at p within the step tolerance.
          hits->depth[k] = s;
          hits->sx[k] = p.x();
          hits->sy[k] = p.y();
          hits->point[k] = p;
          hits->normal[k] = Eigen::Vector3d(-gx, -gy, 1.0).normalized();
        }
      }
    });
  });
}

}  // namespace nrslam::sim::detail
