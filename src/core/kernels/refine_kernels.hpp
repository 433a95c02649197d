// Element functions of the Gauss-Newton / PCG solver of the graph-refinement energy
// (src/core/slam/refine_problem.hpp). Shared by src/backends/cpu (TBB loops) and src/backends/cuda
// (one persistent kernel). Plain doubles and POD types only (no Eigen, no std containers).
//
// Linearisation. The unknowns of one step are xi = (phi, rho) (a perturbation of the camera ->
// world pose, world frame) and delta_i (node displacement increments). With x_m = R^T (p_m - t) the
// observation in the world frame, the camera -> world pose is updated on the left,
//   R_wc <- Exp(phi) R_wc,  t_wc <- Exp(phi) t_wc + rho      (R_wc = R^T, t_wc = -R^T t),
// i.e. R <- R Exp(phi)^T, t <- -R t_wc, so x_m <- Exp(phi) x_m + rho and
//   J_m xi = phi x x_m + rho = -[x_m]_x phi + rho,   J_{m,k} = -w_mk I_3.
// Robust loss by IRLS: W_m = w_m rho'(s_m), s_m = w_m |r_m|^2 (Huber: rho' = 1 or delta / sqrt(s)).
// Node-node coupling is isotropic (J_{m,k} is a multiple of I_3): the node diagonal blocks of J^T W J
// are c_i I_3. Pose-node coupling of node i sums to B_i = -[[s_i]_x ; q_i I_3] (6 x 3) with
// s_i = sum_m w_mi W_m x_m, q_i = sum_m w_mi W_m.
#pragma once

#include <cmath>
#include <cstdint>

#include "kernels/hd.hpp"
#include "nrslam/core/types.hpp"
#include "slam/refine_problem.hpp"

