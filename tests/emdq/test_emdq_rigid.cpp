// EMDQ on rigid planar scenes: the local projective (homography) model of the leave-one-out
// refinement (EmdqOptions::refine_model = kProjective, refine_bandwidth_cap) and the Rigid() preset.
// docs/emdq.md "Rigid preset".
#include <Eigen/Dense>
#include <catch2/catch.hpp>
#include <cmath>
#include <fstream>
#include <limits>
#include <random>
#include <sstream>
#include <string>

#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

struct Pair {
  std::vector<Eigen::Vector2d> x1, x2;
  std::vector<int> label;  // 1 inlier, 0 gross outlier, 2 + k member of mismatch cluster k
};

Eigen::Vector2d Apply(const Eigen::Matrix3d& H, const Eigen::Vector2d& x) {
  const Eigen::Vector3d p = H * x.homogeneous();
  return p.head<2>() / p.z();
}

// The MAGSAC "adam" homography (x1 ~ H x2).
Eigen::Matrix3d AdamHomography() {
  Eigen::Matrix3d H;
  H << 4.5663421375731392, 0.13277587806759031, -566.39993060908751, 1.0716655877084331, 2.9098554624375348,
      -349.19085622748565, 0.0055600501458398744, 0.00011047941262746575, 1;
  return H;
}

// n gross outliers (x2 drawn by ux / uy, x1 > 40 px off H x2), label 0, appended to *p.
void AddGrossOutliers(const Eigen::Matrix3d& H, int n, std::uniform_real_distribution<double>& ux,
                      std::uniform_real_distribution<double>& uy, std::mt19937_64& rng, Pair* p) {
  std::uniform_real_distribution<double> ox(50, 500), oy(10, 450);
  for (int i = 0; i < n; ++i) {
    const Eigen::Vector2d x2(ux(rng), uy(rng));
    const Eigen::Vector2d f = Apply(H, x2);
    Eigen::Vector2d x1;
    do x1 = Eigen::Vector2d(ox(rng), oy(rng));
    while ((x1 - f).norm() < 40);
    p->x1.push_back(x1);
    p->x2.push_back(x2);
    p->label.push_back(0);
  }
}

// The matches in a random order (the generators append the classes in blocks).
Pair Shuffled(const Pair& p, std::mt19937_64& rng) {
  std::vector<int> order(p.x1.size());
  for (std::size_t i = 0; i < order.size(); ++i) order[i] = static_cast<int>(i);
  std::shuffle(order.begin(), order.end(), rng);
  Pair q;
  for (int i : order) {
    q.x1.push_back(p.x1[i]);
    q.x2.push_back(p.x2[i]);
    q.label.push_back(p.label[i]);
  }
  return q;
}

// A planar scene under strong perspective (the MAGSAC "adam" homography, x1 ~ H x2: the local scale
// changes by about x2 across the frame) with n_in inliers (noise px per axis), n_clusters clusters of
// `cluster_size` mutually consistent mismatches (all members of a cluster are shifted by the same
// 8-15 px vector off the homography, within 25 px of the cluster's centre in X2: a local fit through
// them follows them) and n_out gross outliers (> 40 px off).
Pair PlanarWithClusters(int n_in, int n_clusters, int cluster_size, int n_out, double noise, std::uint64_t seed) {
  const Eigen::Matrix3d H = AdamHomography();
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> ux(150, 520), uy(40, 420), ang(0, 2 * M_PI), off(8, 15), cr(0, 25);
  std::normal_distribution<double> nz(0, noise);
  Pair p;
  auto add = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b, int l) {
    p.x1.push_back(a);
    p.x2.push_back(b);
    p.label.push_back(l);
  };
  for (int i = 0; i < n_in; ++i) {
    const Eigen::Vector2d x2(ux(rng), uy(rng));
    add(Apply(H, x2) + Eigen::Vector2d(nz(rng), nz(rng)), x2, 1);
  }
  for (int k = 0; k < n_clusters; ++k) {
    const Eigen::Vector2d c(ux(rng), uy(rng));
    const double a = ang(rng), o = off(rng);
    const Eigen::Vector2d shift = o * Eigen::Vector2d(std::cos(a), std::sin(a));
    for (int m = 0; m < cluster_size; ++m) {
      const double b = ang(rng), r = cr(rng);
      const Eigen::Vector2d x2 = c + r * Eigen::Vector2d(std::cos(b), std::sin(b));
      add(Apply(H, x2) + shift + Eigen::Vector2d(nz(rng), nz(rng)), x2, 2 + k);
    }
  }
  AddGrossOutliers(H, n_out, ux, uy, rng, &p);
  return Shuffled(p, rng);
}

