#include <catch2/catch.hpp>
#include <filesystem>
#include <fstream>
#include <random>

#include "io/io_test_util.hpp"
#include "nrslam/io/ply.hpp"

using namespace nrslam;

namespace {

PointCloud MakeCloud(std::size_t n, bool normals, bool colors, bool scalars) {
  std::mt19937 rng(7);
  std::uniform_real_distribution<float> u(-1.f, 1.f);
  PointCloud c;
  for (std::size_t i = 0; i < n; ++i) {
    c.positions.emplace_back(u(rng) * 0.05f, u(rng) * 0.03f, 0.08f + u(rng) * 1e-3f);
    if (normals) c.normals.push_back(Eigen::Vector3f(u(rng), u(rng), 1.f).normalized());
    if (colors)
      c.colors.push_back(Rgb8{static_cast<std::uint8_t>(i % 256), static_cast<std::uint8_t>((i * 7) % 256),
                              static_cast<std::uint8_t>((i * 13) % 256)});
  }
  if (scalars) {
    auto& t = c.scalars["temperature"];
    auto& w = c.scalars["weight"];
    for (std::size_t i = 0; i < n; ++i) {
      t.push_back(1400.f + u(rng) * 100.f);
      w.push_back(static_cast<float>(i) * 0.125f);
    }
  }
  return c;
}

void RequireSame(const PointCloud& a, const PointCloud& b) {
  REQUIRE(a.size() == b.size());
  REQUIRE(a.has_normals() == b.has_normals());
  REQUIRE(a.has_colors() == b.has_colors());
  REQUIRE(a.scalars.size() == b.scalars.size());
  for (std::size_t i = 0; i < a.size(); ++i) {
    REQUIRE(a.positions[i] == b.positions[i]);  // exact: float round-trips exactly in both encodings
    if (a.has_normals()) REQUIRE(a.normals[i] == b.normals[i]);
    if (a.has_colors()) {
      REQUIRE(a.colors[i].r == b.colors[i].r);
      REQUIRE(a.colors[i].g == b.colors[i].g);
      REQUIRE(a.colors[i].b == b.colors[i].b);
    }
  }
  for (const auto& [name, v] : a.scalars) {
    REQUIRE(b.scalars.count(name) == 1);
    REQUIRE(b.scalars.at(name) == v);
  }
}

std::string ReadAll(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

}  // namespace

TEST_CASE("PLY binary and ascii round-trip all channels and faces", "[io][ply]") {
  test::TempDir tmp("ply");
  const PointCloud cloud = MakeCloud(500, true, true, true);
  std::vector<io::Triangle> faces;
  for (int i = 0; i + 2 < 500; i += 3) faces.push_back({i, i + 1, i + 2});
  for (bool binary : {true, false}) {
    const std::string path = tmp / (binary ? "b.ply" : "a.ply");
    io::PlyWriteOptions opt;
    opt.binary = binary;
    opt.comment = "test cloud";
    REQUIRE(io::WritePly(path, cloud, opt, faces).ok());
    std::vector<io::Triangle> faces_back;
    auto back = io::ReadPly(path, &faces_back);
    REQUIRE(back.ok());
    RequireSame(cloud, *back);
    REQUIRE(faces_back == faces);
  }
}

TEST_CASE("PLY round-trips positions only and empty clouds", "[io][ply]") {
  test::TempDir tmp("ply");
  for (std::size_t n : {std::size_t{0}, std::size_t{1}, std::size_t{37}}) {
    const PointCloud cloud = MakeCloud(n, false, false, false);
    for (bool binary : {true, false}) {
      io::PlyWriteOptions opt;
      opt.binary = binary;
      REQUIRE(io::WritePly(tmp / "p.ply", cloud, opt).ok());
      auto back = io::ReadPly(tmp / "p.ply");
      REQUIRE(back.ok());
      RequireSame(cloud, *back);
    }
  }
}

TEST_CASE("PLY header is the standard MeshLab/Open3D layout", "[io][ply]") {
  test::TempDir tmp("ply");
  PointCloud cloud = MakeCloud(2, true, true, false);
  cloud.scalars["temperature"] = {1.5f, 2.5f};
  io::PlyWriteOptions opt;
  opt.binary = false;
  REQUIRE(io::WritePly(tmp / "h.ply", cloud, opt, {{0, 1, 0}}).ok());
  const std::string text = ReadAll(tmp / "h.ply");
  const std::string expected_header =
      "ply\n"
      "format ascii 1.0\n"
      "comment nrslam\n"
      "element vertex 2\n"
      "property float x\nproperty float y\nproperty float z\n"
      "property float nx\nproperty float ny\nproperty float nz\n"
      "property uchar red\nproperty uchar green\nproperty uchar blue\n"
      "property float temperature\n"
      "element face 1\n"
      "property list uchar int vertex_indices\n"
      "end_header\n";
  REQUIRE(text.substr(0, expected_header.size()) == expected_header);
  REQUIRE(text.substr(text.size() - 8) == "3 0 1 0\n");

  opt.binary = true;
  REQUIRE(io::WritePly(tmp / "hb.ply", cloud, opt, {{0, 1, 0}}).ok());
  const std::string bin = ReadAll(tmp / "hb.ply");
  REQUIRE(bin.rfind("ply\nformat binary_little_endian 1.0\n", 0) == 0);
  const std::size_t end = bin.find("end_header\n") + 11;
  // 2 vertices x (6 floats + 3 uchar + 1 float) + 1 face (1 uchar + 3 int32)
  REQUIRE(bin.size() - end == 2 * (6 * 4 + 3 + 4) + (1 + 12));
}

TEST_CASE("PLY reader accepts other tools' files: double coords, polygons, extra elements, big endian", "[io][ply]") {
  test::TempDir tmp("ply");
  test::WriteText(tmp / "q.ply",
                  "ply\r\nformat ascii 1.0\r\ncomment from elsewhere\r\nobj_info x\r\n"
                  "element vertex 4\r\nproperty double x\r\nproperty double y\r\nproperty double z\r\n"
                  "property uchar red\r\nproperty uchar green\r\nproperty uchar blue\r\nproperty uchar alpha\r\n"
                  "property float quality\r\n"
                  "element face 1\r\nproperty list uchar int vertex_index\r\n"
                  "element edge 1\r\nproperty int vertex1\r\nproperty int vertex2\r\n"
                  "end_header\r\n"
                  "0 0 0 255 0 0 255 0.5\r\n1 0 0 0 255 0 255 1.5\r\n1 1 0 0 0 255 255 2.5\r\n0 1 0 1 2 3 255 3.5\r\n"
                  "4 0 1 2 3\r\n0 1\r\n");
  std::vector<io::Triangle> faces;
  auto c = io::ReadPly(tmp / "q.ply", &faces);
  REQUIRE(c.ok());
  REQUIRE(c->size() == 4);
  REQUIRE(c->positions[2] == Eigen::Vector3f(1, 1, 0));
  REQUIRE(c->colors[3].b == 3);
  REQUIRE(c->scalars.at("quality")[3] == 3.5f);
  REQUIRE(c->scalars.count("alpha") == 0);
  REQUIRE(faces.size() == 2);  // quad split as a fan
  REQUIRE(faces[1] == io::Triangle{0, 2, 3});

  // Big-endian binary, one vertex.
  std::string be = "ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                   "property float z\nend_header\n";
  for (float f : {1.0f, -2.0f, 0.25f}) {
    unsigned char b[4];
    std::memcpy(b, &f, 4);
    for (int k = 3; k >= 0; --k) be.push_back(static_cast<char>(b[k]));
  }
  test::WriteText(tmp / "be.ply", be);
  auto c2 = io::ReadPly(tmp / "be.ply");
  REQUIRE(c2.ok());
  REQUIRE(c2->positions[0] == Eigen::Vector3f(1.f, -2.f, 0.25f));
}

TEST_CASE("PLY bad inputs are typed errors naming the file", "[io][ply]") {
  test::TempDir tmp("ply");
  const PointCloud cloud = MakeCloud(10, true, true, true);
  REQUIRE(io::WritePly(tmp / "good.ply", cloud).ok());
  const std::string good = ReadAll(tmp / "good.ply");

  SECTION("missing file") {
    auto r = io::ReadPly(tmp / "none.ply");
    REQUIRE(r.status().code() == StatusCode::kNotFound);
    REQUIRE_THAT(r.status().message(), Catch::Contains("none.ply"));
  }
  SECTION("truncated binary body") {
    test::WriteText(tmp / "t.ply", good.substr(0, good.size() - 5));
    auto r = io::ReadPly(tmp / "t.ply");
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("t.ply") && Catch::Contains("truncated"));
  }
  SECTION("truncated header") {
    test::WriteText(tmp / "h.ply", good.substr(0, 40));
    auto r = io::ReadPly(tmp / "h.ply");
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("h.ply") && Catch::Contains("end_header"));
  }
  SECTION("not a PLY") {
    test::WriteText(tmp / "n.ply", "hello\n");
    REQUIRE(io::ReadPly(tmp / "n.ply").status().code() == StatusCode::kIoError);
  }
  SECTION("unknown property type") {
    test::WriteText(tmp / "u.ply", "ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n1\n");
    auto r = io::ReadPly(tmp / "u.ply");
    REQUIRE_THAT(r.status().message(), Catch::Contains("u.ply") && Catch::Contains("line 4"));
  }
  SECTION("malformed ascii value") {
    test::WriteText(tmp / "m.ply",
                    "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                    "end_header\n1 abc 3\n");
    auto r = io::ReadPly(tmp / "m.ply");
    REQUIRE(r.status().code() == StatusCode::kIoError);
    REQUIRE_THAT(r.status().message(), Catch::Contains("vertex 0"));
  }
  SECTION("face index out of range") {
    test::WriteText(tmp / "f.ply",
                    "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                    "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n3 0 0 5\n");
    REQUIRE_THAT(io::ReadPly(tmp / "f.ply").status().message(), Catch::Contains("indexes vertex 5"));
  }
  SECTION("writer rejects bad clouds and faces before writing") {
    PointCloud bad = cloud;
    bad.scalars["temperature"].pop_back();
    REQUIRE(io::WritePly(tmp / "w.ply", bad).code() == StatusCode::kInvalidArgument);
    bad = cloud;
    bad.scalars["has space"] = std::vector<float>(10, 0.f);
    REQUIRE(io::WritePly(tmp / "w.ply", bad).code() == StatusCode::kInvalidArgument);
    bad = cloud;
    bad.scalars["temperature"][3] = NAN;
    REQUIRE_THAT(io::WritePly(tmp / "w.ply", bad).message(), Catch::Contains("temperature"));
    REQUIRE(io::WritePly(tmp / "w.ply", cloud, {}, {{0, 1, 10}}).code() == StatusCode::kInvalidArgument);
    REQUIRE_FALSE(std::filesystem::exists(tmp / "w.ply"));
    REQUIRE(io::WritePly(tmp / "no_dir/w.ply", cloud).code() == StatusCode::kIoError);
  }
}

TEST_CASE("PLY with an absurd element count is a truncation error, not an allocation", "[io][ply]") {
  test::TempDir tmp("ply");
  test::WriteText(tmp / "big.ply",
                  "ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n"
                  "property float y\nproperty float z\nend_header\n0123456789ab");
  auto r = io::ReadPly(tmp / "big.ply");
  REQUIRE(r.status().code() == StatusCode::kIoError);
  REQUIRE_THAT(r.status().message(), Catch::Contains("big.ply") && Catch::Contains("truncated"));
  test::WriteText(tmp / "biga.ply",
                  "ply\nformat ascii 1.0\nelement vertex 4000000000\nproperty float x\n"
                  "property float y\nproperty float z\nend_header\n0 0 0\n");
  REQUIRE_THAT(io::ReadPly(tmp / "biga.ply").status().message(), Catch::Contains("truncated"));
  test::WriteText(tmp / "list.ply",
                  "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                  "element face 1\nproperty list uint int vertex_indices\nend_header\n0 0 0\n4000000000 0 0 0\n");
  REQUIRE(io::ReadPly(tmp / "list.ply").status().code() == StatusCode::kIoError);
}