namespace nrslam::kernels::refine {

// Index of the 21 unique entries of a symmetric 6 x 6 matrix stored as its upper triangle, row-major.
NRSLAM_HD int Sym6(int i, int j) {
  if (i > j) {
    const int k = i;
    i = j;
    j = k;
  }
  return i * 6 - (i * (i - 1)) / 2 + (j - i);
}

NRSLAM_HD void Cross(const double a[3], const double b[3], double out[3]) {
  const double x = a[1] * b[2] - a[2] * b[1], y = a[2] * b[0] - a[0] * b[2], z = a[0] * b[1] - a[1] * b[0];
  out[0] = x;
  out[1] = y;
  out[2] = z;
}

// Rodrigues: R = Exp(phi), row-major.
NRSLAM_HD void ExpSO3(const double phi[3], double R[9]) {
  const double th2 = phi[0] * phi[0] + phi[1] * phi[1] + phi[2] * phi[2];
  double a, b;
  if (th2 < 1e-12) {
    a = 1.0 - th2 / 6.0;
    b = 0.5 - th2 / 24.0;
  } else {
    const double th = sqrt(th2);
    a = sin(th) / th;
    b = (1.0 - cos(th)) / th2;
  }
  const double x = phi[0], y = phi[1], z = phi[2];
  R[0] = 1.0 - b * (y * y + z * z);
  R[1] = -a * z + b * x * y;
  R[2] = a * y + b * x * z;
  R[3] = a * z + b * x * y;
  R[4] = 1.0 - b * (x * x + z * z);
  R[5] = -a * x + b * y * z;
  R[6] = -a * y + b * x * z;
  R[7] = a * x + b * y * z;
  R[8] = 1.0 - b * (x * x + y * y);
}

// Applies the step xi = (phi, rho) to the world -> camera pose (R, t) as documented above.
NRSLAM_HD void ApplyPoseStep(const double R[9], const double t[3], const double xi[6], double R_out[9],
                             double t_out[3]) {
  double E[9];
  ExpSO3(xi, E);
  // t_wc = -R^T t
  double twc[3];
  for (int i = 0; i < 3; ++i) twc[i] = -(R[0 * 3 + i] * t[0] + R[1 * 3 + i] * t[1] + R[2 * 3 + i] * t[2]);
  double tn[3];
  for (int i = 0; i < 3; ++i) tn[i] = E[i * 3 + 0] * twc[0] + E[i * 3 + 1] * twc[1] + E[i * 3 + 2] * twc[2] + xi[3 + i];
  // R_new = R E^T
  double Rn[9];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      Rn[i * 3 + j] = R[i * 3 + 0] * E[j * 3 + 0] + R[i * 3 + 1] * E[j * 3 + 1] + R[i * 3 + 2] * E[j * 3 + 2];
  // t_new = -R_new t_wc_new
  for (int i = 0; i < 3; ++i) t_out[i] = -(Rn[i * 3 + 0] * tn[0] + Rn[i * 3 + 1] * tn[1] + Rn[i * 3 + 2] * tn[2]);
  for (int i = 0; i < 9; ++i) R_out[i] = Rn[i];
}

// Huber rho'(s) for s = w |r|^2 (delta <= 0: no robust loss).
NRSLAM_HD double HuberWeight(double s, double delta) {
  if (delta <= 0 || s <= delta * delta) return 1.0;
  return delta / sqrt(s);
}
NRSLAM_HD double HuberCost(double s, double delta) {
  if (delta <= 0 || s <= delta * delta) return s;
  return 2.0 * delta * sqrt(s) - delta * delta;
}

// x_m = R^T (p - t) and r_m = x_m - sum_k w_k d_k - c (d as floats, like RefineState).
template <typename D3>
NRSLAM_HD void MatchPointResidual(const slam::MatchEdge& m, const double R[9], const double t[3], const D3* d,
                                  double x[3], double r[3]) {
  const double q0 = m.p[0] - t[0], q1 = m.p[1] - t[1], q2 = m.p[2] - t[2];
  for (int i = 0; i < 3; ++i) {
    x[i] = R[0 * 3 + i] * q0 + R[1 * 3 + i] * q1 + R[2 * 3 + i] * q2;
    r[i] = x[i] - m.c[i];
  }
  for (int k = 0; k < slam::kMaxEdgeNodes; ++k) {
    const int n = m.node[k];
    if (n < 0) continue;
    const double w = m.w[k];
    r[0] -= w * d[n].x;
    r[1] -= w * d[n].y;
    r[2] -= w * d[n].z;
  }
}

// Adds the pose part of one match to the gradient g (6) and the upper triangle of H_pp (21):
// J^T W r = W (x x r, r), J^T W J = W [[|x|^2 I - x x^T, [x]_x], [-[x]_x, I]].
NRSLAM_HD void AccumulatePose(const double x[3], const double r[3], double W, double g[6], double h[21]) {
  double xr[3];
  Cross(x, r, xr);
  for (int i = 0; i < 3; ++i) {
    g[i] += W * xr[i];
    g[3 + i] += W * r[i];
  }
  const double xx = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
  for (int i = 0; i < 3; ++i)
    for (int j = i; j < 3; ++j) h[Sym6(i, j)] += W * ((i == j ? xx : 0.0) - x[i] * x[j]);
  // upper-right block [x]_x: rows phi, columns rho.
  const double X[9] = {0, -x[2], x[1], x[2], 0, -x[0], -x[1], x[0], 0};
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) h[Sym6(i, 3 + j)] += W * X[i * 3 + j];
  for (int i = 0; i < 3; ++i) h[Sym6(3 + i, 3 + i)] += W;
}

// Cholesky of a symmetric positive definite 6 x 6 (upper-triangle storage) into a full lower
// factor L (row-major 36). Returns false when not positive definite.
NRSLAM_HD bool Cholesky6(const double h[21], double L[36]) {
  for (int i = 0; i < 36; ++i) L[i] = 0;
  for (int j = 0; j < 6; ++j) {
    double s = h[Sym6(j, j)];
    for (int k = 0; k < j; ++k) s -= L[j * 6 + k] * L[j * 6 + k];
    if (!(s > 0)) return false;
    const double ljj = sqrt(s);
    L[j * 6 + j] = ljj;
    for (int i = j + 1; i < 6; ++i) {
      double v = h[Sym6(i, j)];
      for (int k = 0; k < j; ++k) v -= L[i * 6 + k] * L[j * 6 + k];
      L[i * 6 + j] = v / ljj;
    }
  }
  return true;
}

// Solves L L^T y = b in place.
NRSLAM_HD void CholeskySolve6(const double L[36], double b[6]) {
  for (int i = 0; i < 6; ++i) {
    double v = b[i];
    for (int k = 0; k < i; ++k) v -= L[i * 6 + k] * b[k];
    b[i] = v / L[i * 6 + i];
  }
  for (int i = 5; i >= 0; --i) {
    double v = b[i];
    for (int k = i + 1; k < 6; ++k) v -= L[k * 6 + i] * b[k];
    b[i] = v / L[i * 6 + i];
  }
}

