// Body of the fast CPU stereo kernel (4 paths, 8-bit path costs), included by stereo_cpu_fast.cpp
// once per instruction-set level, each time inside its own namespace and `#pragma GCC target`
// region, with NRSLAM_VW = vector width in bytes (16, 32 or 64) and NRSLAM_LEVEL = 0 (generic),
// 1 (AVX2) or 2 (AVX-512 BW/VBMI/BITALG); GCC does not define __AVX2__ etc. inside such regions. Written with GCC vector
// extensions; only the per-byte population count uses level-specific intrinsics.
//
// Exact re-implementation of the reference algorithm (stereo_cpu.cpp, kernels/stereo_kernels.hpp):
// every path cost L_r(p, d) = C + min(L(p-r, d), L(p-r, d+-1) + P1, min L(p-r) + P2') - min L(p-r)
// lies in [0, 62 + P2], so with P1 + P2 + 62 < 255 it is held exactly in 8 bits (the sentinel
// "big" = 255 - P1 never wins and never overflows); the 4-path sum (<= 4 * 254) in 16 bits.
//
// Passes (no full-size cost or aggregation volume, which would be limited by memory bandwidth):
//   0. census of both images as 8 byte planes (left in x order, right reversed, so that the 128
//      right pixels of one left pixel are contiguous), flags;
//   1. bottom-up path over the whole image, column ranges in parallel; only its state at the top
//      row of every block of kBlockRows rows is kept (checkpoints);
//   2. per block of rows, top to bottom: (a) column ranges in parallel: costs of the block, the
//      bottom-up path of the block again from its checkpoint, the top-down path (state carried
//      from the previous block); (b) rows in parallel: right-to-left and left-to-right paths, the
//      sum, winner-take-all, right-view disparities and the final decision of every pixel.

constexpr int VW = NRSLAM_VW;
typedef std::uint8_t VB __attribute__((vector_size(VW)));
typedef std::uint8_t VBh __attribute__((vector_size(VW / 2)));
typedef std::uint16_t VH __attribute__((vector_size(VW)));

#define NRSLAM_AI inline __attribute__((always_inline))

NRSLAM_AI VB LoadB(const std::uint8_t* p) {
  VB v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
NRSLAM_AI void StoreB(std::uint8_t* p, VB v) { std::memcpy(p, &v, sizeof(v)); }
NRSLAM_AI VH LoadH(const std::uint16_t* p) {
  VH v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
NRSLAM_AI void StoreH(std::uint16_t* p, VH v) { std::memcpy(p, &v, sizeof(v)); }
NRSLAM_AI VB SplatB(int v) { return VB{} + static_cast<std::uint8_t>(v); }
NRSLAM_AI VH SplatH(int v) { return VH{} + static_cast<std::uint16_t>(v); }
NRSLAM_AI VB MinB(VB a, VB b) { return a < b ? a : b; }
NRSLAM_AI VH MinH(VH a, VH b) { return a < b ? a : b; }

template <std::size_t... I>
NRSLAM_AI VB ShiftUpI(VB before, VB a, std::index_sequence<I...>) {
  return __builtin_shufflevector(before, a, (I + VW - 1)...);
}
template <std::size_t... I>
NRSLAM_AI VB ShiftDownI(VB a, VB after, std::index_sequence<I...>) {
  return __builtin_shufflevector(a, after, (I + 1)...);
}
// out[k] = a[k - 1], out[0] = before[VW - 1].
NRSLAM_AI VB ShiftUp(VB before, VB a) { return ShiftUpI(before, a, std::make_index_sequence<VW>{}); }
// out[k] = a[k + 1], out[VW - 1] = after[0].
NRSLAM_AI VB ShiftDown(VB a, VB after) { return ShiftDownI(a, after, std::make_index_sequence<VW>{}); }

typedef std::int16_t VS __attribute__((vector_size(VW)));
template <std::size_t... I>
NRSLAM_AI VS ShiftUpSI(VS before, VS a, std::index_sequence<I...>) {
  return __builtin_shufflevector(before, a, (I + VW / 2 - 1)...);
}
// 16-bit lanes: out[k] = a[k - 1], out[0] = before[last].
NRSLAM_AI VS ShiftUpS(VS before, VS a) { return ShiftUpSI(before, a, std::make_index_sequence<VW / 2>{}); }

template <std::size_t... I>
NRSLAM_AI VB ReverseI(VB v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, (VW - 1 - I)...);
}
NRSLAM_AI VB Reverse(VB v) { return ReverseI(v, std::make_index_sequence<VW>{}); }

template <int S, std::size_t... I>
NRSLAM_AI VB RotB(VB v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, ((I + S) % VW)...);
}
template <int S, std::size_t... I>
NRSLAM_AI VH RotH(VH v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, ((I + S) % (VW / 2))...);
}
NRSLAM_AI int HMinB(VB v) {
#if NRSLAM_LEVEL >= 1
  // Fold to 128 bits, pairs of bytes into 16-bit words (high byte 0), then PHMINPOSUW.
#if NRSLAM_LEVEL == 2
  const __m512i z = reinterpret_cast<__m512i>(v);
  const __m256i a = _mm256_min_epu8(_mm512_castsi512_si256(z), _mm512_extracti64x4_epi64(z, 1));
#else
  const __m256i a = reinterpret_cast<__m256i>(v);
#endif
  __m128i q = _mm_min_epu8(_mm256_castsi256_si128(a), _mm256_extracti128_si256(a, 1));
  q = _mm_min_epu8(q, _mm_srli_epi16(q, 8));
  return _mm_cvtsi128_si32(_mm_minpos_epu16(q)) & 0xFF;
#else
  if constexpr (VW >= 64) v = MinB(v, RotB<32>(v, std::make_index_sequence<VW>{}));
  if constexpr (VW >= 32) v = MinB(v, RotB<16>(v, std::make_index_sequence<VW>{}));
  v = MinB(v, RotB<8>(v, std::make_index_sequence<VW>{}));
  v = MinB(v, RotB<4>(v, std::make_index_sequence<VW>{}));
  v = MinB(v, RotB<2>(v, std::make_index_sequence<VW>{}));
  v = MinB(v, RotB<1>(v, std::make_index_sequence<VW>{}));
  return v[0];
#endif
}
template <int S, std::size_t... I>
NRSLAM_AI VB XorLanesI(VB v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, (I ^ S)...);
}
// The minimum of the bytes of v in every byte (a butterfly of lane swaps: the result stays in a
// vector register, shorter latency than HMinB, its scalar transfer and a broadcast back).
NRSLAM_AI VB BMinB(VB v) {
  constexpr auto kI = std::make_index_sequence<VW>{};
  if constexpr (VW >= 64) v = MinB(v, XorLanesI<32>(v, kI));
  if constexpr (VW >= 32) v = MinB(v, XorLanesI<16>(v, kI));
  v = MinB(v, XorLanesI<8>(v, kI));
  v = MinB(v, XorLanesI<4>(v, kI));
  v = MinB(v, XorLanesI<2>(v, kI));
  v = MinB(v, XorLanesI<1>(v, kI));
  return v;
}
NRSLAM_AI int HMinH(VH v) {
#if NRSLAM_LEVEL >= 1
#if NRSLAM_LEVEL == 2
  const __m512i z = reinterpret_cast<__m512i>(v);
  const __m256i a = _mm256_min_epu16(_mm512_castsi512_si256(z), _mm512_extracti64x4_epi64(z, 1));
#else
  const __m256i a = reinterpret_cast<__m256i>(v);
#endif
  const __m128i q = _mm_min_epu16(_mm256_castsi256_si128(a), _mm256_extracti128_si256(a, 1));
  return _mm_cvtsi128_si32(_mm_minpos_epu16(q)) & 0xFFFF;
#else
  if constexpr (VW >= 64) v = MinH(v, RotH<16>(v, std::make_index_sequence<VW / 2>{}));
  if constexpr (VW >= 32) v = MinH(v, RotH<8>(v, std::make_index_sequence<VW / 2>{}));
  v = MinH(v, RotH<4>(v, std::make_index_sequence<VW / 2>{}));
  v = MinH(v, RotH<2>(v, std::make_index_sequence<VW / 2>{}));
  v = MinH(v, RotH<1>(v, std::make_index_sequence<VW / 2>{}));
  return v[0];
#endif
}
NRSLAM_AI bool AnyH(VH v) {
  std::uint64_t w[VW / 8];
  std::memcpy(w, &v, sizeof(w));
  std::uint64_t o = 0;
  for (int i = 0; i < VW / 8; ++i) o |= w[i];
  return o != 0;
}

