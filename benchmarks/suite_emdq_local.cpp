// nrslam_bench --suite emdq_local: EMDQ defaults vs EmdqOptions::LocalAffine() (distance-relative R1P
// tolerance + local affine refinement of the decision); --suite emdq_rigid: LocalAffine() vs Rigid()
// (local projective refinement over a wider bandwidth; docs/emdq.md "Rigid preset"); --suite
// emdq_consensus: Rigid() vs Rigid() + the local consensus (docs/emdq.md "Local consensus"). All on the same
// synthetic sets, one CPU thread, N = 500 and 1500, 2D and 3D, 50 % and 85 % outliers; the two
// variants alternate per case.
#include "bench.hpp"
#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

struct Variant {
  const char* prefix;  // of the case names
  EmdqOptions options;
};

void RunVariants(const SuiteEnv& env, Reporter& reporter, const char* suite, const Variant (&variants)[2]) {
  const Context ctx = Context::Cpu(1);
  const std::vector<int> sizes = env.quick ? std::vector<int>{500} : std::vector<int>{500, 1500};
  for (int dims : {2, 3}) {
    for (double ratio : {0.5, 0.85}) {
      for (int n : sizes) {
        SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
        so.num_matches = n;
        so.outlier_ratio = ratio;
        const SyntheticMatches m = MakeSyntheticMatches(so, dims);
        std::vector<Eigen::Vector2d> a, b;
        for (std::size_t i = 0; i < m.x1.size(); ++i) {
          a.push_back(m.x1[i].head<2>());
          b.push_back(m.x2[i].head<2>());
        }
        for (const Variant& variant : variants) {
          EmdqOptions o = variant.options;
          o.image_width = 800;
          o.image_height = 600;
          auto e = Check(Emdq::Create(ctx, o), "Emdq::Create");
          EmdqResult last;
          auto run = [&] {
            last = Check(dims == 3 ? e.Compute3D(m.x1, m.x2) : e.Compute2D(a, b), "Emdq::Compute");
          };
          Record r;
          r.suite = suite;
          r.case_name = std::string(variant.prefix) + (dims == 3 ? "3d" : "2d") + "_n" +
                        std::to_string(n) + "_out" + std::to_string(static_cast<int>(ratio * 100));
          r.backend = "cpu";
          r.device = ctx.device_name();
          r.items = n;
          r.samples_ms = TimeRepeated(ctx, 1, env.quick ? 3 : 15, run);
          int tp = 0, fp = 0, fn = 0;
          for (int i = 0; i < n; ++i) {
            tp += last.inlier[i] && m.inlier[i];
            fp += last.inlier[i] && !m.inlier[i];
            fn += !last.inlier[i] && m.inlier[i];
          }
          r.Metric("outlier_ratio", ratio);
          r.Metric("precision", tp + fp ? double(tp) / (tp + fp) : 0.0);
          r.Metric("recall", tp + fn ? double(tp) / (tp + fn) : 0.0);
          r.Metric("refine_iterations", double(last.refine_iterations));
          reporter.Add(std::move(r));
        }
      }
    }
  }
}

void RunLocal(const SuiteEnv& env, Reporter& reporter) {
  RunVariants(env, reporter, "emdq_local", {{"default_", EmdqOptions{}}, {"local_affine_", EmdqOptions::LocalAffine()}});
}

void RunRigid(const SuiteEnv& env, Reporter& reporter) {
  RunVariants(env, reporter, "emdq_rigid",
              {{"local_affine_", EmdqOptions::LocalAffine()}, {"rigid_", EmdqOptions::Rigid()}});
}

void RunConsensus(const SuiteEnv& env, Reporter& reporter) {
  // Rigid() and Rigid() with the local consensus of the refinement (the setting measured in
  // docs/emdq.md "Local consensus": 128 samples, quantile 1/3, confidence 0.99).
  EmdqOptions c = EmdqOptions::Rigid();
  c.refine_consensus_samples = 128;
  c.refine_consensus_quantile = 1.0 / 3;
  c.refine_consensus_confidence = 0.99;
  RunVariants(env, reporter, "emdq_consensus", {{"rigid_", EmdqOptions::Rigid()}, {"rigid_consensus_", c}});
}

}  // namespace

NRSLAM_BENCH_SUITE("emdq_local", "EMDQ defaults vs LocalAffine (R1P tolerance + affine decision), 1 thread", RunLocal);
NRSLAM_BENCH_SUITE("emdq_rigid", "EMDQ LocalAffine vs Rigid (local projective decision), 1 thread", RunRigid);
NRSLAM_BENCH_SUITE("emdq_consensus", "EMDQ Rigid vs Rigid + local consensus of the refinement, 1 thread", RunConsensus);
