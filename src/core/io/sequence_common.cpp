#include <algorithm>
#include <cctype>
#include <string>

#include "nrslam/io/sequence.hpp"

namespace nrslam::io {

std::string_view ToString(SequenceFormat f) {
  switch (f) {
    case SequenceFormat::kAuto: return "auto";
    case SequenceFormat::kNrslam: return "nrslam";
    case SequenceFormat::kScared: return "scared";
    case SequenceFormat::kImageFolders: return "image_folders";
    case SequenceFormat::kSideBySide: return "side_by_side";
    case SequenceFormat::kTum: return "tum";
    case SequenceFormat::kRedwood: return "redwood";
  }
  return "unknown";
}

Expected<SequenceFormat> ParseSequenceFormat(std::string_view text) {
  std::string t(text);
  std::transform(t.begin(), t.end(), t.begin(), [](unsigned char c) { return std::tolower(c); });
  std::replace(t.begin(), t.end(), '-', '_');
  for (auto f : {SequenceFormat::kAuto, SequenceFormat::kNrslam, SequenceFormat::kScared,
                 SequenceFormat::kImageFolders, SequenceFormat::kSideBySide, SequenceFormat::kTum,
                 SequenceFormat::kRedwood})
    if (t == ToString(f)) return f;
  return InvalidArgument("unknown sequence format '" + std::string(text) +
                         "' (auto, nrslam, scared, image_folders, side_by_side, tum, redwood)");
}

Expected<PointCloud> SequenceReader::ReadCanonicalSurface() const {
  return NotFound("sequence " + info().path + " has no gt/canonical_surface.ply");
}

}  // namespace nrslam::io