// The inverse of a symmetric 6 x 6 from its Cholesky factor, as 21 upper-triangle entries.
NRSLAM_HD void Inverse6(const double L[36], double inv[21]) {
  for (int j = 0; j < 6; ++j) {
    double e[6] = {0, 0, 0, 0, 0, 0};
    e[j] = 1;
    CholeskySolve6(L, e);
    for (int i = 0; i <= j; ++i) inv[Sym6(i, j)] = e[i];
  }
}

NRSLAM_HD void SymMul6(const double a[21], const double v[6], double out[6]) {
  for (int i = 0; i < 6; ++i) {
    double s = 0;
    for (int j = 0; j < 6; ++j) s += a[Sym6(i, j)] * v[j];
    out[i] = s;
  }
}

// Inverse of a symmetric 3 x 3 (6 entries xx, xy, xz, yy, yz, zz) by the adjugate; false if singular.
NRSLAM_HD bool Inverse3(const double a[6], double inv[6]) {
  const double c00 = a[3] * a[5] - a[4] * a[4];
  const double c01 = a[2] * a[4] - a[1] * a[5];
  const double c02 = a[1] * a[4] - a[2] * a[3];
  const double det = a[0] * c00 + a[1] * c01 + a[2] * c02;
  if (!(det > 0)) return false;
  const double id = 1.0 / det;
  inv[0] = c00 * id;
  inv[1] = c01 * id;
  inv[2] = c02 * id;
  inv[3] = (a[0] * a[5] - a[2] * a[2]) * id;
  inv[4] = (a[1] * a[2] - a[0] * a[4]) * id;
  inv[5] = (a[0] * a[3] - a[1] * a[1]) * id;
  return true;
}

NRSLAM_HD void SymMul3(const double a[6], const double v[3], double out[3]) {
  const double x = a[0] * v[0] + a[1] * v[1] + a[2] * v[2];
  const double y = a[1] * v[0] + a[3] * v[1] + a[4] * v[2];
  const double z = a[2] * v[0] + a[4] * v[1] + a[5] * v[2];
  out[0] = x;
  out[1] = y;
  out[2] = z;
}

// The Schur-complement diagonal block of node i: c I_3 - B^T A^{-1} B, B = -[[s]_x ; q I_3],
// A^{-1} given as 21 upper-triangle entries. Returns its inverse (6 entries); false if singular.
NRSLAM_HD bool SchurNodeBlockInverse(double c, const double s[3], double q, const double Ainv[21], double out[6]) {
  // Columns of B (6 x 3): B e_j = -( [s]_x e_j ; q e_j ) = -( s x e_j ; q e_j ).
  double B[3][6];
  for (int j = 0; j < 3; ++j) {
    double e[3] = {0, 0, 0};
    e[j] = 1;
    double se[3];
    Cross(s, e, se);
    for (int i = 0; i < 3; ++i) {
      B[j][i] = -se[i];
      B[j][3 + i] = -(i == j ? q : 0.0);
    }
  }
  double AB[3][6];
  for (int j = 0; j < 3; ++j) SymMul6(Ainv, B[j], AB[j]);
  double S[6];
  int k = 0;
  for (int i = 0; i < 3; ++i)
    for (int j = i; j < 3; ++j) {
      double v = 0;
      for (int l = 0; l < 6; ++l) v += B[i][l] * AB[j][l];
      S[k++] = (i == j ? c : 0.0) - v;
    }
  return Inverse3(S, out);
}

// (B^T y) for node i: s x y_phi - q y_rho.
NRSLAM_HD void SchurCoupleT(const double s[3], double q, const double y[6], double out[3]) {
  Cross(s, y, out);
  for (int i = 0; i < 3; ++i) out[i] -= q * y[3 + i];
}

// J_p y for a match at x: y_phi x x + y_rho.
NRSLAM_HD void PoseApply(const double x[3], const double y[6], double out[3]) {
  Cross(y, x, out);
  for (int i = 0; i < 3; ++i) out[i] += y[3 + i];
}

}  // namespace nrslam::kernels::refine