template <std::size_t... I>
NRSLAM_AI VBh LoHalfI(VB v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, I...);
}
template <std::size_t... I>
NRSLAM_AI VBh HiHalfI(VB v, std::index_sequence<I...>) {
  return __builtin_shufflevector(v, v, (I + VW / 2)...);
}
NRSLAM_AI VH WidenLo(VB v) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VH>(_mm512_cvtepu8_epi16(_mm512_castsi512_si256(reinterpret_cast<__m512i>(v))));
#elif NRSLAM_LEVEL == 1
  return reinterpret_cast<VH>(_mm256_cvtepu8_epi16(_mm256_castsi256_si128(reinterpret_cast<__m256i>(v))));
#else
  return __builtin_convertvector(LoHalfI(v, std::make_index_sequence<VW / 2>{}), VH);
#endif
}
NRSLAM_AI VH WidenHi(VB v) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VH>(_mm512_cvtepu8_epi16(_mm512_extracti64x4_epi64(reinterpret_cast<__m512i>(v), 1)));
#elif NRSLAM_LEVEL == 1
  return reinterpret_cast<VH>(_mm256_cvtepu8_epi16(_mm256_extracti128_si256(reinterpret_cast<__m256i>(v), 1)));
#else
  return __builtin_convertvector(HiHalfI(v, std::make_index_sequence<VW / 2>{}), VH);
#endif
}
// VW / 2 bytes at p, widened to 16 bits.
NRSLAM_AI VH LoadWiden(const std::uint8_t* p) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VH>(_mm512_cvtepu8_epi16(_mm256_loadu_si256(reinterpret_cast<const __m256i*>(p))));
#elif NRSLAM_LEVEL == 1
  return reinterpret_cast<VH>(_mm256_cvtepu8_epi16(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))));
#else
  VBh h;
  std::memcpy(&h, p, sizeof(h));
  return __builtin_convertvector(h, VH);
#endif
}

// Per-byte population count.
NRSLAM_AI VB PopCount8(VB v) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VB>(_mm512_popcnt_epi8(reinterpret_cast<__m512i>(v)));
#elif NRSLAM_LEVEL == 1
  const __m256i lut = _mm256_setr_epi8(0, 1, 1, 2, 1, 2, 2, 3, 1, 2, 2, 3, 2, 3, 3, 4, 0, 1, 1, 2, 1, 2, 2, 3, 1, 2,
                                       2, 3, 2, 3, 3, 4);
  const __m256i m = _mm256_set1_epi8(0x0f);
  const __m256i x = reinterpret_cast<__m256i>(v);
  const __m256i lo = _mm256_shuffle_epi8(lut, _mm256_and_si256(x, m));
  const __m256i hi = _mm256_shuffle_epi8(lut, _mm256_and_si256(_mm256_srli_epi16(x, 4), m));
  return reinterpret_cast<VB>(_mm256_add_epi8(lo, hi));
#else
  v = v - ((v >> 1) & 0x55);
  v = (v & 0x33) + ((v >> 2) & 0x33);
  return (v + (v >> 4)) & 0x0f;
#endif
}

// Vectors per pixel: compile-time NC when > 0, else the run-time value.
template <int NC>
NRSLAM_AI int Chunks(const FastGeometry& g) {
  return NC > 0 ? NC : g.nc;
}
constexpr int kMaxChunks = (1024 + VW - 1) / VW;  // num_disp <= 1024

NRSLAM_AI VB MaxB(VB a, VB b) { return a > b ? a : b; }

// Flags of one row (StereoFlagsRow in stereo_cpu.cpp, the same integer decisions), VW pixels at a
// time: saturation = the 3x3 maximum >= saturation; texture = the sum over the census window of
// |horizontal differences| (per-column sums of the 7 rows in 16 bits, then 8 adjacent columns)
// below texture_min_sum. `c`/`r` point at pixel (0, y) of the padded images; `colsum` holds
// width + 2 kPadX + VW 16-bit values.
void FlagsRowV(const std::uint8_t* c, const std::uint8_t* r, int pitch, int width, int saturation, int texture_min_sum,
               std::uint16_t* colsum, std::uint8_t* out) {
  const bool sat_on = saturation <= 255;
  const VB satv = SplatB(sat_on ? saturation : 0);
  const auto sat_mask = [&](const std::uint8_t* im, int x) {
    VB m = {};
    for (int dy = -1; dy <= 1; ++dy)
      for (int dx = -1; dx <= 1; ++dx) m = MaxB(m, LoadB(im + static_cast<std::ptrdiff_t>(dy) * pitch + x + dx));
    return reinterpret_cast<VB>(m >= satv);
  };
  int x = 0;
  if (sat_on) {
    for (; x + VW <= width; x += VW) {
      const VB f = (sat_mask(c, x) & static_cast<std::uint8_t>(kernels::kFlagSaturated)) |
                   (sat_mask(r, x) & static_cast<std::uint8_t>(kernels::kFlagRightSaturated));
      StoreB(out + x, f);
    }
  }
  for (; x < width; ++x) {
    std::uint8_t f = 0;
    if (kernels::SaturatedAt(c + x, pitch, saturation)) f |= kernels::kFlagSaturated;
    if (kernels::SaturatedAt(r + x, pitch, saturation)) f |= kernels::kFlagRightSaturated;
    out[x] = f;
  }
  if (texture_min_sum <= 0) return;
  // colsum[j] = sum over dy of |I(y + dy, j - kPadX) - I(y + dy, j - kPadX + 1)|, j in [0, width + 7).
  constexpr int HW = VW / 2;
  const int ncols = width + 2 * kernels::kPadX - 1;
  const int jvec = std::min(ncols, pitch - 1 - VW) / HW * HW;  // vector loads stay inside the padded rows
  int j = 0;
  for (; j < jvec; j += HW) {
    VH acc = {};
    for (int dy = -kernels::kPadY; dy <= kernels::kPadY; ++dy) {
      const std::uint8_t* row = c + static_cast<std::ptrdiff_t>(dy) * pitch - kernels::kPadX + j;
      const VB a = LoadB(row), b = LoadB(row + 1);
      acc += WidenLo(MaxB(a, b) - MinB(a, b));
    }
    StoreH(colsum + j, acc);
  }
  for (; j < ncols; ++j) {
    int sum = 0;
    for (int dy = -kernels::kPadY; dy <= kernels::kPadY; ++dy) {
      const std::uint8_t* row = c + static_cast<std::ptrdiff_t>(dy) * pitch - kernels::kPadX;
      const int a = row[j], b = row[j + 1];
      sum += a > b ? a - b : b - a;
    }
    colsum[j] = static_cast<std::uint16_t>(sum);
  }
  // Pixel x uses columns j in [x, x + 2 kPadX) (sums <= 8 * 7 * 255 fit 16 bits).
  const VH tmin = SplatH(std::min(texture_min_sum, 0xFFFF));
  x = 0;
  for (; x + HW <= width && x + HW + 2 * kernels::kPadX - 1 <= ncols; x += HW) {
    VH sum = LoadH(colsum + x);
    for (int k = 1; k < 2 * kernels::kPadX; ++k) sum += LoadH(colsum + x + k);
    const VH poor = reinterpret_cast<VH>(sum < tmin);
    for (int l = 0; l < HW; ++l) out[x + l] |= static_cast<std::uint8_t>(poor[l] & kernels::kFlagTexturePoor);
  }
  for (; x < width; ++x) {
    int sum = 0;
    for (int k = 0; k < 2 * kernels::kPadX; ++k) sum += colsum[x + k];
    if (sum < texture_min_sum) out[x] |= kernels::kFlagTexturePoor;
  }
}