struct Counts {
  int inliers = 0, kept_inliers = 0, cluster = 0, kept_cluster = 0, kept_outliers = 0;
};

Counts Count(const Pair& p, const std::vector<std::uint8_t>& m) {
  Counts c;
  for (std::size_t i = 0; i < m.size(); ++i) {
    if (p.label[i] == 1) {
      ++c.inliers;
      c.kept_inliers += m[i];
    } else if (p.label[i] >= 2) {
      ++c.cluster;
      c.kept_cluster += m[i];
    } else {
      c.kept_outliers += m[i];
    }
  }
  return c;
}

Expected<EmdqResult> Run(const EmdqOptions& o, const Pair& p) {
  auto e = Emdq::Create(test::CpuContext(), o);
  if (!e.ok()) return e.status();
  return e->Compute2D(p.x1, p.x2);
}

}  // namespace

TEST_CASE("emdq local projective refinement rejects mismatch clusters on a planar perspective scene", "[emdq]") {
  // 150 inliers (0.5 px noise), 5 clusters of 6 consistent mismatches 8-15 px off, 40 gross outliers.
  const Pair p = PlanarWithClusters(150, 5, 6, 40, 0.5, 11);
  auto ra = Run(EmdqOptions::LocalAffine(), p);
  REQUIRE(ra.ok());
  const Counts ca = Count(p, ra->inlier);
  auto rr = Run(EmdqOptions::Rigid(), p);
  REQUIRE(rr.ok());
  const Counts cr = Count(p, rr->inlier);
  INFO("LocalAffine keeps " << ca.kept_inliers << " / " << ca.inliers << " inliers, " << ca.kept_cluster << " / "
                            << ca.cluster << " cluster members, " << ca.kept_outliers << " gross outliers");
  INFO("Rigid keeps " << cr.kept_inliers << " / " << cr.inliers << " inliers, " << cr.kept_cluster << " / "
                      << cr.cluster << " cluster members, " << cr.kept_outliers << " gross outliers; noise sigma "
                      << std::sqrt(rr->refined_noise_sigma2) << " px");
  // The local affine fit over 10 inliers follows the clusters (their members support each other).
  CHECK(ca.kept_cluster >= 25);  // measured 30 of 30
  // The wide local homography (40 inliers, up to 4 r) keeps every inlier and (measured) one cluster
  // member of 30, no gross outlier. It is a least-squares fit: larger clusters pull it (8 members:
  // 18 of 40 kept, docs/emdq.md), so this is not a full rejection guarantee.
  CHECK(cr.kept_inliers == cr.inliers);
  CHECK(cr.kept_cluster <= 2);
  CHECK(cr.kept_outliers == 0);
  // Same EM stage as LocalAffine: the refinement only changes the decision.
  CHECK(rr->p == ra->p);
  CHECK(rr->r1p_inlier == ra->r1p_inlier);
}

