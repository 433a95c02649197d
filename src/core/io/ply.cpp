// PLY writer and reader (ascii 1.0, binary_little_endian 1.0, binary_big_endian 1.0).
#include "nrslam/io/ply.hpp"

#include <algorithm>
#include <bit>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <new>
#include <stdexcept>
#include <cstdint>
#include <fstream>
#include <iterator>
#include <optional>
#include <sstream>
#include <string_view>

#include "io/text_util.hpp"

namespace nrslam::io {
namespace {

// ---- writing ----------------------------------------------------------------------------------

bool ValidPropertyName(const std::string& name) {
  if (name.empty()) return false;
  for (char c : name) {
    const bool ok = (c >= 'a' && c <= 'z') || (c >= 'A' && c <= 'Z') || (c >= '0' && c <= '9') || c == '_';
    if (!ok) return false;
  }
  return true;
}

const char* const kReservedNames[] = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue", "alpha"};

template <typename T>
void AppendBinary(std::string& out, T v) {
  static_assert(std::endian::native == std::endian::little, "nrslam PLY writer assumes a little-endian host");
  char b[sizeof(T)];
  std::memcpy(b, &v, sizeof(T));
  out.append(b, sizeof(T));
}

void AppendFloatText(std::string& out, float v) {
  char buf[32];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);
  out.append(buf, r.ptr);
}

void AppendIntText(std::string& out, long long v) {
  char buf[32];
  auto r = std::to_chars(buf, buf + sizeof(buf), v);
  out.append(buf, r.ptr);
}

// ---- reading ----------------------------------------------------------------------------------

enum class PlyType { kInt8, kUint8, kInt16, kUint16, kInt32, kUint32, kFloat32, kFloat64 };

std::optional<PlyType> ParseType(std::string_view t) {
  if (t == "char" || t == "int8") return PlyType::kInt8;
  if (t == "uchar" || t == "uint8") return PlyType::kUint8;
  if (t == "short" || t == "int16") return PlyType::kInt16;
  if (t == "ushort" || t == "uint16") return PlyType::kUint16;
  if (t == "int" || t == "int32") return PlyType::kInt32;
  if (t == "uint" || t == "uint32") return PlyType::kUint32;
  if (t == "float" || t == "float32") return PlyType::kFloat32;
  if (t == "double" || t == "float64") return PlyType::kFloat64;
  return std::nullopt;
}

int TypeSize(PlyType t) {
  switch (t) {
    case PlyType::kInt8:
    case PlyType::kUint8: return 1;
    case PlyType::kInt16:
    case PlyType::kUint16: return 2;
    case PlyType::kInt32:
    case PlyType::kUint32:
    case PlyType::kFloat32: return 4;
    case PlyType::kFloat64: return 8;
  }
  return 1;
}

struct Property {
  std::string name;
  PlyType type = PlyType::kFloat32;
  bool is_list = false;
  PlyType count_type = PlyType::kUint8;
};

struct Element {
  std::string name;
  std::size_t count = 0;
  std::vector<Property> properties;
};

enum class Encoding { kAscii, kLittle, kBig };

// Reads typed values from a binary or ascii body.
class BodyReader {
 public:
  BodyReader(std::istream& in, Encoding enc) : in_(in), enc_(enc) {
    // Binary bodies are read into memory at once; values are then decoded from the buffer.
    if (enc_ != Encoding::kAscii) {
      const std::streampos start = in_.tellg();
      in_.seekg(0, std::ios::end);
      const std::streamoff size = in_.tellg() - start;
      in_.seekg(start);
      buf_.resize(size > 0 ? static_cast<std::size_t>(size) : 0);
      if (!buf_.empty() && !in_.read(buf_.data(), static_cast<std::streamsize>(buf_.size()))) buf_.clear();
    }
  }

