// Row kernels of the CPU template map (src/backends/cpu/mosaic_cpu.cpp), included once per
// instruction set (a namespace each, under `#pragma GCC target`). Each output element is computed by
// the same floating-point operations in the same order as the element functions of
// kernels/mosaic_kernels.hpp (no FMA is enabled, so none is contracted): bit-identical to them on
// every instruction set. `flatten` inlines the element functions into the target's code.
//
// Expects: AtomicMin, kernels::*, <algorithm>.

#define NRSLAM_MOSAIC_ROWS_FN __attribute__((flatten)) static

constexpr int kPrefetchAhead = 16;  // pixels
constexpr int kBlurBlock = 32;      // floats per register-blocked run of a blur

// kernels::BlurAt, horizontal, rows [y0, y1): the interior pixels of a row as loops over its floats
// (C per pixel), one tap at a time (acc = in w_0, then acc + w_j in[-j], acc + w_j in[+j], then
// acc * inv_mass: BlurAt's operations in BlurAt's order); the border pixels by BlurAt itself.
template <typename T, int C>
NRSLAM_MOSAIC_ROWS_FN void BlurRowsH(const kernels::BlurKernel& k, const T* in, T* out, int w, int h, int y0, int y1) {
  const int R = k.radius;
  const int xi0 = std::min(R, w), xi1 = std::max(xi0, w - R);  // interior [xi0, xi1)
  const float w0 = k.w[0], inv = k.inv_mass;
  for (int y = y0; y < y1; ++y) {
    const float* __restrict r = reinterpret_cast<const float*>(in + static_cast<std::size_t>(y) * w);
    float* __restrict o = reinterpret_cast<float*>(out + static_cast<std::size_t>(y) * w);
    for (int x = 0; x < xi0; ++x) out[y * w + x] = kernels::BlurAt(k, in, w, h, y * w + x, true);
    for (int x = xi1; x < w; ++x) out[y * w + x] = kernels::BlurAt(k, in, w, h, y * w + x, true);
    if (xi1 <= xi0) continue;
    const int e0 = xi0 * C, e1 = xi1 * C;
    int e = e0;
    for (; e + kBlurBlock <= e1; e += kBlurBlock) {  // kBlurBlock accumulators kept in registers
      float acc[kBlurBlock];
      for (int t = 0; t < kBlurBlock; ++t) acc[t] = r[e + t] * w0;
      for (int j = 1; j <= R; ++j) {
        const float wj = k.w[j];
        const float* __restrict lo = r + e - j * C;
        const float* __restrict hi = r + e + j * C;
        for (int t = 0; t < kBlurBlock; ++t) {
          acc[t] = acc[t] + wj * lo[t];
          acc[t] = acc[t] + wj * hi[t];
        }
      }
      for (int t = 0; t < kBlurBlock; ++t) o[e + t] = acc[t] * inv;
    }
    if (e == e1) continue;
    const int et = e;
    for (e = et; e < e1; ++e) o[e] = r[e] * w0;
    for (int j = 1; j <= R; ++j) {
      const float wj = k.w[j];
      const int off = j * C;
      for (e = et; e < e1; ++e) {
        float acc = o[e];
        acc = acc + wj * r[e - off];
        acc = acc + wj * r[e + off];
        o[e] = acc;
      }
    }
    for (e = et; e < e1; ++e) o[e] = o[e] * inv;
  }
}