// Interleaving of two vectors of N lanes of `V`: the low (hi = 0) or high halves, a0 b0 a1 b1 ...
template <class V, int N, int Hi, std::size_t... I>
NRSLAM_AI V ZipI(V a, V b, std::index_sequence<I...>) {
  return __builtin_shufflevector(a, b, ((I % 2) ? N + Hi * N / 2 + I / 2 : Hi * N / 2 + I / 2)...);
}
template <class E, int Hi>
NRSLAM_AI VB Zip(VB a, VB b) {
  typedef E V __attribute__((vector_size(VW)));
  constexpr int N = VW / sizeof(E);
  return reinterpret_cast<VB>(
      ZipI<V, N, Hi>(reinterpret_cast<V>(a), reinterpret_cast<V>(b), std::make_index_sequence<N>{}));
}
// 8 planes (byte b of pixel i in p[b][i]) to pixel order (the 8 bytes of pixel i at 8 i).
NRSLAM_AI void Transpose8(const VB* p, VB* out) {
  VB a[8], e[8];
  for (int k = 0; k < 4; ++k) {
    a[2 * k] = Zip<std::uint8_t, 0>(p[2 * k], p[2 * k + 1]);
    a[2 * k + 1] = Zip<std::uint8_t, 1>(p[2 * k], p[2 * k + 1]);
  }
  // a[2k + h]: pixels of half h, bytes (2k, 2k + 1).
  for (int k = 0; k < 2; ++k)
    for (int h = 0; h < 2; ++h) {
      e[4 * k + 2 * h] = Zip<std::uint16_t, 0>(a[4 * k + h], a[4 * k + 2 + h]);
      e[4 * k + 2 * h + 1] = Zip<std::uint16_t, 1>(a[4 * k + h], a[4 * k + 2 + h]);
    }
  // e[4k + q]: pixels of quarter q, bytes 4k .. 4k + 3.
  for (int q = 0; q < 4; ++q) {
    out[2 * q] = Zip<std::uint32_t, 0>(e[q], e[4 + q]);
    out[2 * q + 1] = Zip<std::uint32_t, 1>(e[q], e[4 + q]);
  }
}

// Census planes of row y of both images (see the file comment) and its flags.
void CensusRow(const Frame& fr, int y, int* colsum, std::uint8_t* rtmp) {
  const FastGeometry& g = *fr.g;
  const kernels::StereoParams& p = *fr.p;
  std::ptrdiff_t offs[62];
  int t = 0;
  for (int dy = -kernels::kPadY; dy <= kernels::kPadY; ++dy)
    for (int dx = -kernels::kPadX; dx <= kernels::kPadX; ++dx)
      if (dx != 0 || dy != 0) offs[t++] = static_cast<std::ptrdiff_t>(dy) * p.pitch + dx;
  const std::size_t off = static_cast<std::size_t>(y + kernels::kPadY) * p.pitch + kernels::kPadX;
  for (int img = 0; img < 2; ++img) {
    const std::uint8_t* c = (img == 0 ? fr.f->left_padded : fr.f->right_padded) + off;
    // Left: the 8 bytes of a pixel together (CostK broadcasts them); right: 8 planes.
    std::uint8_t* out0 = img == 0 ? fr.b->lplanes + static_cast<std::size_t>(y) * g.width * 8 : rtmp;
    const std::size_t pstride = img == 0 ? g.lplane_stride : static_cast<std::size_t>(g.width);
    int x = 0;
    for (; x + VW <= g.width; x += VW) {
      const VB centre = LoadB(c + x);
      VB planes[8];
      for (int b = 0; b < 8; ++b) {  // unrolled: the planes stay in registers
        VB acc = {};
#pragma GCC unroll 8
        for (int j = 0; j < 8; ++j) {
          const int i = 8 * b + j;
          if (i < 62)
            acc |= reinterpret_cast<VB>(LoadB(c + x + offs[i]) < centre) & static_cast<std::uint8_t>(1u << j);
        }
        planes[b] = acc;
      }
      if (img == 0) {
        VB pix[8];
        Transpose8(planes, pix);
        for (int j = 0; j < 8; ++j) StoreB(out0 + 8 * static_cast<std::size_t>(x) + j * VW, pix[j]);
      } else {
        for (int b = 0; b < 8; ++b) StoreB(out0 + b * pstride + x, planes[b]);
      }
    }
    for (; x < g.width; ++x) {
      const std::uint64_t bits = kernels::CensusAt(c + x, p.pitch);  // window order, first bit highest
      std::uint8_t planes[8] = {};
      for (int i = 0; i < 62; ++i)
        if ((bits >> (61 - i)) & 1u) planes[i >> 3] |= static_cast<std::uint8_t>(1u << (i & 7));
      for (int b = 0; b < 8; ++b) {
        if (img == 0)
          out0[8 * static_cast<std::size_t>(x) + b] = planes[b];
        else
          out0[b * pstride + x] = planes[b];
      }
    }
  }
  // Right planes reversed: position roff + (width - 1 - xr) of the plane row.
  for (int b = 0; b < 8; ++b) {
    std::uint8_t* dst = fr.b->rplanes + b * g.rplane_stride + static_cast<std::size_t>(y) * g.rlen + g.roff;
    const std::uint8_t* src = rtmp + static_cast<std::size_t>(b) * g.width;
    int xr = 0;
    for (; xr + VW <= g.width; xr += VW) StoreB(dst + g.width - VW - xr, Reverse(LoadB(src + xr)));
    for (; xr < g.width; ++xr) dst[g.width - 1 - xr] = src[xr];
  }
  FlagsRowV(fr.f->left_padded + off, fr.f->right_padded + off, p.pitch, p.width, p.saturation, p.texture_min_sum,
            reinterpret_cast<std::uint16_t*>(colsum), fr.b->flags + static_cast<std::size_t>(y) * g.width);
}

