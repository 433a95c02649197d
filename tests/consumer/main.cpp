// Links nrslam::nrslam from an installed package and makes real calls: a CPU context, a
// deformation graph on a small point sheet, and a warp that must move the points.
#include <nrslam/nrslam.hpp>

#include <cstdio>

int main() {
  std::printf("%s\n", nrslam::BuildSummary().c_str());
  const nrslam::Context ctx = nrslam::Context::Cpu(2);
  std::vector<Eigen::Vector3f> pts;
  for (int i = 0; i < 40; ++i)
    for (int j = 0; j < 30; ++j) pts.emplace_back(0.001f * i, 0.001f * j, 0.08f);
  auto graph = nrslam::DeformationGraph::Build(ctx, pts);
  if (!graph.ok()) {
    std::fprintf(stderr, "%s\n", graph.status().ToString().c_str());
    return 1;
  }
  auto skin = graph->ComputeSkinning(pts).value();
  auto cloud = nrslam::UploadPoints(ctx, pts).value();
  auto disp = nrslam::UploadPoints(ctx, std::vector<Eigen::Vector3f>(graph->num_nodes(), Eigen::Vector3f(0, 0, 0.001f))).value();
  nrslam::Buffer<nrslam::Float3> out;
  if (!nrslam::WarpPoints(skin, cloud, disp, out).ok()) return 1;
  const auto moved = nrslam::DownloadPoints(out).value();
  std::printf("%d nodes; point 0 moved from z = %.4f to z = %.4f\n", graph->num_nodes(), pts[0].z(), moved[0].z());
  return std::abs(moved[0].z() - 0.081f) < 1e-6f ? 0 : 1;
}