  // false on truncation or a malformed ascii token.
  bool Read(PlyType t, double* out) {
    if (enc_ == Encoding::kAscii) return ReadAscii(out);
    char b[8];
    const std::size_t n = static_cast<std::size_t>(TypeSize(t));
    if (buf_.size() - off_ < n) return false;
    std::memcpy(b, buf_.data() + off_, n);
    off_ += n;
    if (enc_ == Encoding::kBig) std::reverse(b, b + n);
    switch (t) {
      case PlyType::kInt8: { std::int8_t v; std::memcpy(&v, b, 1); *out = v; break; }
      case PlyType::kUint8: { std::uint8_t v; std::memcpy(&v, b, 1); *out = v; break; }
      case PlyType::kInt16: { std::int16_t v; std::memcpy(&v, b, 2); *out = v; break; }
      case PlyType::kUint16: { std::uint16_t v; std::memcpy(&v, b, 2); *out = v; break; }
      case PlyType::kInt32: { std::int32_t v; std::memcpy(&v, b, 4); *out = v; break; }
      case PlyType::kUint32: { std::uint32_t v; std::memcpy(&v, b, 4); *out = v; break; }
      case PlyType::kFloat32: { float v; std::memcpy(&v, b, 4); *out = v; break; }
      case PlyType::kFloat64: { double v; std::memcpy(&v, b, 8); *out = v; break; }
    }
    return true;
  }
  // Bytes left in a binary body (ascii: unknown, returns SIZE_MAX).
  std::size_t remaining() const { return enc_ == Encoding::kAscii ? SIZE_MAX : buf_.size() - off_; }
  // ascii: each element instance is one line.
  bool NextLine() {
    if (enc_ != Encoding::kAscii) return true;
    while (std::getline(in_, line_)) {
      pos_ = 0;
      if (!line_.empty() && line_.back() == '\r') line_.pop_back();
      if (line_.find_first_not_of(" \t") != std::string::npos) return true;
    }
    return false;
  }

 private:
  bool ReadAscii(double* out) {
    while (pos_ < line_.size() && (line_[pos_] == ' ' || line_[pos_] == '\t')) ++pos_;
    if (pos_ >= line_.size()) return false;
    std::size_t end = pos_;
    while (end < line_.size() && line_[end] != ' ' && line_[end] != '\t') ++end;
    auto v = ParseDouble(std::string_view(line_).substr(pos_, end - pos_));
    if (!v) return false;
    *out = *v;
    pos_ = end;
    return true;
  }

  std::istream& in_;
  Encoding enc_;
  std::string line_;
  std::size_t pos_ = 0;
  std::string buf_;
  std::size_t off_ = 0;
};

}  // namespace