// Loop invariants of the vertical passes, copied out of the frame into a local object (stores
// through byte pointers may alias anything reached through a pointer, so fields read through
// `fr` would be loaded again after every store; a local whose address does not escape is not).
template <int NC>
struct VertConsts {
  int w, h, nc, num_disp, min_disp, pitch, block_rows;
  std::size_t dv, ls, rs, rlen;
  int roff;
  const std::uint8_t* lplanes;
  const std::uint8_t* rplanes;
  const std::uint8_t* left;  // padded left image at (0, 0)
  VB p1v, bigv, keep, padbig, iota;
  bool pad8;  // padding lanes (num_disp < dv)
  std::int16_t lut[256];
  explicit VertConsts(const Frame& fr) {
    const FastGeometry& g = *fr.g;
    w = g.width;
    h = g.height;
    nc = Chunks<NC>(g);
    num_disp = g.num_disp;
    min_disp = g.min_disp;
    pitch = fr.p->pitch;
    block_rows = g.block_rows;
    dv = static_cast<std::size_t>(g.dv);
    ls = g.lplane_stride;
    rs = g.rplane_stride;
    rlen = static_cast<std::size_t>(g.rlen);
    roff = g.roff;
    lplanes = fr.b->lplanes;
    rplanes = fr.b->rplanes;
    left = fr.f->left_padded + static_cast<std::size_t>(kernels::kPadY) * pitch + kernels::kPadX;
    p1v = SplatB(g.p1);
    bigv = SplatB(g.big);
    keep = LoadB(g.keep_last);
    padbig = LoadB(g.big_last);
    iota = LoadB(g.iota8);
    pad8 = g.num_disp < g.dv;
    std::memcpy(lut, g.p2_lut, sizeof(lut));
  }
  int P2(int ia, int ib) const { return lut[ia > ib ? ia - ib : ib - ia]; }
  const std::uint8_t* Grey(int y) const { return left + static_cast<std::size_t>(y) * pitch; }
};

template <std::size_t... I>
NRSLAM_AI VB SpreadByteI(VB v, int b, std::index_sequence<I...>) {
  switch (b) {  // constant after unrolling
    case 0: return __builtin_shufflevector(v, v, (I * 0 + 0)...);
    case 1: return __builtin_shufflevector(v, v, (I * 0 + 1)...);
    case 2: return __builtin_shufflevector(v, v, (I * 0 + 2)...);
    case 3: return __builtin_shufflevector(v, v, (I * 0 + 3)...);
    case 4: return __builtin_shufflevector(v, v, (I * 0 + 4)...);
    case 5: return __builtin_shufflevector(v, v, (I * 0 + 5)...);
    case 6: return __builtin_shufflevector(v, v, (I * 0 + 6)...);
    default: return __builtin_shufflevector(v, v, (I * 0 + 7)...);
  }
}
// Byte b of v in every lane.
NRSLAM_AI VB SpreadByte(VB v, int b) { return SpreadByteI(v, b, std::make_index_sequence<VW>{}); }

// Matching costs C(x, y, k), k in [0, dv): Hamming distance of the census strings, 62 where the
// right pixel x - min_disp - k is outside the image (padding lanes k >= num_disp: don't care).
template <int NC>
NRSLAM_AI void CostK(const VertConsts<NC>& k, int x, int y, std::uint8_t* out) {
  const std::uint8_t* lp = k.lplanes + (static_cast<std::size_t>(y) * k.w + x) * 8;
  VB lb[8];
#if NRSLAM_LEVEL == 2
  // The pixel's 8 census bytes in one 64-bit broadcast, each byte spread over the lanes (byte
  // permutes; a byte broadcast from memory is two operations here).
  std::uint64_t q8;
  std::memcpy(&q8, lp, 8);
  typedef std::uint64_t VQ __attribute__((vector_size(VW)));
  const VB qv = reinterpret_cast<VB>(VQ{} + q8);
  for (int b = 0; b < 8; ++b) lb[b] = SpreadByte(qv, b);
#else
  for (int b = 0; b < 8; ++b) lb[b] = SplatB(lp[b]);
#endif
  const std::uint8_t* rp = k.rplanes + static_cast<std::size_t>(y) * k.rlen + k.roff + (k.w - 1 - x) + k.min_disp;
  const int khi = x - k.min_disp;
  const int klo = x - k.min_disp - (k.w - 1);
  const bool masked = klo > 0 || khi < k.num_disp - 1;
  for (int i = 0; i < k.nc; ++i) {
    VB acc = {};
    for (int b = 0; b < 8; ++b) acc += PopCount8(LoadB(rp + b * k.rs + i * VW) ^ lb[b]);
    if (masked) {
      const int lo = std::clamp(klo - i * VW, 0, VW), hi = std::clamp(khi - i * VW + 1, 0, VW);
      const VB inside = reinterpret_cast<VB>(k.iota >= SplatB(lo)) & reinterpret_cast<VB>(k.iota < SplatB(hi));
      acc = (acc & inside) | (SplatB(kernels::kMaxCensusCost) & ~inside);
    }
    StoreB(out + i * VW, acc);
  }
}
// One SGM step: out = C + min(prev, prev(k -+ 1) + P1, pm + p2) - pm, padding lanes = big.
// `prev` and `out` may be the same buffer. Returns min(out).
template <int NC>
NRSLAM_AI int StepK(const VertConsts<NC>& k, const std::uint8_t* prev, const std::uint8_t* cost, std::uint8_t* out,
                    int pm, int p2) {
  const VB jump = SplatB(pm + p2), pmv = SplatB(pm);
  VB vmin = k.bigv, before = k.bigv, a = LoadB(prev);
  for (int i = 0; i < k.nc; ++i) {
    const VB after = i + 1 < k.nc ? LoadB(prev + (i + 1) * VW) : k.bigv;
    const VB t = MinB(MinB(a, MinB(ShiftUp(before, a), ShiftDown(a, after)) + k.p1v), jump);
    VB l = LoadB(cost + i * VW) + (t - pmv);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    StoreB(out + i * VW, l);
    vmin = MinB(vmin, l);
    before = a;
    a = after;
  }
  return HMinB(vmin);
}
// The first step of a path: out = C, padding lanes = big.
template <int NC>
NRSLAM_AI int StepStartK(const VertConsts<NC>& k, const std::uint8_t* cost, std::uint8_t* out) {
  VB vmin = k.bigv;
  for (int i = 0; i < k.nc; ++i) {
    VB l = LoadB(cost + i * VW);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    StoreB(out + i * VW, l);
    vmin = MinB(vmin, l);
  }
  return HMinB(vmin);
}

