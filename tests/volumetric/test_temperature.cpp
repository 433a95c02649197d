// Temperature model: liquidus formulas on known compositions, pouring temperature, linear
// tetrahedral shape functions (exact for linear fields), the Kuhn split (conforming), bad inputs.
#include <catch2/catch.hpp>

#include <Eigen/Dense>
#include <random>

#include "nrslam/volumetric/temperature.hpp"

using namespace nrslam;
using Catch::Detail::Approx;

TEST_CASE("temperature: default alloy is the seed's (Sn read as Si)", "[volumetric][temperature]") {
  AlloyComposition a;
  CHECK(a.c == 3.6);
  CHECK(a.cu == 0.1);
  CHECK(a.mg == 0.036);
  CHECK(a.mn == 0.15);
  CHECK(a.mo == 0.007);
  CHECK(a.ni == 0.029);
  CHECK(a.p == 0.016);
  CHECK(a.s == 0.02);
  CHECK(a.si == 2.65);
  CHECK(a.Validate().ok());
  CHECK(a.Get("SI").value() == 2.65);
  CHECK(a.Get("Sn").status().code() == StatusCode::kNotFound);
}

TEST_CASE("temperature: steel liquidus 1538 - sum a_i w_i with the cited table", "[volumetric][temperature]") {
  AlloyComposition pure{};
  pure = AlloyComposition{0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0};
  auto l = SteelLiquidus(pure).value();
  CHECK(l.celsius == Approx(1538.0));
  CHECK(l.within_validity);
  // A plain carbon steel: 0.2 C, 0.3 Si, 1.0 Mn, 0.02 P, 0.01 S.
  AlloyComposition st = pure;
  st.c = 0.2;
  st.si = 0.3;
  st.mn = 1.0;
  st.p = 0.02;
  st.s = 0.01;
  l = SteelLiquidus(st).value();
  CHECK(l.celsius == Approx(1538.0 - 78 * 0.2 - 7.6 * 0.3 - 4.9 * 1.0 - 34.4 * 0.02 - 38 * 0.01));
  CHECK(l.within_validity);
  // Won & Thomas's own intercept.
  SteelLiquidusOptions wt;
  wt.base_c = 1536;
  CHECK(SteelLiquidus(st, wt)->celsius == Approx(l.celsius - 2));
  // The seed's alloy is far outside the steel formula's range; it is computed and flagged.
  l = SteelLiquidus(AlloyComposition{}).value();
  CHECK_FALSE(l.within_validity);
  CHECK(l.note.find("C = 3.6") != std::string::npos);
  double expect = 1538;
  for (const auto& row : SteelLiquidusCoefficients()) expect -= row.a * AlloyComposition{}.Get(row.element).value();
  CHECK(l.celsius == Approx(expect));
  CHECK(SteelLiquidusCoefficients().size() == 11);
}

TEST_CASE("temperature: carbon-equivalent liquidus and pouring temperature of the seed's iron",
          "[volumetric][temperature]") {
  const AlloyComposition a;
  CHECK(LiquidusCarbonEquivalent(a) == Approx(3.6 + 0.25 * 2.65 + 0.5 * 0.016));
  auto l = CastIronLiquidus(a).value();
  CHECK(l.celsius == Approx(1569 - 97.3 * 4.2705));
  CHECK(l.within_validity);  // CE_L 4.27 < 4.3: hypoeutectic by the liquidus carbon equivalent
  auto p = ComputePouringTemperature().value();
  CHECK(p.model_used == LiquidusModel::kCastIron);
  CHECK(p.superheat_k == 250);
  CHECK(p.pouring_c == Approx(l.celsius + 250));
  CHECK(DefaultPouringTemperatureC() == Approx(p.pouring_c));
  PouringOptions o;
  o.model = LiquidusModel::kSteel;
  o.superheat_k = 100;
  p = ComputePouringTemperature(o).value();
  CHECK(p.model_used == LiquidusModel::kSteel);
  CHECK_FALSE(p.within_validity);
  CHECK(p.pouring_c == Approx(SteelLiquidus(a)->celsius + 100));
  // Hypereutectic iron is flagged.
  AlloyComposition h = a;
  h.c = 4.2;
  CHECK_FALSE(CastIronLiquidus(h)->within_validity);
}

TEST_CASE("temperature: bad compositions and options are typed errors", "[volumetric][temperature]") {
  AlloyComposition a;
  a.mn = -0.1;
  auto s = a.Validate();
  CHECK(s.code() == StatusCode::kInvalidArgument);
  CHECK(s.message().find("AlloyComposition.mn") != std::string::npos);
  a = AlloyComposition{};
  a.c = std::nan("");
  CHECK(SteelLiquidus(a).status().code() == StatusCode::kInvalidArgument);
  CHECK(CastIronLiquidus(a).status().code() == StatusCode::kInvalidArgument);
  a = AlloyComposition{};
  a.ni = 60;
  CHECK(a.Validate().message().find("iron-base") != std::string::npos);
  PouringOptions o;
  o.superheat_k = -5;
  CHECK(ComputePouringTemperature(o).status().message().find("superheat_k") != std::string::npos);
}

