// nrslam_bench --suite emdq: EMDQ (R1P-RANSAC + EM + field at the matches) on synthetic match sets,
// N = 250, 500, 1500, 5000, 2D (800 x 600 px) and 3D (0.2 x 0.15 m sheet), 50 % outliers, on every
// backend (CUDA: R1P scoring and the EM loop on the device, the kNN graph on the host).
#include "bench.hpp"
#include "nrslam/emdq/emdq.hpp"
#include "nrslam/emdq/synthetic.hpp"

namespace {

using namespace nrslam;
using namespace nrslam::bench;

void Run(const SuiteEnv& env, Reporter& reporter) {
  std::vector<Context> contexts = env.contexts;
  contexts.push_back(Context::Cpu(1));  // the single-core figure of the targets
  const std::vector<int> sizes = env.quick ? std::vector<int>{250, 500, 1500} : std::vector<int>{250, 500, 1500, 5000};
  for (const Context& ctx : contexts) {
    EmdqOptions o;
    o.image_width = 800;
    o.image_height = 600;
    auto e = Check(Emdq::Create(ctx, o), "Emdq::Create");
    for (int dims : {2, 3}) {
      for (int n : sizes) {
        SyntheticMatchOptions so = dims == 3 ? SyntheticMatchOptions3D() : SyntheticMatchOptions();
        so.num_matches = n;
        so.outlier_ratio = 0.5;
        const SyntheticMatches m = MakeSyntheticMatches(so, dims);
        std::vector<Eigen::Vector2d> a, b;
        for (std::size_t i = 0; i < m.x1.size(); ++i) {
          a.push_back(m.x1[i].head<2>());
          b.push_back(m.x2[i].head<2>());
        }
        EmdqResult last;
        auto run = [&] {
          last = Check(dims == 3 ? e.Compute3D(m.x1, m.x2) : e.Compute2D(a, b), "Emdq::Compute");
        };
        const int repeats = env.quick ? 3 : (n >= 5000 ? 5 : 15);
        Record r;
        r.suite = "emdq";
        r.case_name = std::string(dims == 3 ? "3d" : "2d") + "_n" + std::to_string(n);
        r.backend = ctx.is_cuda() ? "cuda" : "cpu";  // CUDA: R1P scoring + EM on the device, kNN on the host
        r.device = ctx.device_name();
        r.items = n;
        r.samples_ms = TimeRepeated(ctx, 1, repeats, run);
        int tp = 0, fp = 0, fn = 0;
        for (int i = 0; i < n; ++i) {
          tp += last.inlier[i] && m.inlier[i];
          fp += last.inlier[i] && !m.inlier[i];
          fn += !last.inlier[i] && m.inlier[i];
        }
        r.Metric("outlier_ratio", 0.5);
        r.Metric("precision", tp + fp ? double(tp) / (tp + fp) : 0.0);
        r.Metric("recall", tp + fn ? double(tp) / (tp + fn) : 0.0);
        r.Metric("r1p_trials", double(last.r1p_trials));
        r.Metric("em_iterations", double(last.iterations));
        r.Metric("threads", double(ctx.num_threads()));
        reporter.Add(std::move(r));
      }
    }
  }
}

}  // namespace

NRSLAM_BENCH_SUITE("emdq", "EMDQ mismatch removal on synthetic matches, N = 250..5000, 2D and 3D", Run);