// Pass 1: bottom-up path over all rows for columns [xa, xb), keeping checkpoints: the path state
// of the rows of block b is written in place into checkpoint b (the rows of a block one after the
// other, the first of them from checkpoint b + 1), so that the state of the block's top row
// stays there; no copies.
template <int NC>
void BottomUpCheckpointsT(const Frame& fr, int xa, int xb, std::uint8_t* cost_tmp) {
  const VertConsts<NC> k(fr);
  std::uint8_t* const ckpt = fr.b->ckpt;
  int* const ckpt_pm = fr.b->ckpt_pm;
  constexpr int kTmp = NC > 0 ? NC * VW : 1;
  for (int y = k.h - 1; y >= 0; --y) {
    const std::uint8_t* grey = k.Grey(y);
    const std::uint8_t* grey_below = grey + k.pitch;
    const int blk = y / k.block_rows;
    std::uint8_t* const cur = ckpt + static_cast<std::size_t>(blk) * k.w * k.dv;
    int* const cur_pm = ckpt_pm + static_cast<std::size_t>(blk) * k.w;
    const bool enter = y < k.h - 1 && (y + 1) % k.block_rows == 0;  // last row of block blk, below it blk + 1
    const std::uint8_t* const prev = enter ? cur + static_cast<std::size_t>(k.w) * k.dv : cur;
    const int* const prev_pm = enter ? cur_pm + k.w : cur_pm;
    for (int x = xa; x < xb; ++x) {
      std::uint8_t* out = cur + static_cast<std::size_t>(x) * k.dv;
      alignas(64) std::uint8_t ctmp[kTmp];  // in registers when NC is known
      std::uint8_t* c = NC > 0 ? ctmp : cost_tmp;
      CostK<NC>(k, x, y, c);
      if (y == k.h - 1)
        cur_pm[x] = StepStartK<NC>(k, c, out);
      else
        cur_pm[x] = StepK<NC>(k, prev + static_cast<std::size_t>(x) * k.dv, c, out, prev_pm[x],
                              k.P2(grey[x], grey_below[x]));
    }
  }
}

// Pass 2a: block rows [y0, y1), columns [xa, xb): costs, bottom-up (from the checkpoint of the
// next block) and top-down paths into the block buffers. part = kVertAll, or kVertCostBu (costs and
// bottom-up only: needs no other block's result) or kVertTd (top-down only, after kVertCostBu:
// needs the previous block's top-down state).
template <int NC>
void BlockVerticalT(const Frame& fr, int blk, int y0, int y1, int xa, int xb, int part) {
  const VertConsts<NC> k(fr);
  const FastBuffers& b = *fr.b;
  std::uint8_t* const blk_cost = b.blk_cost;
  std::uint8_t* const blk_bu = b.blk_bu;
  std::uint8_t* const blk_td = b.blk_td;
  int* const bu_pm = b.bu_pm;
  int* const td_pm = b.td_pm;
  const std::uint8_t* const td_prev = b.td_prev;
  const std::uint8_t* const ckpt_next = b.ckpt + static_cast<std::size_t>(blk + 1) * k.w * k.dv;
  const int* const ckpt_pm_next = b.ckpt_pm + static_cast<std::size_t>(blk + 1) * k.w;
  const std::size_t dv = k.dv;
  const int w = k.w;
  auto at = [&](std::uint8_t* base, int y, int x) { return base + (static_cast<std::size_t>(y - y0) * w + x) * dv; };
  const bool last_block = y1 == k.h;
  for (int y = y1 - 1; y >= y0 && part != kVertTd; --y) {
    const std::uint8_t* grey = k.Grey(y);
    const std::uint8_t* grey_below = grey + k.pitch;
    for (int x = xa; x < xb; ++x) {
      std::uint8_t* c = at(blk_cost, y, x);
      CostK<NC>(k, x, y, c);
      std::uint8_t* out = at(blk_bu, y, x);
      if (last_block && y == y1 - 1) {
        bu_pm[x] = StepStartK<NC>(k, c, out);
      } else {
        const bool first = y == y1 - 1;
        const std::uint8_t* prev = first ? ckpt_next + static_cast<std::size_t>(x) * dv : at(blk_bu, y + 1, x);
        const int pm = first ? ckpt_pm_next[x] : bu_pm[x];
        bu_pm[x] = StepK<NC>(k, prev, c, out, pm, k.P2(grey[x], grey_below[x]));
      }
    }
  }
  for (int y = y0; y < y1 && part != kVertCostBu; ++y) {
    const std::uint8_t* grey = k.Grey(y);
    const std::uint8_t* grey_above = grey - k.pitch;
    for (int x = xa; x < xb; ++x) {
      const std::uint8_t* c = at(blk_cost, y, x);
      std::uint8_t* out = at(blk_td, y, x);
      if (y == 0) {
        td_pm[x] = StepStartK<NC>(k, c, out);
      } else {
        const std::uint8_t* prev = y == y0 ? td_prev + static_cast<std::size_t>(x) * dv : at(blk_td, y - 1, x);
        td_pm[x] = StepK<NC>(k, prev, c, out, td_pm[x], k.P2(grey[x], grey_above[x]));
      }
    }
  }
}

// Pass 2b, one row: state of its horizontal paths and decisions.
template <int NC>
struct RowState {
  static constexpr int kCap = NC > 0 ? NC : kMaxChunks;
  VS win_cost[2 * kCap];     // right-view window (RowLeftToRight), dv lanes
  VS win_k[2 * kCap];
  alignas(64) std::uint16_t sum[2][kCap * VW];  // 4-path sums of pixels x (x & 1) and x - 1
  int c1[2] = {0, 0};                            // their minima
  int y = 0;
  const std::uint8_t* cost = nullptr;  // block buffers of the row
  const std::uint8_t* td = nullptr;
  const std::uint8_t* bu = nullptr;
  const std::uint8_t* grey = nullptr;  // padded left image at (0, y)
  RowBuffers* s = nullptr;
  std::uint8_t* rl = nullptr;          // s->rl
};

// Invariants of the row pass (see VertConsts).
template <int NC>
struct RowConsts : VertConsts<NC> {
  static constexpr int kCap = NC > 0 ? NC : kMaxChunks;
  VH padh[2 * kCap];  // 0xFFFF on padding lanes
  VS lane_idx;
  kernels::StereoParams p;
  explicit RowConsts(const Frame& fr) : VertConsts<NC>(fr), p(*fr.p) {
    std::memcpy(padh, fr.g->pad16, sizeof(VH) * 2 * this->nc);
    std::memcpy(&lane_idx, fr.g->iota16, sizeof(lane_idx));
  }
};

// One SGM step on a path state held in `st` (registers when NC is known): st = C + min(st,
// st(k -+ 1) + P1, pm + p2) - pm, padding lanes = big. Returns min(st).
template <int NC>
NRSLAM_AI int StepReg(const VertConsts<NC>& k, VB* st, const std::uint8_t* cost, int pm, int p2) {
  const VB jump = SplatB(pm + p2), pmv = SplatB(pm);
  VB vmin = k.bigv, before = k.bigv, a = st[0];
  for (int i = 0; i < k.nc; ++i) {
    const VB after = i + 1 < k.nc ? st[i + 1] : k.bigv;
    const VB t = MinB(MinB(a, MinB(ShiftUp(before, a), ShiftDown(a, after)) + k.p1v), jump);
    VB l = LoadB(cost + i * VW) + (t - pmv);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    st[i] = l;
    vmin = MinB(vmin, l);
    before = a;
    a = after;
  }
  return HMinB(vmin);
}
template <int NC>
NRSLAM_AI int StepStartReg(const VertConsts<NC>& k, VB* st, const std::uint8_t* cost) {
  VB vmin = k.bigv;
  for (int i = 0; i < k.nc; ++i) {
    VB l = LoadB(cost + i * VW);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    st[i] = l;
    vmin = MinB(vmin, l);
  }
  return HMinB(vmin);
}

