// EMDQ on rigid scenes with strong perspective: the distance-relative and windowed R1P support
// (EmdqOptions::r1p_distance_tolerance, r1p_support_radius_*) and the local affine refinement of the
// final decision (EmdqOptions::refine_*, EmdqOptions::LocalAffine()). docs/emdq.md "Real pairs".
#include <Eigen/Dense>
#include <catch2/catch.hpp>
#include <cmath>
#include <fstream>
#include <functional>
#include <optional>
#include <limits>
#include <random>
#include <sstream>

#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"
#include "support/test_support.hpp"

using namespace nrslam;

namespace {

struct Pair {
  std::vector<Eigen::Vector2d> x1, x2;
  std::vector<std::uint8_t> gt;
};

struct Prf {
  double precision = 0, recall = 0, f1 = 0;
};

Prf Score(const std::vector<std::uint8_t>& gt, const std::vector<std::uint8_t>& m) {
  int tp = 0, fp = 0, fn = 0;
  for (std::size_t i = 0; i < gt.size(); ++i) {
    tp += m[i] && gt[i];
    fp += m[i] && !gt[i];
    fn += !m[i] && gt[i];
  }
  Prf s;
  s.precision = tp + fp ? double(tp) / (tp + fp) : 0.0;
  s.recall = tp + fn ? double(tp) / (tp + fn) : 0.0;
  s.f1 = s.precision + s.recall > 0 ? 2 * s.precision * s.recall / (s.precision + s.recall) : 0.0;
  return s;
}

Eigen::Vector2d Apply(const Eigen::Matrix3d& H, const Eigen::Vector2d& x) {
  const Eigen::Vector3d p = H * x.homogeneous();
  return p.head<2>() / p.z();
}

// A rigid planar scene under strong perspective (the homography of the MAGSAC "adam" pair:
// the local scale between the images varies by about x2 across the frame), x1 ~ H x2.
// n_in inliers with `noise` px Gaussian noise, n_near "near misses" `near_lo`..`near_hi` px off
// (mislocalised features: outliers for a 3 px ground truth), n_out gross outliers (> 40 px off).
Pair PerspectivePair(int n_in, int n_near, int n_out, double noise, std::uint64_t seed, double near_lo = 5,
                     double near_hi = 10) {
  Eigen::Matrix3d H;
  H << 4.5663421375731392, 0.13277587806759031, -566.39993060908751, 1.0716655877084331, 2.9098554624375348,
      -349.19085622748565, 0.0055600501458398744, 0.00011047941262746575, 1;
  std::mt19937_64 rng(seed);
  std::uniform_real_distribution<double> ux(150, 520), uy(40, 420), ang(0, 2 * M_PI), rad(near_lo, near_hi);
  std::uniform_real_distribution<double> ox(50, 500), oy(10, 450);
  std::normal_distribution<double> nz(0, noise);
  Pair p;
  const int n = n_in + n_near + n_out;
  for (int i = 0; i < n; ++i) {
    const Eigen::Vector2d x2(ux(rng), uy(rng));
    const Eigen::Vector2d f = Apply(H, x2);
    Eigen::Vector2d x1;
    std::uint8_t label = 0;
    if (i < n_in) {
      x1 = f + Eigen::Vector2d(nz(rng), nz(rng));
      label = 1;
    } else if (i < n_in + n_near) {
      const double a = ang(rng);
      x1 = f + rad(rng) * Eigen::Vector2d(std::cos(a), std::sin(a));
    } else {
      do x1 = Eigen::Vector2d(ox(rng), oy(rng));
      while ((x1 - f).norm() < 40);
    }
    p.x1.push_back(x1);
    p.x2.push_back(x2);
    p.gt.push_back(label);
  }
  // Interleave (the generator put the classes in blocks).
  std::vector<int> order(n);
  for (int i = 0; i < n; ++i) order[i] = i;
  std::shuffle(order.begin(), order.end(), rng);
  Pair q;
  for (int i : order) {
    q.x1.push_back(p.x1[i]);
    q.x2.push_back(p.x2[i]);
    q.gt.push_back(p.gt[i]);
  }
  return q;
}

Expected<EmdqResult> Run(const EmdqOptions& o, const Pair& p, const Context& ctx = test::CpuContext()) {
  auto e = Emdq::Create(ctx, o);
  if (!e.ok()) return e.status();
  return e->Compute2D(p.x1, p.x2);
}

}  // namespace