TEST_CASE("temperature: tetrahedral shape functions are barycentric and exact for linear fields",
          "[volumetric][temperature]") {
  std::mt19937 rng(7);
  std::uniform_real_distribution<double> u(-1, 1);
  for (int trial = 0; trial < 50; ++trial) {
    Eigen::Vector3d v[4];
    for (auto& p : v) p = Eigen::Vector3d(u(rng), u(rng), u(rng));
    const Eigen::Vector4d coef(u(rng) * 100, u(rng) * 10, u(rng) * 10, u(rng) * 10);
    auto field = [&](const Eigen::Vector3d& x) { return coef[0] + coef.tail<3>().dot(x); };
    for (int k = 0; k < 4; ++k) {
      auto n = TetrahedronShapeFunctions(v[0], v[1], v[2], v[3], v[k]).value();
      for (int j = 0; j < 4; ++j) CHECK(n[j] == Approx(j == k ? 1.0 : 0.0).margin(1e-9));
    }
    const Eigen::Vector3d x(u(rng), u(rng), u(rng));
    auto n = TetrahedronShapeFunctions(v[0], v[1], v[2], v[3], x).value();
    CHECK(n.sum() == Approx(1.0));
    double t = 0;
    for (int k = 0; k < 4; ++k) t += n[k] * field(v[k]);
    CHECK(t == Approx(field(x)).margin(1e-8));
  }
  const Eigen::Vector3d z = Eigen::Vector3d::Zero();
  auto deg = TetrahedronShapeFunctions(z, Eigen::Vector3d::UnitX(), Eigen::Vector3d::UnitY(),
                                       Eigen::Vector3d(1, 1, 0), Eigen::Vector3d(0.2, 0.2, 0));
  CHECK(deg.status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("temperature: the Kuhn split covers the cube, is exact for linear fields and conforming",
          "[volumetric][temperature]") {
  const auto& tets = KuhnTetrahedra();
  for (int t = 0; t < 6; ++t) {
    CHECK(tets[t][0] == 0);
    CHECK(tets[t][3] == 7);
    // Each tetrahedron has volume 1/6.
    Eigen::Vector3d p[4];
    for (int k = 0; k < 4; ++k) p[k] = Eigen::Vector3d(tets[t][k] & 1, (tets[t][k] >> 1) & 1, (tets[t][k] >> 2) & 1);
    Eigen::Matrix3d m;
    m << p[1] - p[0], p[2] - p[0], p[3] - p[0];
    CHECK(std::abs(m.determinant()) == Approx(1.0));
  }
  std::mt19937 rng(3);
  std::uniform_real_distribution<double> u01(0, 1), u(-1, 1);
  for (int trial = 0; trial < 200; ++trial) {
    const Eigen::Vector4d coef(u(rng) * 1000, u(rng) * 100, u(rng) * 100, u(rng) * 100);
    double corners[8];
    for (int c = 0; c < 8; ++c) corners[c] = coef[0] + coef[1] * (c & 1) + coef[2] * ((c >> 1) & 1) + coef[3] * ((c >> 2) & 1);
    const Eigen::Vector3d x(u01(rng), u01(rng), u01(rng));
    CHECK(InterpolateKuhn(corners, x) == Approx(coef[0] + coef.tail<3>().dot(x)).margin(1e-9));
    // The containing tetrahedron gives non-negative shape functions.
    const int t = KuhnTetrahedronOf(x);
    Eigen::Vector3d p[4];
    for (int k = 0; k < 4; ++k) p[k] = Eigen::Vector3d(tets[t][k] & 1, (tets[t][k] >> 1) & 1, (tets[t][k] >> 2) & 1);
    auto n = TetrahedronShapeFunctions(p[0], p[1], p[2], p[3], x).value();
    CHECK(n.minCoeff() >= -1e-12);
  }
  // Conforming: two cubes sharing the face x = 1 / x = 0 agree on it for any (non-linear) corner data.
  for (int trial = 0; trial < 100; ++trial) {
    double a[8], b[8];
    for (double& v : a) v = u(rng);
    for (int c = 0; c < 8; ++c) b[c] = (c & 1) ? u(rng) : a[c | 1];  // b's x = 0 face = a's x = 1 face
    const double y = u01(rng), z = u01(rng);
    CHECK(InterpolateKuhn(a, Eigen::Vector3d(1, y, z)) == Approx(InterpolateKuhn(b, Eigen::Vector3d(0, y, z))).margin(1e-12));
  }
  // Each corner value is reproduced at its corner.
  double d[8] = {1, 2, 3, 4, 5, 6, 7, 8};
  for (int c = 0; c < 8; ++c)
    CHECK(InterpolateKuhn(d, Eigen::Vector3d(c & 1, (c >> 1) & 1, (c >> 2) & 1)) == Approx(d[c]));
}