// kernels::BlurAt, vertical, rows [y0, y1) over the rows' floats (W = w C per row). Interior rows:
// as BlurRowsH; border rows: BlurAt's renormalised sum (acc = 0, + w_|j| in[j] over the rows
// inside, * (1 / mass)).
NRSLAM_MOSAIC_ROWS_FN void BlurRowsV(const kernels::BlurKernel& k, const float* in, float* out, std::size_t W, int h,
                                     int y0, int y1) {
  const int R = k.radius;
  const float w0 = k.w[0], inv = k.inv_mass;
  for (int y = y0; y < y1; ++y) {
    const float* __restrict c = in + y * W;
    float* __restrict o = out + y * W;
    if (y - R >= 0 && y + R < h) {
      std::size_t e = 0;
      for (; e + kBlurBlock <= W; e += kBlurBlock) {  // kBlurBlock accumulators kept in registers
        float acc[kBlurBlock];
        for (int t = 0; t < kBlurBlock; ++t) acc[t] = c[e + t] * w0;
        for (int j = 1; j <= R; ++j) {
          const float wj = k.w[j];
          const float* __restrict up = c + e - j * W;
          const float* __restrict dn = c + e + j * W;
          for (int t = 0; t < kBlurBlock; ++t) {
            acc[t] = acc[t] + wj * up[t];
            acc[t] = acc[t] + wj * dn[t];
          }
        }
        for (int t = 0; t < kBlurBlock; ++t) o[e + t] = acc[t] * inv;
      }
      const std::size_t et = e;
      for (e = et; e < W; ++e) o[e] = c[e] * w0;
      for (int j = 1; j <= R; ++j) {
        const float wj = k.w[j];
        const float* __restrict up = c - j * W;
        const float* __restrict dn = c + j * W;
        for (e = et; e < W; ++e) {
          float acc = o[e];
          acc = acc + wj * up[e];
          acc = acc + wj * dn[e];
          o[e] = acc;
        }
      }
      for (e = et; e < W; ++e) o[e] = o[e] * inv;
      continue;
    }
    for (std::size_t e = 0; e < W; ++e) o[e] = 0.f;
    float mass = 0;
    for (int j = -R; j <= R; ++j) {
      const int cc = y + j;
      if (cc < 0 || cc >= h) continue;
      const float wt = k.w[j < 0 ? -j : j];
      const float* __restrict src = in + cc * W;
      for (std::size_t e = 0; e < W; ++e) o[e] = o[e] + wt * src[e];
      mass += wt;
    }
    const float s = 1.f / mass;
    for (std::size_t e = 0; e < W; ++e) o[e] = o[e] * s;
  }
}

NRSLAM_MOSAIC_ROWS_FN void BlurRowsH1(const kernels::BlurKernel& k, const float* in, float* out, int w, int h, int y0,
                                      int y1) {
  BlurRowsH<float, 1>(k, in, out, w, h, y0, y1);
}
NRSLAM_MOSAIC_ROWS_FN void BlurRowsH3(const kernels::BlurKernel& k, const Float3* in, Float3* out, int w, int h, int y0,
                                      int y1) {
  BlurRowsH<Float3, 3>(k, in, out, w, h, y0, y1);
}

// kernels::SplitBands over the floats of elements [i0, i1): B_0 = I - L_0, B_1 = L_0 - L_1 (L_1 stays).
NRSLAM_MOSAIC_ROWS_FN void SplitRange(const Float3* img, Float3* l0_to_b1, const Float3* l1, Float3* b0, std::size_t i0,
                                      std::size_t i1) {
  const float* __restrict I = reinterpret_cast<const float*>(img);
  float* __restrict L0 = reinterpret_cast<float*>(l0_to_b1);
  const float* __restrict L1 = reinterpret_cast<const float*>(l1);
  float* __restrict B0 = reinterpret_cast<float*>(b0);
  for (std::size_t e = 3 * i0; e < 3 * i1; ++e) {
    const float l = L0[e];
    B0[e] = I[e] - l;
    L0[e] = l - L1[e];
  }
}

// kernels::PrepPixelAt, rows [y0, y1), with (px - cx) / fx and (py - cy) / fy from tables.
struct PrepTableQ {
  const float* tx;
  const float* ty;
  float qx(int px) const { return tx[px]; }
  float qy(int py) const { return ty[py]; }
};
NRSLAM_MOSAIC_ROWS_FN void PrepRows(const kernels::PrepArgs& a, const float* qx, const float* qy, int y0, int y1) {
  const PrepTableQ q{qx, qy};
  for (int y = y0; y < y1; ++y)
    for (int x = 0; x < a.K.w; ++x) kernels::PrepPixelAtQ(a, x, y, q);
}