TEST_CASE("emdq strong perspective: the global R1P finds no consensus, the distance-relative one does", "[emdq]") {
  // 23 matches (20 inliers, 3 gross outliers) on the adam homography: as on the real adam pair, no
  // similarity anchored anywhere has 15 matches within H of it, so the authors' rule fails.
  const Pair p = PerspectivePair(20, 0, 3, 0.5, 3);
  const EmdqOptions base;
  auto r0 = Run(base, p);
  REQUIRE(!r0.ok());
  CHECK(r0.status().code() == StatusCode::kNotConverged);
  CHECK_THAT(r0.status().message(), Catch::Contains("R1P-RANSAC"));

  EmdqOptions k = base;
  k.r1p_distance_tolerance = 0.05;
  auto rk = Run(k, p);
  INFO(rk.status().ToString());
  REQUIRE(rk.ok());
  const Prf sk = Score(p.gt, rk->inlier);
  INFO("kappa 0.05: precision " << sk.precision << " recall " << sk.recall);
  CHECK(sk.precision >= 0.95);
  CHECK(sk.f1 >= 0.85);

  // The local support window (radius = the EM kernel radius) rescues it too.
  EmdqOptions w = base;
  w.r1p_support_radius_px = 80;
  auto rw = Run(w, p);
  INFO(rw.status().ToString());
  REQUIRE(rw.ok());
  CHECK(Score(p.gt, rw->inlier).f1 >= 0.8);

  // With the local affine decision both precision and recall are high.
  auto rl = Run(EmdqOptions::LocalAffine(), p);
  REQUIRE(rl.ok());
  const Prf sl = Score(p.gt, rl->inlier);
  INFO("LocalAffine: precision " << sl.precision << " recall " << sl.recall);
  CHECK(sl.precision >= 0.95);
  CHECK(sl.recall >= 0.95);
  CHECK(sl.f1 > sk.f1);
}

TEST_CASE("emdq local affine decision rejects near misses on a rigid perspective scene", "[emdq]") {
  // 400 inliers (0.7 px noise), 40 near misses 5-10 px off the homography, 60 gross outliers. The EM
  // decides at H (about 20-25 px here): it keeps the near misses. The local affine residual of a true
  // match is at the noise level, so the refined decision drops them.
  const Pair p = PerspectivePair(400, 40, 60, 0.7, 3);
  auto r0 = Run(EmdqOptions{}, p);
  REQUIRE(r0.ok());
  const Prf s0 = Score(p.gt, r0->inlier);
  auto rl = Run(EmdqOptions::LocalAffine(), p);
  REQUIRE(rl.ok());
  const Prf sl = Score(p.gt, rl->inlier);
  INFO("default P " << s0.precision << " R " << s0.recall << "; LocalAffine P " << sl.precision << " R " << sl.recall
                    << " noise sigma " << std::sqrt(rl->refined_noise_sigma2) << " px, " << rl->refine_iterations
                    << " refine iterations");
  CHECK(s0.precision < 0.95);  // the old decision keeps most near misses
  CHECK(sl.precision >= 0.98);
  CHECK(sl.recall >= 0.97);
  CHECK(sl.f1 > s0.f1);
  // The refined residual of inliers is close to the noise (0.7 px per axis): far below the EM's.
  CHECK(std::sqrt(rl->refined_noise_sigma2) < 1.5);
}

