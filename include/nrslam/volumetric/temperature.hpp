// nrslam: the temperature model of the volumetric casting pipeline (seed 001, PIPELINES.md
// "Pipeline 2" step 8).
//
// * Liquidus from composition, the seed's form T_y = 1538 - sum_i a_i w_i (deg C, w_i in wt %;
//   1538 deg C = melting point of pure iron). The a_i are the steel liquidus coefficients of
//   Won & Thomas (2001), see SteelLiquidusCoefficients(). That is a *steel* formula: its data are
//   carbon and low-alloy steels, and this library treats it as valid only for C <= 1 wt % (and each
//   other element inside the bound listed in the table). The seed's alloy (3.6 % C) is far outside.
// * A carbon-equivalent liquidus for cast iron (Heine 1986): CE_L = C + 0.25 Si + 0.5 P and the
//   austenite liquidus T_L = 1569 - 97.3 CE_L, valid for hypoeutectic irons (CE_L < 4.3).
// * Pouring temperature = liquidus + superheat; the default superheat is 250 K (the seed gives
//   none; ductile iron is typically poured at 1350-1450 deg C, i.e. 200-300 K above a ~1150 deg C
//   liquidus).
// * Linear tetrahedral shape functions on voxels: each cube of 8 grid values is split into Kuhn's
//   6 tetrahedra (all sharing the main diagonal from corner (0,0,0) to (1,1,1); the split is
//   conforming across neighbouring cubes), and a point inside tetrahedron (i, j, k, l) gets
//   T = N_i T_i + N_j T_j + N_k T_k + N_l T_l with N = (a + b x + c y + d z) / (6 V) = barycentric
//   coordinates. Exact for fields linear in space; continuous across cells.
//
// The seed's alloy: 3.6 C, 0.1 Cu, 0.036 Mg, 0.15 Mn, 0.007 Mo, 0.029 Ni, 0.016 P, 0.02 S and
// 2.65 "Sn" (wt %). 2.65 % tin in an iron is implausible, and 0.036 % Mg marks a ductile
// (spheroidal-graphite) iron, whose silicon content is typically 2.2-2.8 %: the "Sn" is almost surely
// Si, and AlloyComposition stores it as si.
#pragma once

#include <Eigen/Core>
#include <span>
#include <string>
#include <string_view>

#include "nrslam/core/status.hpp"
#include "nrslam/export.hpp"

namespace nrslam {

// Weight percentages of the alloying elements (iron is the balance). Defaults: the seed's alloy.
struct NRSLAM_EXPORT AlloyComposition {
  double c = 3.6;
  double si = 2.65;  // the seed writes "Sn"; see the header comment
  double mn = 0.15;
  double p = 0.016;
  double s = 0.02;
  double cu = 0.1;
  double ni = 0.029;
  double cr = 0.0;
  double mo = 0.007;
  double mg = 0.036;
  double al = 0.0;