TEST_CASE("emdq local projective fit is exact on a noise-free homography at any bandwidth", "[emdq]") {
  // No noise, no outliers: the leave-one-out homography reproduces every match to rounding, where the
  // affine fit over the same wide bandwidth is off by the perspective (several px).
  const Pair p = PlanarWithClusters(120, 0, 0, 0, 0.0, 5);
  EmdqOptions o = EmdqOptions::Rigid();
  o.refine_confidence = 0;  // compare the residuals themselves
  o.refine_ridge = 0;
  o.refine_projective_ridge = 0;
  auto rp = Run(o, p);
  REQUIRE(rp.ok());
  EmdqOptions oa = o;
  oa.refine_model = EmdqRefineModel::kAffine;
  auto ra = Run(oa, p);
  REQUIRE(ra.ok());
  double max_p = 0, max_a = 0;
  for (std::size_t i = 0; i < p.x1.size(); ++i) {
    max_p = std::max(max_p, std::sqrt(rp->refined_error2[i]));
    max_a = std::max(max_a, std::sqrt(ra->refined_error2[i]));
  }
  INFO("max leave-one-out residual: projective " << max_p << " px, affine " << max_a << " px");
  CHECK(max_p < 1e-6);
  CHECK(max_a > 1.0);
  CHECK(rp->num_inliers == static_cast<int>(p.x1.size()));
}

TEST_CASE("emdq projective refinement: options validated, 3D uses the affine, defaults unchanged", "[emdq]") {
  auto bad = [](auto set, const char* field) {
    EmdqOptions b = EmdqOptions::Rigid();
    set(b);
    auto e = Emdq::Create(test::CpuContext(), b);
    REQUIRE(!e.ok());
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(e.status().message(), Catch::Contains(field));
  };
  bad([](EmdqOptions& b) { b.refine_bandwidth_cap = 0; }, "refine_bandwidth_cap");
  bad([](EmdqOptions& b) { b.refine_bandwidth_cap = std::numeric_limits<double>::infinity(); }, "refine_bandwidth_cap");
  bad([](EmdqOptions& b) { b.refine_projective_ridge = -1; }, "refine_projective_ridge");
  bad([](EmdqOptions& b) { b.refine_projective_ridge = std::numeric_limits<double>::quiet_NaN(); },
      "refine_projective_ridge");
  bad([](EmdqOptions& b) { b.refine_model = static_cast<EmdqRefineModel>(7); }, "refine_model");
  REQUIRE(EmdqOptions::Rigid().Validate().ok());
  CHECK(EmdqOptions{}.refine_model == EmdqRefineModel::kAffine);
  CHECK(EmdqOptions{}.refine_bandwidth_cap == 1.0);
  CHECK(ToString(EmdqRefineModel::kProjective) == "projective");

  // 3D: kProjective is the affine fit (same results bit for bit).
  SyntheticMatchOptions so = SyntheticMatchOptions3D();
  so.num_matches = 400;
  so.outlier_ratio = 0.5;
  so.seed = 3;
  const SyntheticMatches m = MakeSyntheticMatches(so, 3);
  EmdqOptions op = EmdqOptions::Rigid(), oa = op;
  oa.refine_model = EmdqRefineModel::kAffine;
  auto ep = Emdq::Create(test::CpuContext(), op).value();
  auto ea = Emdq::Create(test::CpuContext(), oa).value();
  const auto r3p = ep.Compute3D(m.x1, m.x2).value();
  const auto r3a = ea.Compute3D(m.x1, m.x2).value();
  CHECK(r3p.inlier == r3a.inlier);
  CHECK(r3p.refined_error2 == r3a.refined_error2);

  // Deterministic: two runs give the same decision and residuals.
  const Pair p = PlanarWithClusters(100, 3, 6, 30, 0.7, 2);
  auto r1 = Run(EmdqOptions::Rigid(), p).value();
  auto r2 = Run(EmdqOptions::Rigid(), p).value();
  CHECK(r1.inlier == r2.inlier);
  CHECK(r1.refined_error2 == r2.refined_error2);
}