TEST_CASE("emdq refinement leaves the EM outputs unchanged and reports its own", "[emdq]") {
  for (int dims : {2, 3}) {
    SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
    so.num_matches = 600;
    so.outlier_ratio = 0.5;
    so.seed = 4;
    const SyntheticMatches m = MakeSyntheticMatches(so, dims);
    std::vector<Eigen::Vector2d> a, b;
    for (std::size_t i = 0; i < m.x1.size(); ++i) {
      a.push_back(m.x1[i].head<2>());
      b.push_back(m.x2[i].head<2>());
    }
    EmdqOptions o;
    o.image_width = 800;
    o.image_height = 600;
    auto e0 = Emdq::Create(test::CpuContext(), o).value();
    const auto r0 = (dims == 3 ? e0.Compute3D(m.x1, m.x2) : e0.Compute2D(a, b)).value();
    CHECK(r0.refined_p.empty());
    CHECK(r0.refine_iterations == 0);
    EmdqOptions orf = o;
    orf.refine_iterations = 10;
    orf.refine_confidence = 0.999;
    auto e1 = Emdq::Create(test::CpuContext(), orf).value();
    const auto r1 = (dims == 3 ? e1.Compute3D(m.x1, m.x2) : e1.Compute2D(a, b)).value();
    INFO("dims " << dims);
    CHECK(r1.r1p_inlier == r0.r1p_inlier);
    CHECK(r1.p == r0.p);
    CHECK(r1.error2 == r0.error2);
    CHECK(r1.iterations == r0.iterations);
    REQUIRE(r1.refined_p.size() == m.x1.size());
    REQUIRE(r1.refined_error2.size() == m.x1.size());
    REQUIRE(r1.refined_leverage.size() == m.x1.size());
    CHECK(r1.refine_iterations >= 1);
    CHECK(r1.refine_iterations <= 10);
    CHECK(r1.refined_noise_sigma2 > 0);
    const double H2 = r1.threshold * r1.threshold;
    int agree = 0;
    for (std::size_t i = 0; i < m.x1.size(); ++i) {
      REQUIRE(std::isfinite(r1.refined_p[i]));
      REQUIRE(std::isfinite(r1.refined_error2[i]));
      REQUIRE(r1.refined_leverage[i] >= 0);
      if (r1.inlier[i]) {
        CHECK(r1.refined_p[i] > 0.5);
        CHECK(r1.refined_error2[i] < H2);
      }
      agree += r1.inlier[i] == r0.inlier[i];
    }
    // On a smooth synthetic warp at 50 % outliers both decisions agree almost everywhere.
    CHECK(agree >= static_cast<int>(0.97 * m.x1.size()));
    const auto s = [&] {
      int tp = 0, fp = 0, fn = 0;
      for (std::size_t i = 0; i < m.x1.size(); ++i) {
        tp += r1.inlier[i] && m.inlier[i];
        fp += r1.inlier[i] && !m.inlier[i];
        fn += !r1.inlier[i] && m.inlier[i];
      }
      return std::pair<double, double>(double(tp) / (tp + fp), double(tp) / (tp + fn));
    }();
    INFO("refined precision " << s.first << " recall " << s.second);
    CHECK(s.first >= 0.98);
    CHECK(s.second >= 0.98);
  }
}