// Projects points [i0, i1) into the z-buffer: the keys of a block first (prefetching their
// pixels), then the atomic minima. Returns the number projected.
NRSLAM_MOSAIC_ROWS_FN std::size_t ProjectRange(const kernels::IntegrateArgs& a, std::size_t i0, std::size_t i1) {
  constexpr int kBlock = 64;
  std::uint64_t keys[kBlock];
  int pix[kBlock];
  std::size_t projected = 0;
  for (std::size_t b = i0; b < i1; b += kBlock) {
    const int m = static_cast<int>(std::min<std::size_t>(kBlock, i1 - b));
    int c = 0;
    for (int j = 0; j < m; ++j) {
      std::uint64_t key;
      int p;
      if (!kernels::ProjectForZBuffer(a, b + j, &key, &p)) continue;
      __builtin_prefetch(a.zbuf + p, 1);
      keys[c] = key;
      pix[c] = p;
      ++c;
    }
    for (int j = 0; j < c; ++j) AtomicMin(a.zbuf + pix[j], keys[j]);
    projected += static_cast<std::size_t>(c);
  }
  return projected;
}

// kernels::ClassifyPixelAt over rows [y0, y1), and the geometry of the merges (kernels::MergeGeometry
// with the depth the classification sampled: it writes only the winner's canon / normal / tweight /
// radius, which no other pixel's classification reads; the colour waits for the blurred W_max).
// cnt: new, merged, conflicts.
NRSLAM_MOSAIC_ROWS_FN void ClassifyRows(const kernels::IntegrateArgs& a, int y0, int y1, std::size_t* cnt) {
  const int w = a.K.w;
  std::size_t nn = 0, nm = 0, nc = 0;
  const int npix = w * a.K.h;
  for (int y = y0; y < y1; ++y)
    for (int x = 0; x < w; ++x) {
      const int i = y * w + x;
      if (i + kPrefetchAhead < npix) {
        // The winner kPrefetchAhead pixels on: its point data (a hint only).
        const std::int32_t q = kernels::KeyIndex(a.zbuf[i + kPrefetchAhead]);
        if (q != kernels::kNoPoint) {
          __builtin_prefetch(a.proj + q);
          __builtin_prefetch(a.xw + q);
          __builtin_prefetch(a.p.canon + q, 1);
          __builtin_prefetch(a.p.normal + q, 1);
          __builtin_prefetch(a.p.cweight + q);
          __builtin_prefetch(a.p.tweight + q, 1);
          __builtin_prefetch(a.p.radius + q, 1);
        }
      }
      float Ds = 0;
      kernels::ClassifyPixelAt(a, x, y, &Ds);
      const std::uint8_t s = a.state[i];
      nn += s == kernels::kPixNew ? 1 : 0;
      nc += s == kernels::kPixConflict ? 1 : 0;
      if (s == kernels::kPixMerge) {
        ++nm;
        const std::int32_t p = kernels::KeyIndex(a.zbuf[i]);
        kernels::MergeGeometry(a, i, p, a.proj[p], Ds);
      }
    }
  cnt[0] = nn;
  cnt[1] = nm;
  cnt[2] = nc;
}

// kernels::MergeColour of the merged pixels in [i0, i1). Returns how many changed colour.
NRSLAM_MOSAIC_ROWS_FN std::size_t MergeColourRange(const kernels::IntegrateArgs& a, std::size_t i0, std::size_t i1) {
  std::size_t changed = 0;
  const std::size_t npix = static_cast<std::size_t>(a.K.w) * a.K.h;
  for (std::size_t i = i0; i < i1; ++i) {
    if (i + kPrefetchAhead < npix && a.state[i + kPrefetchAhead] == kernels::kPixMerge) {
      // The point data of the merge kPrefetchAhead pixels on (a hint only).
      const std::int32_t q = kernels::KeyIndex(a.zbuf[i + kPrefetchAhead]);
      __builtin_prefetch(a.proj + q);
      __builtin_prefetch(a.p.band0 + q, 1);
      __builtin_prefetch(a.p.band1 + q, 1);
      __builtin_prefetch(a.p.band2 + q, 1);
      __builtin_prefetch(a.p.cweight + q, 1);
    }
    if (a.state[i] != kernels::kPixMerge) continue;
    const std::int32_t p = kernels::KeyIndex(a.zbuf[i]);
    changed += kernels::MergeColour(a, static_cast<int>(i), p, a.proj[p]) ? 1 : 0;
  }
  return changed;
}

constexpr RowKernels kRowKernels = {&BlurRowsH1, &BlurRowsH3,   &BlurRowsV,    &SplitRange,
                                    &PrepRows,   &ProjectRange, &ClassifyRows, &MergeColourRange};

#undef NRSLAM_MOSAIC_ROWS_FN