Status WritePly(const std::string& path, const PointCloud& cloud, const PlyWriteOptions& options,
                const std::vector<Triangle>& faces) {
  const std::string where = "WritePly(" + path + ")";
  Status s = cloud.Validate();
  if (!s.ok()) return s.Prepend(where);
  const std::size_t n = cloud.size();
  for (const auto& [name, values] : cloud.scalars) {
    if (!ValidPropertyName(name))
      return InvalidArgument(where + ": scalar channel name '" + name + "' must be letters, digits or '_'");
    for (const char* r : kReservedNames)
      if (name == r) return InvalidArgument(where + ": scalar channel name '" + name + "' is reserved");
    if (values.size() != n)
      return InvalidArgument(where + ": scalar channel '" + name + "' has " + std::to_string(values.size()) +
                             " values for " + std::to_string(n) + " points");
    for (std::size_t i = 0; i < n; ++i)
      if (!std::isfinite(values[i]))
        return InvalidArgument(where + ": scalar channel '" + name + "' value " + std::to_string(i) + " is not finite");
  }
  for (std::size_t f = 0; f < faces.size(); ++f)
    for (int k = 0; k < 3; ++k)
      if (faces[f][k] < 0 || static_cast<std::size_t>(faces[f][k]) >= n)
        return InvalidArgument(where + ": face " + std::to_string(f) + " indexes vertex " +
                               std::to_string(faces[f][k]) + " of " + std::to_string(n));
  if (options.comment.find_first_of("\r\n") != std::string::npos)
    return InvalidArgument(where + ": PlyWriteOptions.comment must be a single line");

  std::string header = "ply\n";
  header += options.binary ? "format binary_little_endian 1.0\n" : "format ascii 1.0\n";
  header += "comment nrslam\n";
  if (!options.comment.empty()) header += "comment " + options.comment + "\n";
  header += "element vertex " + std::to_string(n) + "\n";
  header += "property float x\nproperty float y\nproperty float z\n";
  if (cloud.has_normals()) header += "property float nx\nproperty float ny\nproperty float nz\n";
  if (cloud.has_colors()) header += "property uchar red\nproperty uchar green\nproperty uchar blue\n";
  for (const auto& kv : cloud.scalars) header += "property float " + kv.first + "\n";
  if (!faces.empty()) {
    header += "element face " + std::to_string(faces.size()) + "\n";
    header += "property list uchar int vertex_indices\n";
  }
  header += "end_header\n";

  std::ofstream out(path, std::ios::binary | std::ios::trunc);
  if (!out) return IoError(where + ": cannot open the file for writing");
  out.write(header.data(), static_cast<std::streamsize>(header.size()));

  std::vector<const std::vector<float>*> scalars;
  for (const auto& kv : cloud.scalars) scalars.push_back(&kv.second);
  std::string buf;
  constexpr std::size_t kChunk = 1 << 16;
  auto flush = [&] {
    out.write(buf.data(), static_cast<std::streamsize>(buf.size()));
    buf.clear();
  };
  for (std::size_t i = 0; i < n; ++i) {
    const auto& p = cloud.positions[i];
    if (options.binary) {
      for (int k = 0; k < 3; ++k) AppendBinary(buf, p[k]);
      if (cloud.has_normals())
        for (int k = 0; k < 3; ++k) AppendBinary(buf, cloud.normals[i][k]);
      if (cloud.has_colors()) {
        AppendBinary(buf, cloud.colors[i].r);
        AppendBinary(buf, cloud.colors[i].g);
        AppendBinary(buf, cloud.colors[i].b);
      }
      for (const auto* sc : scalars) AppendBinary(buf, (*sc)[i]);
    } else {
      auto sep = [&](bool first) {
        if (!first) buf += ' ';
      };
      for (int k = 0; k < 3; ++k) {
        sep(k == 0);
        AppendFloatText(buf, p[k]);
      }
      if (cloud.has_normals())
        for (int k = 0; k < 3; ++k) {
          buf += ' ';
          AppendFloatText(buf, cloud.normals[i][k]);
        }
      if (cloud.has_colors()) {
        buf += ' ';
        AppendIntText(buf, cloud.colors[i].r);
        buf += ' ';
        AppendIntText(buf, cloud.colors[i].g);
        buf += ' ';
        AppendIntText(buf, cloud.colors[i].b);
      }
      for (const auto* sc : scalars) {
        buf += ' ';
        AppendFloatText(buf, (*sc)[i]);
      }
      buf += '\n';
    }
    if (buf.size() > kChunk) flush();
  }
  for (const auto& f : faces) {
    if (options.binary) {
      AppendBinary(buf, static_cast<std::uint8_t>(3));
      for (int k = 0; k < 3; ++k) AppendBinary(buf, static_cast<std::int32_t>(f[k]));
    } else {
      buf += '3';
      for (int k = 0; k < 3; ++k) {
        buf += ' ';
        AppendIntText(buf, f[k]);
      }
      buf += '\n';
    }
    if (buf.size() > kChunk) flush();
  }
  flush();
  out.flush();
  if (!out) return IoError(where + ": write failed (disk full or file removed?)");
  return Status::Ok();
}

namespace {
Expected<PointCloud> ReadPlyImpl(const std::string& path, std::vector<Triangle>* faces);
}  // namespace

Expected<PointCloud> ReadPly(const std::string& path, std::vector<Triangle>* faces) {
  try {
    return ReadPlyImpl(path, faces);
  } catch (const std::bad_alloc&) {
    return Status(StatusCode::kOutOfMemory, "ReadPly(" + path + "): out of memory");
  } catch (const std::length_error&) {
    return Status(StatusCode::kOutOfMemory, "ReadPly(" + path + "): out of memory");
  }
}