TEST_CASE("emdq projective refinement never crashes or returns NaN on small, duplicated and degenerate inputs",
          "[emdq]") {
  auto e = Emdq::Create(test::CpuContext(), EmdqOptions::Rigid()).value();
  std::mt19937_64 rng(7);
  std::uniform_real_distribution<double> u(0, 100);
  for (int c = 0; c < 30; ++c) {
    const int n = 15 + c;
    std::vector<Eigen::Vector2d> a(n), b(n);
    for (int i = 0; i < n; ++i) {
      a[i] = {u(rng), u(rng)};
      // Shifted copies, collinear points and duplicates.
      b[i] = (i % 3 == 0) ? a[i] + Eigen::Vector2d(5, -3) : (i % 3 == 1 ? Eigen::Vector2d(a[i].x(), 50) : a[0]);
    }
    auto r = e.Compute2D(a, b);
    if (!r.ok()) {
      CHECK((r.status().code() == StatusCode::kNotConverged || r.status().code() == StatusCode::kInvalidArgument));
      continue;
    }
    for (int i = 0; i < n; ++i) {
      REQUIRE(std::isfinite(r->refined_p[i]));
      REQUIRE(std::isfinite(r->refined_error2[i]));
      REQUIRE(std::isfinite(r->refined_leverage[i]));
    }
  }
}

TEST_CASE("emdq Rigid on the MAGSAC homography pairs: F1 at least USAC_MAGSAC's", "[emdq][data]") {
  auto dir = test::DataPath("magsac_annotated_pairs/homography", "EMDQ Rigid on the MAGSAC homography pairs");
  if (!dir) return;
  // USAC_MAGSAC's F1 measured by nrslam_match_eval on the same matches and GT (docs/emdq.md).
  for (const auto& [name, magsac_f1] : {std::pair<std::string, double>{"adam", 1.0}, {"city", 1.0}, {"boat", 0.8488}}) {
    std::ifstream f(*dir + "/" + name + "_pts.txt"), fm(*dir + "/" + name + "_model.txt");
    REQUIRE(f);
    REQUIRE(fm);
    Eigen::Matrix3d H;  // x_A ~ H x_B
    for (int i = 0; i < 9; ++i) fm >> H(i / 3, i % 3);
    Pair p;
    std::string line;
    while (std::getline(f, line)) {
      std::istringstream is(line);
      double v[7];
      bool ok = true;
      for (double& x : v) ok = ok && static_cast<bool>(is >> x);
      if (!ok) continue;
      p.x1.emplace_back(v[0] / v[2], v[1] / v[2]);
      p.x2.emplace_back(v[3] / v[5], v[4] / v[5]);
      p.label.push_back((Apply(H, p.x2.back()) - p.x1.back()).norm() < 3.0 ? 1 : 0);
    }
    REQUIRE(p.x1.size() >= 20);
    auto r = Run(EmdqOptions::Rigid(), p);
    INFO(name << ": " << (r.ok() ? "ok" : r.status().ToString()));
    REQUIRE(r.ok());
    const Counts c = Count(p, r->inlier);
    const int tp = c.kept_inliers, fp = c.kept_outliers + c.kept_cluster, fn = c.inliers - c.kept_inliers;
    const double f1 = 2.0 * tp / (2.0 * tp + fp + fn);
    INFO("Rigid F1 " << f1 << " (USAC_MAGSAC " << magsac_f1 << ")");
    CHECK(f1 >= magsac_f1 - 1e-9);  // measured adam 1.000, city 1.000, boat 0.854
  }
}

