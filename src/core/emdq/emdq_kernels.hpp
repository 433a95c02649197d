// Internal: EMDQ element functions shared by the CPU loops and the CUDA kernels (plain structs,
// double precision; no Eigen). Dual quaternions are 8 doubles [r_w r_x r_y r_z | d_w d_x d_y d_z].
#pragma once

#include <cmath>
#include <cstdint>

#include "../kernels/hd.hpp"

namespace nrslam::kernels::emdq {

struct V3 {
  double x = 0, y = 0, z = 0;
};
struct Dq {
  double v[8] = {1, 0, 0, 0, 0, 0, 0, 0};
};

NRSLAM_HD V3 Sub(V3 a, V3 b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
NRSLAM_HD double Dot(V3 a, V3 b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
NRSLAM_HD double Norm2(V3 a) { return Dot(a, a); }

// Hamilton product of quaternions (w, x, y, z).
NRSLAM_HD void QMul(const double* a, const double* b, double* o) {
  const double w = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
  const double x = a[0] * b[1] + b[0] * a[1] + a[2] * b[3] - a[3] * b[2];
  const double y = a[0] * b[2] + b[0] * a[2] + a[3] * b[1] - a[1] * b[3];
  const double z = a[0] * b[3] + b[0] * a[3] + a[1] * b[2] - a[2] * b[1];
  o[0] = w;
  o[1] = x;
  o[2] = y;
  o[3] = z;
}

// Rotation matrix (row-major) to a unit quaternion, Shepperd's method (stable near 180 degrees).
NRSLAM_HD void QuatFromRotation(const double* R, double* q) {
  const double tr = R[0] + R[4] + R[8];
  if (tr >= R[0] && tr >= R[4] && tr >= R[8]) {
    const double s = 2.0 * sqrt(1.0 + tr);
    q[0] = 0.25 * s;
    q[1] = (R[7] - R[5]) / s;
    q[2] = (R[2] - R[6]) / s;
    q[3] = (R[3] - R[1]) / s;
  } else if (R[0] >= R[4] && R[0] >= R[8]) {
    const double s = 2.0 * sqrt(1.0 + R[0] - R[4] - R[8]);
    q[0] = (R[7] - R[5]) / s;
    q[1] = 0.25 * s;
    q[2] = (R[1] + R[3]) / s;
    q[3] = (R[2] + R[6]) / s;
  } else if (R[4] >= R[8]) {
    const double s = 2.0 * sqrt(1.0 + R[4] - R[0] - R[8]);
    q[0] = (R[2] - R[6]) / s;
    q[1] = (R[1] + R[3]) / s;
    q[2] = 0.25 * s;
    q[3] = (R[5] + R[7]) / s;
  } else {
    const double s = 2.0 * sqrt(1.0 + R[8] - R[0] - R[4]);
    q[0] = (R[3] - R[1]) / s;
    q[1] = (R[2] + R[6]) / s;
    q[2] = (R[5] + R[7]) / s;
    q[3] = 0.25 * s;
  }
  if (q[0] < 0)
    for (int k = 0; k < 4; ++k) q[k] = -q[k];
}

// Rotation matrix of a (possibly non-unit) quaternion r, divided by |r|^2.
NRSLAM_HD void RotationOf(const double* r, double* R) {
  const double w = r[0], x = r[1], y = r[2], z = r[3];
  const double n = w * w + x * x + y * y + z * z;
  const double s = n > 0 ? 1.0 / n : 0.0;
  R[0] = (w * w + x * x - y * y - z * z) * s;
  R[1] = 2 * (x * y - w * z) * s;
  R[2] = 2 * (x * z + w * y) * s;
  R[3] = 2 * (x * y + w * z) * s;
  R[4] = (w * w - x * x + y * y - z * z) * s;
  R[5] = 2 * (y * z - w * x) * s;
  R[6] = 2 * (x * z - w * y) * s;
  R[7] = 2 * (y * z + w * x) * s;
  R[8] = (w * w - x * x - y * y + z * z) * s;
}

// sigma = r + eps 1/2 (0, t) r.
NRSLAM_HD Dq DqFromRt(const double* q, V3 t) {
  Dq o;
  for (int k = 0; k < 4; ++k) o.v[k] = q[k];
  const double tq[4] = {0, t.x, t.y, t.z};
  double d[4];
  QMul(tq, q, d);
  for (int k = 0; k < 4; ++k) o.v[4 + k] = 0.5 * d[k];
  return o;
}

// Translation of sigma: vec(2 d r*) / |r|^2.
NRSLAM_HD V3 TranslationOf(const Dq& s) {
  const double* r = s.v;
  const double* d = s.v + 4;
  const double n = r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3];
  const double inv = n > 0 ? 2.0 / n : 0.0;
  // vec(d r*) = r_w d_v - d_w r_v + r_v x d_v
  V3 t;
  t.x = (r[0] * d[1] - d[0] * r[1] + (r[2] * d[3] - r[3] * d[2])) * inv;
  t.y = (r[0] * d[2] - d[0] * r[2] + (r[3] * d[1] - r[1] * d[3])) * inv;
  t.z = (r[0] * d[3] - d[0] * r[3] + (r[1] * d[2] - r[2] * d[1])) * inv;
  return t;
}

// W(sigma, x) = R x + t, valid for a non-unit sigma (divides by |r|^2; the dual scalar part of d
// along r is ignored).
NRSLAM_HD V3 Warp(const Dq& s, V3 x) {
  double R[9];
  RotationOf(s.v, R);
  const V3 t = TranslationOf(s);
  return {R[0] * x.x + R[1] * x.y + R[2] * x.z + t.x, R[3] * x.x + R[4] * x.y + R[5] * x.z + t.y,
          R[6] * x.x + R[7] * x.y + R[8] * x.z + t.z};
}

// T(delta) (x) sigma with T(delta) = 1 + eps (0, delta / 2): adds delta to the output of sigma.
NRSLAM_HD void Reanchor(Dq& s, V3 delta) {
  const double tq[4] = {0, delta.x, delta.y, delta.z};
  double e[4];
  QMul(tq, s.v, e);
  for (int k = 0; k < 4; ++k) s.v[4 + k] += 0.5 * e[k];
}

// Gaussian-inlier / uniform-outlier posterior: exp(-e2 / 2 s2) / (exp(-e2 / 2 s2) + c), with
// c = a * normaliser * (1 - gamma) / gamma precomputed by the caller.
NRSLAM_HD double Posterior(double e2, double sigma2, double c, double floor_p) {
  const double g = exp(-e2 / (2.0 * sigma2));
  double p = g / (g + c);
  if (!(p >= floor_p)) p = floor_p;
  return p;
}

// Blends the neighbours' (sigma, mu) of L matches at once, each exactly as BlendOne below (the lanes
// only interleave independent dependency chains; every lane's sums run in its own slot order).
// `cone` (optional, per match): 1 when the match's quaternion is within 45 degrees (with a margin) of
// the identity, see InIdentityCone. When every neighbour of a lane is, no two of them are 90 degrees
// apart, every alignment dot product is positive and no sign can flip: the lane skips those tests
// (same result).
template <int L>
NRSLAM_HD void BlendLanes(const std::int32_t* const* ids, const double* const* kraw, int m2, const double* p,
                          const Dq* dq, const double* mu, bool align, Dq* const* out_dq, double* const* out_mu,
                          const std::uint8_t* cone = nullptr) {
  double wsum[L], wmax[L], inv[L], m[L], b[L][8];
  int ref[L];
  bool test[L];
  for (int l = 0; l < L; ++l) {
    wsum[l] = 0;
    wmax[l] = -1;
    ref[l] = -1;
  }
  unsigned all_in[L];
  for (int l = 0; l < L; ++l) all_in[l] = cone ? 1u : 0u;
  for (int k = 0; k < m2; ++k) {
    for (int l = 0; l < L; ++l) {
      const int j = ids[l][k];
      if (j < 0) continue;
      const double w = p[j] * kraw[l][k];
      if (cone) all_in[l] &= cone[j];
      wsum[l] += w;
      if (w > wmax[l]) {
        wmax[l] = w;
        ref[l] = j;
      }
    }
  }
  for (int l = 0; l < L; ++l) {
    inv[l] = 1.0 / (wsum[l] + 1e-9);
    test[l] = align && ref[l] >= 0 && !all_in[l];
    m[l] = 0;
    for (int c = 0; c < 8; ++c) b[l][c] = 0;
  }
  for (int k = 0; k < m2; ++k) {
    for (int l = 0; l < L; ++l) {
      const int j = ids[l][k];
      if (j < 0) continue;
      double w = p[j] * kraw[l][k] * inv[l];
      m[l] += w * mu[j];
      if (test[l]) {
        const double* r0 = dq[ref[l]].v;
        const double* rj = dq[j].v;
        if (r0[0] * rj[0] + r0[1] * rj[1] + r0[2] * rj[2] + r0[3] * rj[3] < 0) w = -w;
      }
      for (int c = 0; c < 8; ++c) b[l][c] += w * dq[j].v[c];
    }
  }
  for (int l = 0; l < L; ++l) {
    if (align) {
      const double n = sqrt(b[l][0] * b[l][0] + b[l][1] * b[l][1] + b[l][2] * b[l][2] + b[l][3] * b[l][3]);
      if (n > 0)
        for (int c = 0; c < 8; ++c) b[l][c] /= n;
    }
    for (int c = 0; c < 8; ++c) out_dq[l]->v[c] = b[l][c];
    *out_mu[l] = m[l];
  }
}

// True when the rotation part r of a dual quaternion is provably within 45 degrees of the identity
// quaternion (w^2 > (1/2 + 1e-7) |r|^2, w > 0): two such quaternions are less than 90 degrees apart,
// so their dot product is > 1e-7 |r_a| |r_b|, far above its rounding error.
NRSLAM_HD bool InIdentityCone(const Dq& s) {
  const double w = s.v[0];
  const double n2 = s.v[0] * s.v[0] + s.v[1] * s.v[1] + s.v[2] * s.v[2] + s.v[3] * s.v[3];
  return w > 0 && w * w > (0.5 + 1e-7) * n2;
}

// Blends the neighbours' (sigma, mu) of match i. ids/kraw: 2M entries (-1 = unused), p: previous
// posteriors, dq/mu: previous per-match values. With `align`, quaternions are put in the hemisphere
// of the largest-weight neighbour and the blend is divided by |r|.
NRSLAM_HD void BlendOne(const std::int32_t* ids, const double* kraw, int m2, const double* p, const Dq* dq,
                        const double* mu, bool align, Dq* out_dq, double* out_mu) {
  BlendLanes<1>(&ids, &kraw, m2, p, dq, mu, align, &out_dq, &out_mu);
}

}  // namespace nrslam::kernels::emdq

namespace nrslam::kernels::emdq {

// One field evaluation from the c nearest inliers (ids into the inlier list, squared distances d2
// sorted ascending): weights exp(-beta2 (d2 - d2[0])), sign alignment to the nearest, blend divided
// by |r|, then x' = mu W(sigma, x).
NRSLAM_HD void FieldBlend(V3 q, const std::int32_t* ids, const double* d2, int c, const std::int32_t* inlier_ids,
                          const Dq* dq, const double* mu, double beta2, bool align, V3* out_x, Dq* out_dq,
                          double* out_mu) {
  double b[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  double wsum = 0, m = 0;
  const double* r0 = dq[inlier_ids[ids[0]]].v;
  for (int t = 0; t < c; ++t) {
    const int j = inlier_ids[ids[t]];
    double w = exp(-beta2 * (d2[t] - d2[0]));
    wsum += w;
    m += w * mu[j];
    const double* rj = dq[j].v;
    if (align && r0[0] * rj[0] + r0[1] * rj[1] + r0[2] * rj[2] + r0[3] * rj[3] < 0) w = -w;
    for (int k = 0; k < 8; ++k) b[k] += w * dq[j].v[k];
  }
  const double nr = sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2] + b[3] * b[3]);
  for (int k = 0; k < 8; ++k) out_dq->v[k] = nr > 0 ? b[k] / nr : (k == 0 ? 1.0 : 0.0);
  m /= wsum;
  const V3 w = Warp(*out_dq, q);
  *out_x = {m * w.x, m * w.y, m * w.z};
  *out_mu = m;
}

// min_t [e2_t + mult * exp(0.003 d2_t / len2)] over the given neighbours.
NRSLAM_HD double FieldUncertainty(const std::int32_t* ids, const double* d2, int c, const double* e2, double mult,
                                  double len2) {
  double best = 1e300;
  for (int t = 0; t < c; ++t) {
    const double v = e2[ids[t]] + mult * exp(0.003 * d2[t] / len2);
    if (v < best) best = v;
  }
  return best;
}

// Squared distance in 2D (z ignored) or 3D.
NRSLAM_HD double Dist2(V3 a, V3 b, int dims) {
  const double dx = a.x - b.x, dy = a.y - b.y, dz = dims == 3 ? a.z - b.z : 0.0;
  return dx * dx + dy * dy + dz * dz;
}

}  // namespace nrslam::kernels::emdq