namespace {
Expected<PointCloud> ReadPlyImpl(const std::string& path, std::vector<Triangle>* faces) {
  const std::string where = "ReadPly(" + path + ")";
  std::ifstream in(path, std::ios::binary);
  if (!in) return NotFound(where + ": cannot open the file");

  // ---- header
  std::string line;
  int line_no = 0;
  auto next_line = [&]() -> bool {
    if (!std::getline(in, line)) return false;
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    return true;
  };
  auto header_error = [&](const std::string& what) {
    return IoError(where + ": header line " + std::to_string(line_no) + ": " + what);
  };
  if (!next_line() || line != "ply") return IoError(where + ": not a PLY file (first line is not 'ply')");
  std::optional<Encoding> enc;
  std::vector<Element> elements;
  bool ended = false;
  while (next_line()) {
    if (in.eof()) break;  // a last header line without its newline: the file was cut short
    const auto tok = SplitWhitespace(line);
    if (tok.empty()) continue;
    if (tok[0] == "comment" || tok[0] == "obj_info") continue;
    if (tok[0] == "end_header") {
      ended = true;
      break;
    }
    if (tok[0] == "format") {
      if (tok.size() != 3) return header_error("malformed format line '" + line + "'");
      if (tok[1] == "ascii") enc = Encoding::kAscii;
      else if (tok[1] == "binary_little_endian") enc = Encoding::kLittle;
      else if (tok[1] == "binary_big_endian") enc = Encoding::kBig;
      else return header_error("unknown format '" + tok[1] + "'");
    } else if (tok[0] == "element") {
      if (tok.size() != 3) return header_error("malformed element line '" + line + "'");
      auto c = ParseInt64(tok[2]);
      if (!c || *c < 0) return header_error("bad element count '" + tok[2] + "'");
      elements.push_back({tok[1], static_cast<std::size_t>(*c), {}});
    } else if (tok[0] == "property") {
      if (elements.empty()) return header_error("property before any element");
      Property p;
      if (tok.size() == 5 && tok[1] == "list") {
        auto ct = ParseType(tok[2]);
        auto vt = ParseType(tok[3]);
        if (!ct || !vt) return header_error("unknown list type in '" + line + "'");
        p.is_list = true;
        p.count_type = *ct;
        p.type = *vt;
        p.name = tok[4];
      } else if (tok.size() == 3) {
        auto t = ParseType(tok[1]);
        if (!t) return header_error("unknown property type '" + tok[1] + "'");
        p.type = *t;
        p.name = tok[2];
      } else {
        return header_error("malformed property line '" + line + "'");
      }
      elements.back().properties.push_back(p);
    } else {
      return header_error("unknown keyword '" + tok[0] + "'");
    }
  }
  if (!ended) return IoError(where + ": truncated header (no end_header)");
  if (!enc) return IoError(where + ": header has no format line");

  PointCloud cloud;
  std::vector<Triangle> tris;
  const std::streampos body_start = in.tellg();
  in.seekg(0, std::ios::end);
  const std::size_t body_bytes =
      in.tellg() > body_start ? static_cast<std::size_t>(in.tellg() - body_start) : std::size_t{0};
  in.seekg(body_start);
  BodyReader body(in, *enc);
  bool have_vertex = false;
  for (const Element& el : elements) {
    // A count larger than the body can hold is a truncated (or corrupt) file: say so before
    // allocating for it.
    std::size_t min_bytes = 0;
    for (const Property& p : el.properties) min_bytes += static_cast<std::size_t>(TypeSize(p.is_list ? p.count_type : p.type));
    const std::size_t avail = body.remaining() == SIZE_MAX ? body_bytes : body.remaining();
    const std::size_t per = *enc == Encoding::kAscii ? 2 : std::max<std::size_t>(min_bytes, 1);
    if (el.count > avail / per)
      return IoError(where + ": truncated: header says " + std::to_string(el.count) + " " + el.name +
                     " elements but only " + std::to_string(avail) + " bytes follow");
    const bool is_vertex = el.name == "vertex";
    const bool is_face = el.name == "face";
    if (is_vertex) {
      have_vertex = true;
      int ix = -1, iy = -1, iz = -1, inx = -1, iny = -1, inz = -1, ir = -1, ig = -1, ib = -1;
      std::vector<int> scalar_idx;
      for (int k = 0; k < static_cast<int>(el.properties.size()); ++k) {
        const Property& p = el.properties[k];
        if (p.is_list) continue;
        const std::string& nm = p.name;
        if (nm == "x") ix = k;
        else if (nm == "y") iy = k;
        else if (nm == "z") iz = k;
        else if (nm == "nx") inx = k;
        else if (nm == "ny") iny = k;
        else if (nm == "nz") inz = k;
        else if (nm == "red" || nm == "r" || nm == "diffuse_red") ir = k;
        else if (nm == "green" || nm == "g" || nm == "diffuse_green") ig = k;
        else if (nm == "blue" || nm == "b" || nm == "diffuse_blue") ib = k;
        else if (nm != "alpha") scalar_idx.push_back(k);
      }
      if (ix < 0 || iy < 0 || iz < 0) return IoError(where + ": element vertex has no x, y, z properties");
      const bool normals = inx >= 0 && iny >= 0 && inz >= 0;
      const bool colors = ir >= 0 && ig >= 0 && ib >= 0;
      cloud.positions.resize(el.count);
      if (normals) cloud.normals.resize(el.count);
      if (colors) cloud.colors.resize(el.count);
      std::vector<std::vector<float>*> sc(el.properties.size(), nullptr);
      for (int k : scalar_idx) {
        auto& v = cloud.scalars[el.properties[k].name];
        v.resize(el.count);
        sc[k] = &v;
      }
      std::vector<double> vals(el.properties.size());
      for (std::size_t i = 0; i < el.count; ++i) {
        if (!body.NextLine()) return IoError(where + ": truncated: file ends at vertex " + std::to_string(i) +
                                             " of " + std::to_string(el.count));
        for (std::size_t k = 0; k < el.properties.size(); ++k) {
          const Property& p = el.properties[k];
          double v = 0;
          if (p.is_list) {
            double cnt = 0;
            if (!body.Read(p.count_type, &cnt))
              return IoError(where + ": truncated or malformed vertex " + std::to_string(i));
            for (int j = 0; j < static_cast<int>(cnt); ++j)
              if (!body.Read(p.type, &v)) return IoError(where + ": truncated or malformed vertex " + std::to_string(i));
            continue;
          }
          if (!body.Read(p.type, &v))
            return IoError(where + ": truncated or malformed vertex " + std::to_string(i) + " (property " + p.name + ")");
          vals[k] = v;
        }
        cloud.positions[i] = Eigen::Vector3f(static_cast<float>(vals[ix]), static_cast<float>(vals[iy]),
                                             static_cast<float>(vals[iz]));
        if (normals)
          cloud.normals[i] = Eigen::Vector3f(static_cast<float>(vals[inx]), static_cast<float>(vals[iny]),
                                             static_cast<float>(vals[inz]));
        if (colors) {
          auto to8 = [&](int k) {
            double v = vals[k];
            // float colours in [0, 1] (some tools) are scaled to 0..255.
            if (el.properties[k].type == PlyType::kFloat32 || el.properties[k].type == PlyType::kFloat64) v *= 255.0;
            return static_cast<std::uint8_t>(std::clamp(std::lround(v), 0L, 255L));
          };
          cloud.colors[i] = Rgb8{to8(ir), to8(ig), to8(ib)};
        }
        for (int k : scalar_idx) (*sc[k])[i] = static_cast<float>(vals[k]);
      }
    } else {
      int list_idx = -1;
      if (is_face)
        for (int k = 0; k < static_cast<int>(el.properties.size()); ++k)
          if (el.properties[k].is_list &&
              (el.properties[k].name == "vertex_indices" || el.properties[k].name == "vertex_index"))
            list_idx = k;
      for (std::size_t i = 0; i < el.count; ++i) {
        if (!body.NextLine())
          return IoError(where + ": truncated: file ends at " + el.name + " " + std::to_string(i) + " of " +
                         std::to_string(el.count));
        for (int k = 0; k < static_cast<int>(el.properties.size()); ++k) {
          const Property& p = el.properties[k];
          double v = 0;
          if (!p.is_list) {
            if (!body.Read(p.type, &v))
              return IoError(where + ": truncated or malformed " + el.name + " " + std::to_string(i));
            continue;
          }
          double cnt = 0;
          if (!body.Read(p.count_type, &cnt) || cnt < 0)
            return IoError(where + ": truncated or malformed " + el.name + " " + std::to_string(i));
          if (cnt > static_cast<double>(std::min(body.remaining(), body_bytes)))
            return IoError(where + ": truncated or malformed " + el.name + " " + std::to_string(i) +
                           " (list of " + std::to_string(static_cast<long long>(cnt)) + " entries)");
          std::vector<int> idx(static_cast<std::size_t>(cnt));
          for (auto& id : idx) {
            if (!body.Read(p.type, &v))
              return IoError(where + ": truncated or malformed " + el.name + " " + std::to_string(i));
            id = static_cast<int>(v);
          }
          if (k == list_idx && idx.size() >= 3)
            for (std::size_t j = 1; j + 1 < idx.size(); ++j) tris.push_back({idx[0], idx[j], idx[j + 1]});
        }
      }
    }
  }
  if (!have_vertex) return IoError(where + ": no vertex element");
  for (std::size_t f = 0; f < tris.size(); ++f)
    for (int k = 0; k < 3; ++k)
      if (tris[f][k] < 0 || static_cast<std::size_t>(tris[f][k]) >= cloud.size())
        return IoError(where + ": face " + std::to_string(f) + " indexes vertex " + std::to_string(tris[f][k]) +
                       " of " + std::to_string(cloud.size()));
  if (faces) *faces = std::move(tris);
  return cloud;
}
}  // namespace

}  // namespace nrslam::io