TEST_CASE("emdq epipolar re-admission keeps parallax matches of a rigid non-planar scene", "[emdq]") {
  // Two pinhole views (f = 500 px, 640 x 480), the second camera 0.3 m to the side and rotated 2
  // degrees, of points on a wall at 4 m (even indices) and at random depths 3-6 m in front of it (odd
  // indices): disparities of 25-50 px that jump from point to point, which no smooth 2D field
  // follows. 300 true matches (0.5 px noise) and 60 gross outliers.
  std::mt19937_64 rng(21);
  std::uniform_real_distribution<double> uu(40, 600), uv(40, 440), uz(3, 6), ox(0, 640), oy(0, 480);
  std::normal_distribution<double> nz(0, 0.5);
  const double f = 500, cx = 320, cy = 240, a = 2.0 * M_PI / 180;
  Eigen::Matrix3d R;
  R << std::cos(a), 0, std::sin(a), 0, 1, 0, -std::sin(a), 0, std::cos(a);
  const Eigen::Vector3d t(-0.3, 0.02, 0);
  Pair p;
  for (int i = 0; i < 360; ++i) {
    const double zr = uz(rng);
    const double z = i % 2 == 0 ? 4.0 : zr;
    const Eigen::Vector2d xa(uu(rng), uv(rng));
    const Eigen::Vector3d X((xa.x() - cx) / f * z, (xa.y() - cy) / f * z, z);
    const Eigen::Vector3d Y = R * X + t;
    Eigen::Vector2d xb(f * Y.x() / Y.z() + cx, f * Y.y() / Y.z() + cy);
    if (i < 300) {
      p.x1.push_back(xa + Eigen::Vector2d(nz(rng), nz(rng)));
      p.x2.push_back(xb + Eigen::Vector2d(nz(rng), nz(rng)));
      p.label.push_back(1);
    } else {
      Eigen::Vector2d o;
      do o = Eigen::Vector2d(ox(rng), oy(rng));
      while ((o - xa).norm() < 60);
      p.x1.push_back(o);
      p.x2.push_back(xb);
      p.label.push_back(0);
    }
  }
  EmdqOptions o = EmdqOptions::Rigid();
  o.image_width = 640;
  o.image_height = 480;
  auto r0 = Run(o, p);
  REQUIRE(r0.ok());
  CHECK(r0->epipolar_readmitted == 0);  // off in Rigid()
  EmdqOptions oe = o;
  oe.refine_epipolar_confidence = 0.99;
  // Half the inliers lie on one wall: the planarity guard (median transfer error of one homography)
  // calls this scene planar and skips the test; without the guard the F test re-admits them.
  auto rg = Run(oe, p);
  REQUIRE(rg.ok());
  CHECK(rg->epipolar_readmitted == -1);
  oe.refine_planar_factor = 0;
  auto re = Run(oe, p);
  REQUIRE(re.ok());
  const Counts c0 = Count(p, r0->inlier), ce = Count(p, re->inlier);
  INFO("Rigid keeps " << c0.kept_inliers << " / " << c0.inliers << " (" << c0.kept_outliers << " outliers); with the "
                      << "epipolar test " << ce.kept_inliers << " (" << ce.kept_outliers << " outliers), "
                      << re->epipolar_readmitted << " re-admitted");
  CHECK(re->epipolar_readmitted > 0);
  CHECK(ce.kept_inliers > c0.kept_inliers);
  CHECK(ce.kept_outliers <= c0.kept_outliers + 2);
  CHECK(re->num_inliers == ce.kept_inliers + ce.kept_outliers);
  // The refinement itself is unchanged; only rejected matches can be re-admitted.
  CHECK(re->refined_p == r0->refined_p);
  for (std::size_t i = 0; i < p.x1.size(); ++i)
    if (r0->inlier[i]) CHECK(re->inlier[i]);

  // On a plane the test is skipped (a homography explains the inliers).
  const Pair pl = PlanarWithClusters(150, 0, 0, 40, 0.5, 4);
  EmdqOptions op = o;
  op.refine_epipolar_confidence = 0.99;
  auto rp = Run(op, pl);
  REQUIRE(rp.ok());
  CHECK(rp->epipolar_readmitted == -1);

  auto bad = [](auto set, const char* field) {
    EmdqOptions b = EmdqOptions::Rigid();
    set(b);
    auto e = Emdq::Create(test::CpuContext(), b);
    REQUIRE(!e.ok());
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(e.status().message(), Catch::Contains(field));
  };
  bad([](EmdqOptions& b) { b.refine_epipolar_confidence = 1.0; }, "refine_epipolar_confidence");
  bad([](EmdqOptions& b) { b.refine_epipolar_confidence = -0.1; }, "refine_epipolar_confidence");
  bad([](EmdqOptions& b) { b.refine_planar_factor = -1; }, "refine_planar_factor");
  bad([](EmdqOptions& b) { b.refine_planar_factor = std::numeric_limits<double>::infinity(); }, "refine_planar_factor");
  bad([](EmdqOptions& b) { b.refine_outlier_density_scale = 0; }, "refine_outlier_density_scale");
}