TEST_CASE("emdq distance tolerance and support window: zero is the authors' rule, options are validated", "[emdq]") {
  SyntheticMatchOptions so;
  so.num_matches = 500;
  so.outlier_ratio = 0.7;
  so.seed = 9;
  const SyntheticMatches m = MakeSyntheticMatches(so, 2);
  Pair p;
  for (std::size_t i = 0; i < m.x1.size(); ++i) {
    p.x1.push_back(m.x1[i].head<2>());
    p.x2.push_back(m.x2[i].head<2>());
  }
  EmdqOptions o;
  o.image_width = 800;
  o.image_height = 600;
  const auto r0 = Run(o, p).value();
  EmdqOptions z = o;
  z.r1p_distance_tolerance = 0;
  z.r1p_support_radius_px = 0;
  z.r1p_min_local_inliers = 3;  // unused without a window
  z.refine_neighbours = 4;      // unused without refinement
  const auto rz = Run(z, p).value();
  CHECK(rz.r1p_inlier == r0.r1p_inlier);
  CHECK(rz.inlier == r0.inlier);
  CHECK(rz.p == r0.p);
  // A window covering every match is the global rule (n_min unchanged).
  EmdqOptions all = o;
  all.r1p_support_radius_px = 1e6;
  const auto ra = Run(all, p).value();
  CHECK(ra.r1p_inlier == r0.r1p_inlier);
  CHECK(ra.inlier == r0.inlier);

  auto bad = [](auto set, const char* field) {
    EmdqOptions b;
    set(b);
    auto e = Emdq::Create(test::CpuContext(), b);
    REQUIRE(!e.ok());
    CHECK(e.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(e.status().message(), Catch::Contains(field));
  };
  bad([](EmdqOptions& b) { b.r1p_distance_tolerance = -0.1; }, "r1p_distance_tolerance");
  bad([](EmdqOptions& b) { b.r1p_distance_tolerance = std::numeric_limits<double>::infinity(); },
      "r1p_distance_tolerance");
  bad([](EmdqOptions& b) { b.r1p_support_radius_px = -1; }, "r1p_support_radius_px");
  bad([](EmdqOptions& b) { b.r1p_support_radius_rel_3d = std::numeric_limits<double>::quiet_NaN(); },
      "r1p_support_radius_rel_3d");
  bad([](EmdqOptions& b) { b.r1p_min_local_inliers = 1; }, "r1p_min_local_inliers");
  bad([](EmdqOptions& b) { b.refine_iterations = -1; }, "refine_iterations");
  bad([](EmdqOptions& b) { b.refine_neighbours = -2; }, "refine_neighbours");
  bad([](EmdqOptions& b) { b.refine_ridge = -1e-3; }, "refine_ridge");
  bad([](EmdqOptions& b) { b.refine_confidence = 1.0; }, "refine_confidence");
  bad([](EmdqOptions& b) { b.refine_confidence = -0.5; }, "refine_confidence");
  REQUIRE(EmdqOptions::LocalAffine().Validate().ok());
}

TEST_CASE("emdq refinement never crashes or returns NaN on small, duplicated and degenerate inputs", "[emdq]") {
  EmdqOptions o = EmdqOptions::LocalAffine();
  auto e = Emdq::Create(test::CpuContext(), o).value();
  std::mt19937_64 rng(5);
  std::uniform_real_distribution<double> u(0, 100);
  int successes = 0;
  for (int c = 0; c < 40; ++c) {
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
    ++successes;
    for (int i = 0; i < n; ++i) {
      REQUIRE(std::isfinite(r->refined_p[i]));
      REQUIRE(std::isfinite(r->refined_error2[i]));
      REQUIRE(std::isfinite(r->refined_leverage[i]));
    }
    REQUIRE(r->num_inliers >= o.min_inliers);
  }
  WARN("LocalAffine on random small inputs: " << successes << " of 40 runs succeeded");
}

namespace {

// magsac_annotated_pairs: "<name>_pts.txt" with "xA yA 1 xB yB 1 label" per line and the GT model
// "<name>_model.txt" (3 x 3, row-major); gt_inlier(model, x1, x2) labels each match.
std::optional<Pair> ReadMagsacPair(
    const std::string& dir, const std::string& name,
    const std::function<bool(const Eigen::Matrix3d&, const Eigen::Vector2d&, const Eigen::Vector2d&)>& gt_inlier) {
  std::ifstream f(dir + "/" + name + "_pts.txt"), fm(dir + "/" + name + "_model.txt");
  if (!f || !fm) return std::nullopt;
  Eigen::Matrix3d M;
  for (int i = 0; i < 9; ++i) fm >> M(i / 3, i % 3);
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
    p.gt.push_back(gt_inlier(M, p.x1.back(), p.x2.back()));
  }
  return p;
}

// Homography pairs: x_A ~ H x_B; GT inlier: transfer error < 3 px.
std::optional<Pair> ReadMagsacHomography(const std::string& dir, const std::string& name) {
  return ReadMagsacPair(dir, name, [](const Eigen::Matrix3d& H, const Eigen::Vector2d& a, const Eigen::Vector2d& b) {
    return (Apply(H, b) - a).norm() < 3.0;
  });
}

// Fundamental pairs: x_A^T F x_B = 0; GT inlier: Sampson distance < 2 px.
std::optional<Pair> ReadMagsacFundamental(const std::string& dir, const std::string& name) {
  return ReadMagsacPair(dir, name, [](const Eigen::Matrix3d& F, const Eigen::Vector2d& xa, const Eigen::Vector2d& xb) {
    const Eigen::Vector3d a = xa.homogeneous(), b = xb.homogeneous();
    const Eigen::Vector3d Fb = F * b, Fta = F.transpose() * a;
    const double e = a.dot(Fb);
    const double den = Fb.head<2>().squaredNorm() + Fta.head<2>().squaredNorm();
    return den > 0 && std::abs(e) / std::sqrt(den) < 2.0;
  });
}

}  // namespace

