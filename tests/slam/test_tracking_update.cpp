#include <catch2/catch.hpp>

#include <Eigen/Geometry>
#include <random>

#include "slam/rigid_fit.hpp"
#include "slam/tracking_update.hpp"

using namespace nrslam;

// The eq. 4 case (PIPELINES.md step 4): a camera rotating fast about the scene while the surface
// deforms. Fed the exact moved nodes each frame, the update must keep every node's predicted
// camera-frame position exact frame after frame; the seed's R_t^T drifts by (R_rel - I) dx per frame.
TEST_CASE("Tracking update keeps displacements exact under camera rotation (corrected eq. 4)", "[slam][tracking]") {
  std::mt19937 rng(5);
  std::uniform_real_distribution<double> u(-0.03, 0.03);
  const int n = 60;
  std::vector<Eigen::Vector3d> x0(n);
  for (auto& x : x0) x = Eigen::Vector3d(u(rng), u(rng), 0.06 + 0.2 * u(rng));
  auto truth_disp = [&](const Eigen::Vector3d& x, int f) {  // smooth, growing deformation (metres)
    const double a = 0.0008 * f;
    return Eigen::Vector3d(0.3 * a * std::sin(x.y() / 0.02), 0.2 * a, a * std::cos(x.x() / 0.015));
  };
  auto truth_pose = [&](int f) {  // world -> camera: 4 degrees per frame about a tilted axis
    slam::WorldToCamera p;
    p.R = Eigen::AngleAxisd(0.07 * f, Eigen::Vector3d(0.2, 1, 0.1).normalized()).toRotationMatrix();
    p.t = Eigen::Vector3d(0.002 * f, -0.001 * f, 0.0005 * f);
    return p;
  };
  auto seen = [&](const slam::WorldToCamera& p, int i, const Eigen::Vector3d& d) { return Eigen::Vector3d(p.R * (x0[i] + d) + p.t); };

  slam::WorldToCamera est;  // frame 0: identity, zero displacements
  std::vector<Eigen::Vector3d> d(n, Eigen::Vector3d::Zero()), d_seed(n, Eigen::Vector3d::Zero());
  double seed_error = 0;
  for (int f = 1; f <= 20; ++f) {
    std::vector<Eigen::Vector3d> a(n), b(n);
    const slam::WorldToCamera gt = truth_pose(f);
    for (int i = 0; i < n; ++i) {
      a[i] = seen(est, i, d[i]);                   // x^c_{i,t} from the current state
      b[i] = seen(gt, i, truth_disp(x0[i], f));    // the field's exact x^c_{i,t+1}
    }
    auto fit = slam::FitRigid(a, b);
    REQUIRE(fit.ok());
    const slam::WorldToCamera next = slam::UpdatePose(est, fit->R, fit->t);
    for (int i = 0; i < n; ++i) {
      const Eigen::Vector3d xs = seen(est, i, d_seed[i]);
      d[i] = slam::UpdateDisplacement(d[i], a[i], b[i], fit->R, fit->t, next);
      // The seed's eq. 4 (R_t^T) on its own state, for comparison.
      d_seed[i] = d_seed[i] + est.R.transpose() * (b[i] - (fit->R * xs + fit->t));
    }
    est = next;
    for (int i = 0; i < n; ++i) {
      CHECK((seen(est, i, d[i]) - b[i]).norm() < 1e-9);  // exact
      seed_error = std::max(seed_error, (seen(est, i, d_seed[i]) - b[i]).norm());
    }
  }
  // The seed's version is measurably wrong in this case (it drifts by (R_rel - I) dx per frame).
  CHECK(seed_error > 1e-5);
}