  // Every entry finite and >= 0; the sum < 50 (an iron-base alloy).
  Status Validate() const;
  // Weight % of an element by symbol ("C", "Si", ... case-insensitive); kNotFound for others.
  Expected<double> Get(std::string_view symbol) const;
};

// One row of the steel liquidus table: T_y = base - sum a * w.
struct LiquidusCoefficient {
  const char* element;    // symbol, e.g. "C"
  double a;               // deg C per wt %
  double max_wt_percent;  // the formula is treated as valid up to this content
};

// The coefficients of Won, Y.-M. and Thomas, B.G., "Simple model of microsegregation during
// solidification of steels", Metall. Mater. Trans. A 32 (2001) 1755-1767, their liquidus
// T_liq = 1536 - (78 C + 7.6 Si + 4.9 Mn + 34.4 P + 38 S + 4.7 Cu + 3.1 Ni + 1.3 Cr + 3.6 Al).
// Mo and Mg are not in that fit; they are listed with a = 0. The seed's base of 1538 deg C is
// used instead of the fit's intercept 1536 (SteelLiquidusOptions::base_c).
NRSLAM_EXPORT std::span<const LiquidusCoefficient> SteelLiquidusCoefficients();

struct LiquidusResult {
  double celsius = 0;
  bool within_validity = false;  // false: outside the range the formula is valid for
  std::string note;              // which bound was exceeded, or the formula used
};

struct NRSLAM_EXPORT SteelLiquidusOptions {
  double base_c = 1538.0;  // melting point of pure iron, deg C (the seed); Won & Thomas fit 1536
  Status Validate() const;
};

// T_y = base - sum a_i w_i over SteelLiquidusCoefficients(). Always computed; within_validity
// tells whether the composition is inside the table's bounds (C <= 1 wt % etc.).
NRSLAM_EXPORT Expected<LiquidusResult> SteelLiquidus(const AlloyComposition& alloy,
                                                     const SteelLiquidusOptions& options = {});

// Cast iron: liquidus carbon equivalent CE_L = C + 0.25 Si + 0.5 P and the austenite liquidus
// T_L = 1569 - 97.3 CE_L (deg C), after Heine, R.W., "The Fe-C-Si solidification diagram for cast
// irons", AFS Transactions 94 (1986) 391-402. Valid for hypoeutectic irons, CE_L < 4.3 and
// C >= 2 wt %; within_validity is false outside.
NRSLAM_EXPORT double LiquidusCarbonEquivalent(const AlloyComposition& alloy);
NRSLAM_EXPORT Expected<LiquidusResult> CastIronLiquidus(const AlloyComposition& alloy);

enum class LiquidusModel {
  kAuto,      // kCastIron when C >= 2 wt %, else kSteel
  kSteel,     // the seed's formula with the Won & Thomas table
  kCastIron,  // the carbon-equivalent liquidus
};
NRSLAM_EXPORT std::string_view ToString(LiquidusModel m);

struct NRSLAM_EXPORT PouringOptions {
  AlloyComposition alloy;          // default: the seed's alloy
  LiquidusModel model = LiquidusModel::kAuto;
  double superheat_k = 250.0;      // T_g, kelvin above the liquidus; >= 0, <= 800
  SteelLiquidusOptions steel;
  Status Validate() const;
};

struct PouringTemperature {
  double liquidus_c = 0;
  double superheat_k = 0;
  double pouring_c = 0;  // liquidus + superheat
  LiquidusModel model_used = LiquidusModel::kSteel;
  bool within_validity = false;
  std::string note;
};

// Pouring temperature T = T_y + T_g.
NRSLAM_EXPORT Expected<PouringTemperature> ComputePouringTemperature(const PouringOptions& options = {});
// ComputePouringTemperature({}).pouring_c for the default alloy and superheat (deg C).
NRSLAM_EXPORT double DefaultPouringTemperatureC();

// ---- linear tetrahedral interpolation ---------------------------------------------------------

// The Kuhn split of the unit cube: tetrahedron t (0..5) has corners kKuhnTetCorners[t][0..3],
// corner index = x + 2 y + 4 z (x, y, z in {0, 1}); all contain corners 0 and 7.
NRSLAM_EXPORT const int (&KuhnTetrahedra())[6][4];

// Which Kuhn tetrahedron contains local coordinates u in [0,1]^3 (ties resolved consistently).
NRSLAM_EXPORT int KuhnTetrahedronOf(const Eigen::Vector3d& u);

// Shape functions N = (a + b x + c y + d z) / (6 V) of a tetrahedron at point x: the barycentric
// coordinates (sum 1; all >= 0 inside). A degenerate tetrahedron (|V| < 1e-30) is kInvalidArgument.
NRSLAM_EXPORT Expected<Eigen::Vector4d> TetrahedronShapeFunctions(const Eigen::Vector3d& v0, const Eigen::Vector3d& v1,
                                                                  const Eigen::Vector3d& v2, const Eigen::Vector3d& v3,
                                                                  const Eigen::Vector3d& x);

// Interpolates the 8 corner values of a cube (index x + 2 y + 4 z) at local coordinates u in
// [0,1]^3 with the linear shape functions of the Kuhn tetrahedron containing u.
NRSLAM_EXPORT double InterpolateKuhn(const double (&corner_values)[8], const Eigen::Vector3d& u);

}  // namespace nrslam