TEST_CASE("emdq on the MAGSAC homography pairs: LocalAffine rescues adam and beats the default on boat",
          "[emdq][data]") {
  auto dir = test::DataPath("magsac_annotated_pairs/homography", "EMDQ MAGSAC homography pairs");
  if (!dir) return;
  for (const std::string name : {"adam", "city", "boat"}) {
    auto p = ReadMagsacHomography(*dir, name);
    REQUIRE(p);
    REQUIRE(p->x1.size() >= 20);
    auto r0 = Run(EmdqOptions{}, *p);
    auto rl = Run(EmdqOptions::LocalAffine(), *p);
    const double f0 = r0.ok() ? Score(p->gt, r0->inlier).f1 : 0.0;
    INFO(name << ": default " << (r0.ok() ? "ok" : r0.status().ToString()) << " F1 " << f0);
    REQUIRE(rl.ok());
    const double fl = Score(p->gt, rl->inlier).f1;
    INFO("LocalAffine F1 " << fl);
    if (name == "adam") {
      CHECK(!r0.ok());  // the authors' R1P finds no consensus (docs/emdq.md)
      CHECK(fl >= 0.95);
    } else if (name == "boat") {
      CHECK(fl > f0 + 0.03);  // measured 0.857 vs 0.811
    } else {
      CHECK(fl >= f0 - 0.01);  // city: 0.980 either way (one inlier more or less)
    }
  }
}


TEST_CASE("emdq on the MAGSAC fundamental pair kampa: LocalAffine beats the default", "[emdq][data]") {
  auto dir = test::DataPath("magsac_annotated_pairs/fundamental", "EMDQ MAGSAC fundamental pair");
  if (!dir) return;
  auto pair = ReadMagsacFundamental(*dir, "kampa");
  REQUIRE(pair);
  const Pair& p = *pair;
  REQUIRE(p.x1.size() >= 50);
  auto r0 = Run(EmdqOptions{}, p);
  auto rl = Run(EmdqOptions::LocalAffine(), p);
  REQUIRE(r0.ok());
  REQUIRE(rl.ok());
  const double f0 = Score(p.gt, r0->inlier).f1, fl = Score(p.gt, rl->inlier).f1;
  INFO("kampa F1: default " << f0 << ", LocalAffine " << fl);
  CHECK(fl > f0 + 0.03);  // measured 0.947 vs 0.898 (MAGSAC 0.987)
}