// ---- Local consensus inside the refinement (EmdqOptions::refine_consensus_samples) ---------------

namespace {

// Few matches, as graf 1->4 (59): n_in inliers on the adam homography (noise px per axis), three of
// them within 40 px of a cluster of `cluster_size` mutually consistent mismatches (one common 10-20 px
// shift off the homography, within 30 px of the cluster centre), n_near scattered near misses
// (each 7-30 px off in its own direction) and n_out gross outliers (> 40 px off).
Pair FewWithCluster(int n_in, int cluster_size, int n_near, int n_out, double noise, std::uint64_t seed) {
  const Eigen::Matrix3d H = AdamHomography();
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> ux(150, 520), uy(40, 420), cx(200, 470), cy(100, 360), ang(0, 2 * M_PI);
  std::uniform_real_distribution<double> near_in(-40, 40), near_cl(-30, 30), shift(10, 20), miss(7, 30);
  std::normal_distribution<double> nz(0, noise);
  Pair p;
  auto add = [&](const Eigen::Vector2d& a, const Eigen::Vector2d& b, int l) {
    p.x1.push_back(a);
    p.x2.push_back(b);
    p.label.push_back(l);
  };
  const Eigen::Vector2d c(cx(rng), cy(rng));
  for (int k = 0; k < n_in; ++k) {
    const Eigen::Vector2d x2 = k < 3 ? Eigen::Vector2d(c.x() + near_in(rng), c.y() + near_in(rng))
                                     : Eigen::Vector2d(ux(rng), uy(rng));
    add(Apply(H, x2) + Eigen::Vector2d(nz(rng), nz(rng)), x2, 1);
  }
  const double a = ang(rng), o = shift(rng);
  const Eigen::Vector2d sh = o * Eigen::Vector2d(std::cos(a), std::sin(a));
  for (int k = 0; k < cluster_size; ++k) {
    const Eigen::Vector2d x2(c.x() + near_cl(rng), c.y() + near_cl(rng));
    add(Apply(H, x2) + sh + Eigen::Vector2d(nz(rng), nz(rng)), x2, 2);
  }
  for (int k = 0; k < n_near; ++k) {
    const Eigen::Vector2d x2(ux(rng), uy(rng));
    const double b = ang(rng), m = miss(rng);
    add(Apply(H, x2) + m * Eigen::Vector2d(std::cos(b), std::sin(b)), x2, 0);
  }
  AddGrossOutliers(H, n_out, ux, uy, rng, &p);
  return Shuffled(p, rng);
}

// Rigid() is the least-squares refinement; the consensus setting measured in docs/emdq.md (chosen on
// synthetic cluster scenes) adds the local consensus.
EmdqOptions RigidLeastSquares() { return EmdqOptions::Rigid(); }
EmdqOptions RigidConsensus() {
  EmdqOptions o = EmdqOptions::Rigid();
  o.refine_consensus_samples = 128;
  o.refine_consensus_quantile = 1.0 / 3;
  o.refine_consensus_confidence = 0.99;
  return o;
}

}  // namespace