// StepReg with the previous minimum in every lane of `pmv` (pm <= 62, so pm + p2 < 255 in a
// byte); returns the new minimum in every lane. The chain from one step to the next (the
// minimum) stays in vector registers.
template <int NC>
NRSLAM_AI VB StepRegV(const VertConsts<NC>& k, VB* st, const std::uint8_t* cost, VB pmv, int p2) {
  const VB jump = pmv + SplatB(p2);
  VB vmin = k.bigv, before = k.bigv, a = st[0];
  for (int i = 0; i < k.nc; ++i) {
    const VB after = i + 1 < k.nc ? st[i + 1] : k.bigv;
    const VB t = MinB(MinB(a, MinB(ShiftUp(before, a), ShiftDown(a, after)) + k.p1v), jump);
    VB l = LoadB(cost + i * VW) + (t - pmv);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    st[i] = l;
    vmin = i == 0 ? l : MinB(vmin, l);
    before = a;
    a = after;
  }
  return BMinB(vmin);
}
template <int NC>
NRSLAM_AI VB StepStartRegV(const VertConsts<NC>& k, VB* st, const std::uint8_t* cost) {
  VB vmin = k.bigv;
  for (int i = 0; i < k.nc; ++i) {
    VB l = LoadB(cost + i * VW);
    if (i + 1 == k.nc && k.pad8) l = (l & k.keep) | k.padbig;
    st[i] = l;
    vmin = i == 0 ? l : MinB(vmin, l);
  }
  return BMinB(vmin);
}

// Right-to-left path at pixel x (state `st`, minimum `pmv`), its costs kept (8 bits) for the
// left-to-right pass.
template <int NC>
NRSLAM_AI void RowRightToLeft(const RowConsts<NC>& k, const RowState<NC>& r, VB* st, VB& pmv, int x) {
  const std::uint8_t* c = r.cost + x * k.dv;
  if (x == k.w - 1)
    pmv = StepStartRegV<NC>(k, st, c);
  else
    pmv = StepRegV<NC>(k, st, c, pmv, k.P2(r.grey[x], r.grey[x + 1]));
  std::uint8_t* rl = r.rl + x * k.dv;
  for (int i = 0; i < k.nc; ++i) StoreB(rl + i * VW, st[i]);
}

// Left-to-right path at pixel x and the complete sum (kept in r.sum[x & 1] for RowDecide, which
// runs one pixel behind, so that the two independent chains overlap).
template <int NC>
NRSLAM_AI void RowLeftToRight(const RowConsts<NC>& k, RowState<NC>& r, VB* st, VB& pmv, int x) {
  const std::size_t dv = k.dv;
  constexpr int HW = VW / 2;
  const VH big16 = SplatH(0xFFFF);
  const std::uint8_t* c = r.cost + x * dv;
  if (x == 0)
    pmv = StepStartRegV<NC>(k, st, c);
  else
    pmv = StepRegV<NC>(k, st, c, pmv, k.P2(r.grey[x], r.grey[x - 1]));
  // The 4-path sum of pixel x; padding lanes 0xFFFF, so that no minimum below picks them.
  std::uint16_t* sx = r.sum[x & 1];
  VH vm = big16;
  {
    const std::uint8_t* td = r.td + x * dv;
    const std::uint8_t* bu = r.bu + x * dv;
    const std::uint8_t* rl = r.rl + x * dv;
    for (int i = 0; i < k.nc; ++i) {
      const VB cc = st[i];
      VH lo = (LoadWiden(td + i * VW) + LoadWiden(bu + i * VW)) + (LoadWiden(rl + i * VW) + WidenLo(cc));
      VH hi = (LoadWiden(td + i * VW + HW) + LoadWiden(bu + i * VW + HW)) + (LoadWiden(rl + i * VW + HW) + WidenHi(cc));
      if (i + 1 == k.nc && k.pad8) {  // padding lanes only in the last vector
        lo |= k.padh[2 * i];
        hi |= k.padh[2 * i + 1];
      }
      StoreH(sx + i * VW, lo);
      StoreH(sx + i * VW + HW, hi);
      vm = MinH(vm, MinH(lo, hi));
    }
  }
  r.c1[x & 1] = HMinH(vm);
}

// The winner of pixel x (stored for FinishRowValues) and the right-view window.
template <int NC>
NRSLAM_AI void RowDecide(const RowConsts<NC>& k, RowState<NC>& r, int x) {
  const std::size_t dv = k.dv;
  constexpr int HW = VW / 2;
  const VS lane_idx = k.lane_idx;
  const VH big16 = SplatH(0xFFFF);
  const int w = k.w;
  const int nh = k.nc * 2;  // 16-bit vectors per pixel
  const std::uint16_t* sx = r.sum[x & 1];
  const int c1 = r.c1[x & 1];
  // First index of c1 (branch-free with AVX-512 masks), then the minimum c2 more than one index
  // away from it (lanes best - 1 .. best + 1 excluded: (k - (best - 1)) as uint16 <= 2).
  int best = 0;
  VH vm2 = big16;
#if NRSLAM_LEVEL == 2
  {
    const __m512i target = _mm512_set1_epi16(static_cast<short>(c1));
    // Two 32-lane masks in one 64-bit mask (nh is even): one bit scan per 64 disparities.
    for (int j = nh - 2; j >= 0; j -= 2) {
      const __mmask64 m = _mm512_kunpackd(
          _mm512_cmpeq_epi16_mask(reinterpret_cast<__m512i>(LoadH(sx + (j + 1) * HW)), target),
          _mm512_cmpeq_epi16_mask(reinterpret_cast<__m512i>(LoadH(sx + j * HW)), target));
      const std::uint64_t mm = _cvtmask64_u64(m);
      best = mm != 0 ? j * HW + __builtin_ctzll(mm) : best;
    }
    const __m512i lo = _mm512_set1_epi16(static_cast<short>(best - 1)), two = _mm512_set1_epi16(2);
    const __m512i ones = _mm512_set1_epi16(-1), idx0 = reinterpret_cast<__m512i>(lane_idx);
    __m512i acc = ones;
    for (int j = 0; j < nh; ++j) {
      const __m512i idx = _mm512_add_epi16(idx0, _mm512_set1_epi16(static_cast<short>(j * HW)));
      const __mmask32 keep = _mm512_cmpgt_epu16_mask(_mm512_sub_epi16(idx, lo), two);  // not best - 1 .. best + 1
      acc = _mm512_mask_min_epu16(acc, keep, acc, reinterpret_cast<__m512i>(LoadH(sx + j * HW)));
    }
    vm2 = reinterpret_cast<VH>(acc);
  }
#else
  {
    const VH target = SplatH(c1);
    for (int j = 0; j < nh; ++j) {
      const VH eq = reinterpret_cast<VH>(LoadH(sx + j * HW) == target);
#if NRSLAM_LEVEL == 1
      const unsigned m = static_cast<unsigned>(_mm256_movemask_epi8(reinterpret_cast<__m256i>(eq)));
      if (m != 0) {
        best = j * HW + __builtin_ctz(m) / 2;
        break;
      }
#else
      if (AnyH(eq)) {
        best = j * HW;
        while (sx[best] != c1) ++best;
        break;
      }
#endif
    }
  }
  {
    const VH lo = SplatH(best - 1);
    const VH idx0 = reinterpret_cast<VH>(lane_idx);
    for (int j = 0; j < nh; ++j) {
      const VH excl = reinterpret_cast<VH>((idx0 + static_cast<std::uint16_t>(j * HW)) - lo <= 2);
      vm2 = MinH(vm2, LoadH(sx + j * HW) | excl);
    }
  }
#endif
  {
    // The winner's values, decided per row by FinishRow (vectors); cm/cp are read only for an
    // inner best (any value otherwise).
    std::int32_t* wv = r.s->wv;
    const std::size_t ws = r.s->wv_stride;
    wv[x] = best;
    wv[ws + x] = c1;
    wv[2 * ws + x] = HMinH(vm2);  // 0xFFFF: none
    wv[3 * ws + x] = sx[best > 0 ? best - 1 : 0];
    wv[4 * ws + x] = sx[best + 1 < static_cast<int>(dv) ? best + 1 : best];
  }
  // Right view: left pixel x at index k matches right pixel xr = x - min_disp - k, i.e. j =
  // (w - 1) - xr = j0 + k. A window of num_disp slots, slot k = lineage j0 + k, holds the
  // running first minimum over k (ascending x is ascending k within a lineage); moving to x + 1
  // shifts every lineage up one slot and evicts slot num_disp - 1, whose minimum is then final.
  // Slots of lineages outside the image (j < 0 or j >= w) and padding slots are never read out.
  const int nd = k.num_disp;
  const int j0 = (w - 1) - x + k.min_disp;
  VS* wc = r.win_cost;
  VS* wk = r.win_k;
  const VS fresh_c = VS{} + static_cast<std::int16_t>(0x7FFF), fresh_k = VS{} + static_cast<std::int16_t>(-1);
  if (x == 0) {
    for (int j = 0; j < nh; ++j) {
      wc[j] = fresh_c;
      wk[j] = fresh_k;
    }
  } else {
    const int jev = j0 + 1 + (nd - 1);  // lineage of slot num_disp - 1 at x - 1
    if (jev >= 0 && jev < w) r.s->rk[jev] = wk[(nd - 1) / HW][(nd - 1) % HW];
    VS bc = fresh_c, bk = fresh_k;
    for (int j = 0; j < nh; ++j) {
      const VS ac = wc[j], ak = wk[j];
      wc[j] = ShiftUpS(bc, ac);
      wk[j] = ShiftUpS(bk, ak);
      bc = ac;
      bk = ak;
    }
  }
  for (int j = 0; j < nh; ++j) {
    const VS sv = reinterpret_cast<VS>(LoadH(sx + j * HW));
    const VS upd = sv < wc[j];
    wc[j] = upd ? sv : wc[j];
    wk[j] = upd ? lane_idx + static_cast<std::int16_t>(j * HW) : wk[j];
  }
  if (x == w - 1)
    for (int kk = 0; kk < nd; ++kk)
      if (j0 + kk >= 0 && j0 + kk < w) r.s->rk[j0 + kk] = wk[kk / HW][kk % HW];
}

