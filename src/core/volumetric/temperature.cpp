// Temperature model of the casting pipeline: liquidus from composition, pouring temperature,
// linear tetrahedral (Kuhn) interpolation. Sources are cited in nrslam/volumetric/temperature.hpp.
#include "nrslam/volumetric/temperature.hpp"

#include <Eigen/Dense>
#include <algorithm>
#include <array>
#include <cctype>
#include <cmath>
#include <sstream>

#include "validate.hpp"

namespace nrslam {
namespace {

// Won & Thomas (2001) liquidus coefficients, deg C per wt %. The bounds are the validity this
// library assigns to the formula (carbon and low-alloy steels; PIPELINES.md: "valid only to about
// 1 % C"); they are not the source's data ranges.
constexpr std::array<LiquidusCoefficient, 11> kSteelTable = {{
    {"C", 78.0, 1.0},
    {"Si", 7.6, 3.0},
    {"Mn", 4.9, 2.0},
    {"P", 34.4, 0.1},
    {"S", 38.0, 0.1},
    {"Cu", 4.7, 1.0},
    {"Ni", 3.1, 5.0},
    {"Cr", 1.3, 5.0},
    {"Al", 3.6, 2.0},
    {"Mo", 0.0, 1.0},  // not in the Won & Thomas fit
    {"Mg", 0.0, 0.1},  // not in the Won & Thomas fit
}};

// Heine (1986): austenite liquidus of hypoeutectic cast iron.
constexpr double kHeineBase = 1569.0;
constexpr double kHeineSlope = 97.3;
constexpr double kHeineSi = 0.25;
constexpr double kHeineP = 0.5;
constexpr double kEutecticCe = 4.3;

constexpr int kKuhn[6][4] = {
    {0, 1, 3, 7}, {0, 1, 5, 7}, {0, 2, 3, 7}, {0, 2, 6, 7}, {0, 4, 5, 7}, {0, 4, 6, 7},
};

std::string Lower(std::string_view s) {
  std::string o(s);
  for (char& c : o) c = static_cast<char>(std::tolower(static_cast<unsigned char>(c)));
  return o;
}

}  // namespace

Status AlloyComposition::Validate() const {
  constexpr const char* kOwner = "AlloyComposition";
  const std::pair<const char*, double> fields[] = {{"c", c},   {"si", si}, {"mn", mn}, {"p", p},   {"s", s}, {"cu", cu},
                                                   {"ni", ni}, {"cr", cr}, {"mo", mo}, {"mg", mg}, {"al", al}};
  double sum = 0;
  for (const auto& [name, v] : fields) {
    if (!std::isfinite(v) || v < 0) {
      std::ostringstream os;
      os << kOwner << "." << name << " = " << v << ": must be finite and >= 0 (wt %)";
      return InvalidArgument(os.str());
    }
    sum += v;
  }
  if (sum >= 50.0)
    return InvalidArgument(std::string(kOwner) + ": alloying elements sum to " + std::to_string(sum) +
                           " wt %: must be < 50 (an iron-base alloy)");
  return Status::Ok();
}

Expected<double> AlloyComposition::Get(std::string_view symbol) const {
  const std::string s2 = Lower(symbol);
  if (s2 == "c") return c;
  if (s2 == "si") return si;
  if (s2 == "mn") return mn;
  if (s2 == "p") return p;
  if (s2 == "s") return s;
  if (s2 == "cu") return cu;
  if (s2 == "ni") return ni;
  if (s2 == "cr") return cr;
  if (s2 == "mo") return mo;
  if (s2 == "mg") return mg;
  if (s2 == "al") return al;
  return NotFound("AlloyComposition::Get: no element '" + std::string(symbol) + "'");
}

std::span<const LiquidusCoefficient> SteelLiquidusCoefficients() { return kSteelTable; }

Status SteelLiquidusOptions::Validate() const {
  constexpr const char* kOwner = "SteelLiquidusOptions";
  NRSLAM_OPTION_FINITE(kOwner, base_c);
  NRSLAM_OPTION_GT(kOwner, base_c, 1000);
  NRSLAM_OPTION_LT(kOwner, base_c, 1700);
  return Status::Ok();
}

Expected<LiquidusResult> SteelLiquidus(const AlloyComposition& alloy, const SteelLiquidusOptions& options) {
  NRSLAM_RETURN_IF_ERROR(alloy.Validate());
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  LiquidusResult r;
  r.celsius = options.base_c;
  r.within_validity = true;
  r.note = "steel liquidus (Won & Thomas 2001 coefficients, base " + std::to_string(options.base_c) + " C)";
  for (const auto& row : kSteelTable) {
    const double w = alloy.Get(row.element).value();
    r.celsius -= row.a * w;
    if (w > row.max_wt_percent) {
      if (r.within_validity) r.note += "; outside validity:";
      r.within_validity = false;
      std::ostringstream os;
      os << " " << row.element << " = " << w << " wt % > " << row.max_wt_percent;
      r.note += os.str();
    }
  }
  return r;
}

double LiquidusCarbonEquivalent(const AlloyComposition& alloy) {
  return alloy.c + kHeineSi * alloy.si + kHeineP * alloy.p;
}

Expected<LiquidusResult> CastIronLiquidus(const AlloyComposition& alloy) {
  NRSLAM_RETURN_IF_ERROR(alloy.Validate());
  LiquidusResult r;
  const double ce = LiquidusCarbonEquivalent(alloy);
  r.celsius = kHeineBase - kHeineSlope * ce;
  std::ostringstream os;
  os << "cast-iron austenite liquidus (Heine 1986), CE_L = " << ce;
  r.within_validity = ce < kEutecticCe && alloy.c >= 2.0;
  if (!r.within_validity) os << "; outside validity (needs C >= 2 wt % and CE_L < " << kEutecticCe << ")";
  r.note = os.str();
  return r;
}

std::string_view ToString(LiquidusModel m) {
  switch (m) {
    case LiquidusModel::kAuto: return "auto";
    case LiquidusModel::kSteel: return "steel";
    case LiquidusModel::kCastIron: return "cast_iron";
  }
  return "unknown";
}

Status PouringOptions::Validate() const {
  constexpr const char* kOwner = "PouringOptions";
  NRSLAM_RETURN_IF_ERROR(alloy.Validate());
  NRSLAM_OPTION_FINITE(kOwner, superheat_k);
  NRSLAM_OPTION_GE(kOwner, superheat_k, 0);
  NRSLAM_OPTION_LE(kOwner, superheat_k, 800);
  return steel.Validate();
}

Expected<PouringTemperature> ComputePouringTemperature(const PouringOptions& options) {
  NRSLAM_RETURN_IF_ERROR(options.Validate());
  LiquidusModel m = options.model;
  if (m == LiquidusModel::kAuto) m = options.alloy.c >= 2.0 ? LiquidusModel::kCastIron : LiquidusModel::kSteel;
  auto l = m == LiquidusModel::kSteel ? SteelLiquidus(options.alloy, options.steel) : CastIronLiquidus(options.alloy);
  if (!l.ok()) return l.status();
  PouringTemperature p;
  p.liquidus_c = l->celsius;
  p.superheat_k = options.superheat_k;
  p.pouring_c = l->celsius + options.superheat_k;
  p.model_used = m;
  p.within_validity = l->within_validity;
  p.note = l->note;
  return p;
}

double DefaultPouringTemperatureC() {
  static const double t = ComputePouringTemperature({}).value().pouring_c;
  return t;
}

const int (&KuhnTetrahedra())[6][4] { return kKuhn; }

int KuhnTetrahedronOf(const Eigen::Vector3d& u) {
  // Sort the axes by coordinate, descending; ties keep the lower axis first.
  int ax[3] = {0, 1, 2};
  std::stable_sort(ax, ax + 3, [&](int a, int b) { return u[a] > u[b]; });
  const int c1 = 1 << ax[0];
  const int c2 = c1 | (1 << ax[1]);
  for (int t = 0; t < 6; ++t)
    if (kKuhn[t][1] == c1 && kKuhn[t][2] == c2) return t;
  return 0;
}

Expected<Eigen::Vector4d> TetrahedronShapeFunctions(const Eigen::Vector3d& v0, const Eigen::Vector3d& v1,
                                                    const Eigen::Vector3d& v2, const Eigen::Vector3d& v3,
                                                    const Eigen::Vector3d& x) {
  // 6V = det [1 x y z] over the 4 vertices; N_i = (a_i + b_i x + c_i y + d_i z) / (6V) are the rows
  // of the inverse of that matrix (cofactors / determinant).
  Eigen::Matrix4d M;
  const Eigen::Vector3d* v[4] = {&v0, &v1, &v2, &v3};
  for (int i = 0; i < 4; ++i) M.col(i) << 1.0, (*v[i])[0], (*v[i])[1], (*v[i])[2];
  const double six_v = M.determinant();
  const double scale = std::max({(v1 - v0).norm(), (v2 - v0).norm(), (v3 - v0).norm()});
  if (!std::isfinite(six_v) || std::abs(six_v) <= 1e-12 * scale * scale * scale || scale == 0)
    return InvalidArgument("TetrahedronShapeFunctions: degenerate tetrahedron (6V = " + std::to_string(six_v) + ")");
  const Eigen::Vector4d rhs(1.0, x[0], x[1], x[2]);
  return Eigen::Vector4d(M.partialPivLu().solve(rhs));
}

double InterpolateKuhn(const double (&corner_values)[8], const Eigen::Vector3d& u) {
  const int t = KuhnTetrahedronOf(u);
  Eigen::Vector3d p[4];
  for (int k = 0; k < 4; ++k) {
    const int c = kKuhn[t][k];
    p[k] = Eigen::Vector3d(c & 1, (c >> 1) & 1, (c >> 2) & 1);
  }
  const Eigen::Vector4d n = TetrahedronShapeFunctions(p[0], p[1], p[2], p[3], u).value();
  double v = 0;
  for (int k = 0; k < 4; ++k) v += n[k] * corner_values[kKuhn[t][k]];
  return v;
}

}  // namespace nrslam