namespace nrslam::kernels::emdq {

// Best rotation R (row-major) with S1 ~ R S2 from A = sum w^2 S1 S2^T (row-major), by Horn's
// quaternion method: the eigenvector of the largest eigenvalue of a symmetric 4x4 matrix (cyclic
// Jacobi). Always a proper rotation (det +1), the same optimum as the SVD with the det fix.
NRSLAM_HD void FitRotationHorn(const double* A, double* R) {
  // S = A^T: S_ab = sum a_a b_b with a = S2 (source), b = S1 (target).
  const double Sxx = A[0], Sxy = A[3], Sxz = A[6];
  const double Syx = A[1], Syy = A[4], Syz = A[7];
  const double Szx = A[2], Szy = A[5], Szz = A[8];
  double N[4][4] = {{Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx},
                    {Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz},
                    {Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy},
                    {Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz}};
  double V[4][4] = {{1, 0, 0, 0}, {0, 1, 0, 0}, {0, 0, 1, 0}, {0, 0, 0, 1}};
  double scale = 0;
  for (int i = 0; i < 4; ++i)
    for (int j = 0; j < 4; ++j) scale += N[i][j] * N[i][j];
  for (int sweep = 0; sweep < 30; ++sweep) {
    double off = 0;
    for (int i = 0; i < 4; ++i)
      for (int j = i + 1; j < 4; ++j) off += N[i][j] * N[i][j];
    if (!(off > 1e-30 * scale)) break;
    for (int p = 0; p < 3; ++p)
      for (int q = p + 1; q < 4; ++q) {
        if (N[p][q] == 0) continue;
        const double theta = (N[q][q] - N[p][p]) / (2 * N[p][q]);
        const double t = (theta >= 0 ? 1.0 : -1.0) / (fabs(theta) + sqrt(theta * theta + 1));
        const double c = 1 / sqrt(t * t + 1), s = t * c;
        for (int k = 0; k < 4; ++k) {  // columns p, q
          const double nkp = N[k][p], nkq = N[k][q];
          N[k][p] = c * nkp - s * nkq;
          N[k][q] = s * nkp + c * nkq;
        }
        for (int k = 0; k < 4; ++k) {  // rows p, q
          const double npk = N[p][k], nqk = N[q][k];
          N[p][k] = c * npk - s * nqk;
          N[q][k] = s * npk + c * nqk;
        }
        for (int k = 0; k < 4; ++k) {
          const double vkp = V[k][p], vkq = V[k][q];
          V[k][p] = c * vkp - s * vkq;
          V[k][q] = s * vkp + c * vkq;
        }
      }
  }
  int best = 0;
  for (int i = 1; i < 4; ++i)
    if (N[i][i] > N[best][best]) best = i;
  double q[4] = {V[0][best], V[1][best], V[2][best], V[3][best]};
  const double nq = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!(nq > 0)) {
    q[0] = 1;
    q[1] = q[2] = q[3] = 0;
  }
  RotationOf(q, R);
}

// Closed-form 2D rotation about z: theta = atan2(sum w^2 (s2 x s1), sum w^2 (s2 . s1)), from the
// same A (only its 2x2 block is used).
NRSLAM_HD void FitRotation2D(const double* A, double* R) {
  const double c = A[0] + A[4];  // sum s1x s2x + s1y s2y
  const double s = A[3] - A[1];  // sum s1y s2x - s1x s2y
  const double th = atan2(s, c);
  const double ct = cos(th), st = sin(th);
  R[0] = ct;
  R[1] = -st;
  R[2] = 0;
  R[3] = st;
  R[4] = ct;
  R[5] = 0;
  R[6] = 0;
  R[7] = 0;
  R[8] = 1;
}

}  // namespace nrslam::kernels::emdq