typedef float VF __attribute__((vector_size(VW)));
typedef std::int32_t VI __attribute__((vector_size(VW)));

// kernels::WtaFromValues for VW / 4 pixels at a time (the same float operations in the same
// order, so the same bits): disparity, confidence and uniqueness (-1 / 0) of the row from the
// stored winners.
NRSLAM_AI void FinishRowValues(const kernels::StereoParams& p, RowBuffers* s, int w, float* disp, float* conf,
                               std::int32_t* uniq) {
  constexpr int FL = VW / 4;
  const std::size_t ws = s->wv_stride;
  const std::int32_t* wv = s->wv;
  const VI none = VI{} + 0xFFFF;
  for (int x = 0; x < w; x += FL) {  // the arrays are padded to a multiple of FL
    VI best, c1, m2, cm, cp;
    std::memcpy(&best, wv + x, sizeof(VI));
    std::memcpy(&c1, wv + ws + x, sizeof(VI));
    std::memcpy(&m2, wv + 2 * ws + x, sizeof(VI));
    std::memcpy(&cm, wv + 3 * ws + x, sizeof(VI));
    std::memcpy(&cp, wv + 4 * ws + x, sizeof(VI));
    const VI has2 = m2 != none;
    const VI unique = ~has2 | (m2 * (100 - p.uniqueness) >= c1 * 100);
    const VF c2f = __builtin_convertvector(m2, VF);
    const VF q = __builtin_convertvector(m2 - c1, VF) / c2f;
    const VF zero = VF{} + 0.0f, one = VF{} + 1.0f, half = VF{} + 0.5f, mhalf = VF{} - 0.5f;
    const VF confv = has2 ? (m2 > 0 ? q : zero) : one;
    VF off = zero;
    const VI inner = (best > 0) & (best + 1 < p.num_disp);
    if (p.subpixel == 1) {
      const VI den = cm - 2 * c1 + cp;
      VF o = __builtin_convertvector(cm - cp, VF) / __builtin_convertvector(2 * den, VF);
      o = o < mhalf ? mhalf : (o > half ? half : o);
      off = (inner & (den > 0)) ? o : zero;
    } else if (p.subpixel == 2) {
      const VI den = cm > cp ? cm - c1 : cp - c1;
      VF o = half * __builtin_convertvector(cm - cp, VF) / __builtin_convertvector(den, VF);
      o = o < mhalf ? mhalf : (o > half ? half : o);
      off = (inner & (den > 0)) ? o : zero;
    }
    const VF d = __builtin_convertvector(best + p.min_disp, VF) + off;
    std::memcpy(disp + x, &d, sizeof(VF));
    std::memcpy(conf + x, &confv, sizeof(VF));
    std::memcpy(uniq + x, &unique, sizeof(VI));
  }
}

#if NRSLAM_LEVEL >= 1
// VW / 4 bytes at p, widened to 32 bits.
NRSLAM_AI VI LoadWiden32(const std::uint8_t* p) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VI>(_mm512_cvtepu8_epi32(_mm_loadu_si128(reinterpret_cast<const __m128i*>(p))));
#else
  return reinterpret_cast<VI>(_mm256_cvtepu8_epi32(_mm_loadl_epi64(reinterpret_cast<const __m128i*>(p))));
#endif
}
// 32-bit gather of base[idx] (every index in range).
NRSLAM_AI VI GatherI32(const std::int32_t* base, VI idx) {
#if NRSLAM_LEVEL == 2
  return reinterpret_cast<VI>(_mm512_i32gather_epi32(reinterpret_cast<__m512i>(idx), base, 4));
#else
  return reinterpret_cast<VI>(
      _mm256_i32gather_epi32(reinterpret_cast<const int*>(base), reinterpret_cast<__m256i>(idx), 4));
#endif
}
#endif

// Right-view entry of right pixel xr: its disparity index (-1 = none), or kRightRejected where
// the right image is saturated (kernels::FinalizePixel's two reads of the right pixel in one).
constexpr std::int32_t kRightRejected = std::numeric_limits<std::int32_t>::min();
struct RightCombined {
  const std::int32_t* comb;
  int operator()(int xr) const { return comb[xr]; }  // read only where not saturated
};