TEST_CASE("emdq local consensus rejects clusters of 8 mismatches that the least-squares fit keeps", "[emdq]") {
  // 150 inliers (0.5 px), 5 clusters of 8 consistent mismatches 8-15 px off the homography, 40 gross
  // outliers: clusters this large pull the weighted least-squares local homography (docs/emdq.md).
  const Pair p = PlanarWithClusters(150, 5, 8, 40, 0.5, 11);
  auto rl = Run(RigidLeastSquares(), p);
  REQUIRE(rl.ok());
  auto rc = Run(RigidConsensus(), p);
  REQUIRE(rc.ok());
  const Counts cl = Count(p, rl->inlier), cc = Count(p, rc->inlier);
  INFO("least squares keeps " << cl.kept_inliers << " / " << cl.inliers << " inliers, " << cl.kept_cluster << " / "
                              << cl.cluster << " cluster members, " << cl.kept_outliers << " gross outliers");
  INFO("consensus keeps " << cc.kept_inliers << " / " << cc.inliers << " inliers, " << cc.kept_cluster << " / "
                          << cc.cluster << " cluster members, " << cc.kept_outliers << " gross outliers");
  CHECK(cl.kept_cluster >= 10);  // measured 18 of 40
  CHECK(cc.kept_cluster <= 2);   // measured 0 of 40
  CHECK(cc.kept_inliers >= cc.inliers - 3);  // measured 149 of 150
  CHECK(cc.kept_outliers == 0);
  // The consensus changes only the refinement: R1P and the EM are the same.
  CHECK(rc->p == rl->p);
  CHECK(rc->r1p_inlier == rl->r1p_inlier);
}

TEST_CASE("emdq local consensus: few matches with a mismatch cluster beside true matches (graf 1->4 like)", "[emdq]") {
  // 59 matches: 18 inliers (1 px), a cluster of 6 mismatches shifted 10-20 px beside 3 of them,
  // 8 scattered near misses 7-30 px off, 27 gross outliers; summed over 6 scenes.
  int kept_in_l = 0, kept_bad_l = 0, kept_in_c = 0, kept_bad_c = 0, inliers = 0, runs = 0;
  for (std::uint64_t seed = 1; seed <= 6; ++seed) {
    const Pair p = FewWithCluster(18, 6, 8, 27, 1.0, seed);
    auto rl = Run(RigidLeastSquares(), p);
    auto rc = Run(RigidConsensus(), p);
    INFO("seed " << seed << ": " << rl.status().ToString() << " / " << rc.status().ToString());
    REQUIRE(rl.ok() == rc.ok());  // same EM stage
    if (!rl.ok()) continue;
    ++runs;
    const Counts cl = Count(p, rl->inlier), cc = Count(p, rc->inlier);
    inliers += cl.inliers;
    kept_in_l += cl.kept_inliers;
    kept_in_c += cc.kept_inliers;
    kept_bad_l += cl.kept_cluster + cl.kept_outliers;
    kept_bad_c += cc.kept_cluster + cc.kept_outliers;
  }
  INFO(runs << " scenes; least squares keeps " << kept_in_l << " / " << inliers << " inliers and " << kept_bad_l
            << " mismatches; consensus " << kept_in_c << " inliers and " << kept_bad_c << " mismatches");
  REQUIRE(runs >= 5);
  CHECK(kept_bad_l >= 40);                 // measured 65 mismatches kept (107 of 108 inliers)
  CHECK(kept_bad_c * 3 <= kept_bad_l);     // measured 17
  CHECK(kept_in_c * 100 >= 90 * inliers);  // measured 102 of 108
}

TEST_CASE("emdq local consensus: deterministic for a seed and thread count independent", "[emdq]") {
  const Pair p = PlanarWithClusters(120, 4, 7, 30, 0.7, 5);
  const EmdqOptions o = RigidConsensus();
  auto e1 = Emdq::Create(Context::Cpu(1), o).value();
  auto e2 = Emdq::Create(Context::Cpu(2), o).value();
  const auto r1 = e1.Compute2D(p.x1, p.x2).value();
  const auto r1b = e1.Compute2D(p.x1, p.x2).value();
  const auto r2 = e2.Compute2D(p.x1, p.x2).value();
  CHECK(r1.inlier == r1b.inlier);
  CHECK(r1.refined_error2 == r1b.refined_error2);
  CHECK(r1.inlier == r2.inlier);
  CHECK(r1.refined_error2 == r2.refined_error2);
  CHECK(r1.refined_p == r2.refined_p);
  // Another seed draws other samples (and another R1P order) but reaches the same kind of decision.
  EmdqOptions o7 = o;
  o7.seed = 7;
  const auto r7 = Emdq::Create(Context::Cpu(1), o7).value().Compute2D(p.x1, p.x2).value();
  const Counts c1 = Count(p, r1.inlier), c7 = Count(p, r7.inlier);
  CHECK(std::abs(c1.kept_inliers - c7.kept_inliers) <= 3);
  CHECK(c7.kept_cluster <= 3);
  // 3D: the consensus draws D + 1 = 4 matches for the affine; also deterministic.
  SyntheticMatchOptions so = SyntheticMatchOptions3D();
  so.num_matches = 300;
  so.outlier_ratio = 0.5;
  so.seed = 9;
  const SyntheticMatches m = MakeSyntheticMatches(so, 3);
  const auto a = e1.Compute3D(m.x1, m.x2).value();
  const auto b = e2.Compute3D(m.x1, m.x2).value();
  CHECK(a.inlier == b.inlier);
  CHECK(a.refined_error2 == b.refined_error2);
}