// kernels::FinalizePixel for every pixel of a row (the same decisions: float operations in the
// same order), VW / 4 pixels at a time with a gather of the right-view entries; the output row.
NRSLAM_AI void FinalizeRow(const kernels::StereoParams& p, const RowBuffers* s, int w, const std::uint8_t* flags,
                           const std::int32_t* comb, float* out_d, float* out_c, std::uint8_t* out_v) {
  int x = 0;
#if NRSLAM_LEVEL >= 1
  constexpr int FL = VW / 4;
  typedef std::uint8_t VB4 __attribute__((vector_size(FL)));
  VI lane;
  for (int l = 0; l < FL; ++l) lane[l] = l;
  const VF nan = VF{} + std::numeric_limits<float>::quiet_NaN(), zero = VF{} + 0.0f;
  const VF lr_max = VF{} + static_cast<float>(p.lr_max_diff);
  for (; x + FL <= w; x += FL) {
    VF d, c;
    VI u;
    std::memcpy(&d, s->disp + x, sizeof(VF));
    std::memcpy(&c, s->conf + x, sizeof(VF));
    std::memcpy(&u, s->uniq + x, sizeof(VI));
    const VI f = LoadWiden32(flags + x);
    VI ok = (u != 0) & ((f & kernels::kFlagLeftMask) == 0);
    const VF xrf = __builtin_convertvector(lane + x, VF) - d;
    const VI xr = __builtin_convertvector(xrf + 0.5f + 2048.0f, VI) - 2048;
    const VI inside = (xr >= 0) & (xr < w);
    const VI g = GatherI32(comb, inside ? xr : VI{});
    ok &= ~(inside & (g == kRightRejected));
    if (p.lr_check) {
      const VF dr = __builtin_convertvector((g < 0 ? VI{} : g) + p.min_disp, VF);
      const VF diff = d - dr;
      const VF ad = diff < 0.0f ? -diff : diff;
      ok &= inside & (g >= 0) & (ad <= lr_max);
    }
    const VF od = ok ? d : nan, oc = ok ? c : zero;
    const VB4 ov = __builtin_convertvector(ok & 255, VB4);
    std::memcpy(out_d + x, &od, sizeof(VF));
    std::memcpy(out_c + x, &oc, sizeof(VF));
    std::memcpy(out_v + x, &ov, sizeof(VB4));
  }
#endif
  for (; x < w; ++x) {
    kernels::WtaResult wr;
    wr.disparity = s->disp[x];
    wr.confidence = s->conf[x];
    wr.best = s->wv[x];
    wr.unique = s->uniq[x] != 0;
    const bool ok = kernels::FinalizePixelWith(wr, x, flags, RightCombined{comb}, p);
    out_d[x] = ok ? wr.disparity : std::numeric_limits<float>::quiet_NaN();
    out_c[x] = ok ? wr.confidence : 0.0f;
    out_v[x] = ok ? 255 : 0;
  }
}

// Pass 2b: rows [ya, ya + R) of the block [y0, ...): horizontal paths, sum, winner-take-all,
// right view, decision. The R rows are interleaved so that their dependency chains overlap
// (4 rows for the right-to-left paths alone were slower: register spills).
template <int NC, int R>
void BlockRowsT(const Frame& fr, int y0, int ya, RowBuffers* const* bufs) {
  const RowConsts<NC> k(fr);
  const FastBuffers& b = *fr.b;
  const int w = k.w;
  RowState<NC> rs[R];
  for (int i = 0; i < R; ++i) {
    const std::size_t rbase = static_cast<std::size_t>(ya + i - y0) * w;
    rs[i].y = ya + i;
    rs[i].cost = b.blk_cost + rbase * k.dv;
    rs[i].td = b.blk_td + rbase * k.dv;
    rs[i].bu = b.blk_bu + rbase * k.dv;
    rs[i].grey = k.Grey(ya + i);
    rs[i].s = bufs[i];
    rs[i].rl = bufs[i]->rl;
    std::fill(bufs[i]->rk, bufs[i]->rk + w, static_cast<std::int16_t>(-1));
  }
  // The horizontal path states and minima of the R rows, local (registers when NC is known).
  VB path[R][RowState<NC>::kCap];
  VB pmv[R];
  for (int x = w - 1; x >= 0; --x)
#pragma GCC unroll 2
    for (int i = 0; i < R; ++i) RowRightToLeft<NC>(k, rs[i], path[i], pmv[i], x);
  for (int x = 0; x < w; ++x)
#pragma GCC unroll 2
    for (int i = 0; i < R; ++i) {
      RowLeftToRight<NC>(k, rs[i], path[i], pmv[i], x);
      if (x > 0) RowDecide<NC>(k, rs[i], x - 1);
    }
  for (int i = 0; i < R; ++i) RowDecide<NC>(k, rs[i], w - 1);
  const kernels::StereoParams& p = k.p;
  for (int i = 0; i < R; ++i) {
    RowBuffers* s = bufs[i];
    const std::size_t row = static_cast<std::size_t>(ya + i) * w;
    const std::uint8_t* flags = b.flags + row;
    const std::int16_t* rk = s->rk;
    std::int32_t* comb = s->comb;
    for (int xr = 0; xr < w; ++xr)
      comb[xr] = (flags[xr] & kernels::kFlagRightSaturated) != 0 ? kRightRejected : rk[(w - 1) - xr];
    FinishRowValues(p, s, w, s->disp, s->conf, s->uniq);
    FinalizeRow(p, s, w, flags, comb, fr.f->out_disparity + row, fr.f->out_confidence + row, fr.f->out_valid + row);
  }
}

// Rows [ya, yb) of the block starting at y0, two at a time.
template <int NC>
void BlockRowsN(const Frame& fr, int y0, int ya, int yb, RowBuffers* const* bufs) {
  int y = ya;
  for (; y + 2 <= yb; y += 2) BlockRowsT<NC, 2>(fr, y0, y, bufs);
  if (y < yb) BlockRowsT<NC, 1>(fr, y0, y, bufs);
}

// Entry points: the vector count per pixel as a compile-time constant where it is small.
#define NRSLAM_STEREO_DISPATCH_NC(call) \
  switch (fr.g->nc) {                   \
    case 1: call(1); break;             \
    case 2: call(2); break;             \
    case 3: call(3); break;             \
    case 4: call(4); break;             \
    default: call(0); break;            \
  }
void BottomUpCheckpoints(const Frame& fr, int xa, int xb, std::uint8_t* cost_tmp) {
#define NRSLAM_CALL(n) BottomUpCheckpointsT<n>(fr, xa, xb, cost_tmp)
  NRSLAM_STEREO_DISPATCH_NC(NRSLAM_CALL)
#undef NRSLAM_CALL
}
void BlockVertical(const Frame& fr, int blk, int y0, int y1, int xa, int xb, int part) {
#define NRSLAM_CALL(n) BlockVerticalT<n>(fr, blk, y0, y1, xa, xb, part)
  NRSLAM_STEREO_DISPATCH_NC(NRSLAM_CALL)
#undef NRSLAM_CALL
}
void BlockRows(const Frame& fr, int y0, int ya, int yb, RowBuffers* const* bufs) {
#define NRSLAM_CALL(n) BlockRowsN<n>(fr, y0, ya, yb, bufs)
  NRSLAM_STEREO_DISPATCH_NC(NRSLAM_CALL)
#undef NRSLAM_CALL
}
#undef NRSLAM_STEREO_DISPATCH_NC

#undef NRSLAM_AI