TEST_CASE("emdq local consensus: options validated, off by default, bad input is a typed error", "[emdq]") {
  CHECK(EmdqOptions{}.refine_consensus_samples == 0);
  CHECK(EmdqOptions::LocalAffine().refine_consensus_samples == 0);
  CHECK(EmdqOptions::Rigid().refine_consensus_samples == 0);
  auto bad = [](auto set, const char* field) {
    EmdqOptions b = RigidConsensus();
    set(b);
    auto e = Emdq::Create(test::CpuContext(), b);
    REQUIRE(!e.ok());
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(e.status().message(), Catch::Contains(field));
  };
  bad([](EmdqOptions& b) { b.refine_consensus_samples = -1; }, "refine_consensus_samples");
  bad([](EmdqOptions& b) { b.refine_consensus_confidence = 0; }, "refine_consensus_confidence");
  bad([](EmdqOptions& b) { b.refine_consensus_confidence = 1; }, "refine_consensus_confidence");
  bad([](EmdqOptions& b) { b.refine_consensus_confidence = std::numeric_limits<double>::quiet_NaN(); },
      "refine_consensus_confidence");
  bad([](EmdqOptions& b) { b.refine_consensus_quantile = 0; }, "refine_consensus_quantile");
  bad([](EmdqOptions& b) { b.refine_consensus_quantile = 1; }, "refine_consensus_quantile");
  bad([](EmdqOptions& b) { b.refine_consensus_quantile = std::numeric_limits<double>::infinity(); },
      "refine_consensus_quantile");

  auto e = Emdq::Create(test::CpuContext(), RigidConsensus()).value();
  Pair p = PlanarWithClusters(60, 1, 6, 10, 0.5, 3);
  p.x2[17].x() = std::numeric_limits<double>::quiet_NaN();
  auto r = e.Compute2D(p.x1, p.x2);
  REQUIRE(!r.ok());
  CHECK(r.status().code() == StatusCode::kInvalidArgument);
  CHECK_THAT(r.status().message(), Catch::Contains("17"));
  std::vector<Eigen::Vector2d> few(p.x1.begin(), p.x1.begin() + 5), few2(p.x2.begin(), p.x2.begin() + 5);
  auto rf = e.Compute2D(few, few2);
  REQUIRE(!rf.ok());
  CHECK(rf.status().code() == StatusCode::kInvalidArgument);
  // Exact data (no noise, no outliers): the local scale is ~0 and the threshold's floor keeps every
  // neighbour, so the fits stay exact (ridges and the noise test off to compare the residuals).
  EmdqOptions ox = RigidConsensus();
  ox.refine_ridge = 0;
  ox.refine_projective_ridge = 0;
  ox.refine_confidence = 0;
  const Pair exact = PlanarWithClusters(100, 0, 0, 0, 0.0, 8);
  auto rx = Run(ox, exact);
  REQUIRE(rx.ok());
  CHECK(rx->num_inliers == 100);
  double max_e2 = 0;
  for (double v : rx->refined_error2) max_e2 = std::max(max_e2, v);
  CHECK(max_e2 < 1e-12);
}
