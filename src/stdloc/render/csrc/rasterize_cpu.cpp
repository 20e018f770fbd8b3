// Native CPU tile rasterizer for stdloc: forward and hand-written backward.
//
// Same compositing rules as stdloc/render/torch_backend.py (3DGS): per pixel centre p and
// Gaussian i (front to back), d = mean2d_i - p,
//   power = -0.5 (a dx^2 + c dy^2) - b dx dy        (skip if power > 0)
//   alpha = min(0.99, o_i exp(power))              (skip if alpha < 1/255)
//   stop before the Gaussian that would bring T below 1e-4
//   out = sum_i alpha_i T_i c_i + T_final * background
//
// Speed-ups that do not change the result (beyond float rounding):
//   * per tile row, only the Gaussians whose alpha >= 1/255 ellipse reaches that row are walked
//     (the bound is conservative; every candidate is still tested exactly), and the forward
//     splats each of them onto the pixels of the row its ellipse's x-extent reaches, instead
//     of testing every candidate at every pixel (each pixel composites the same Gaussians
//     in the same order);
//   * the alphas of a candidate along its reach of a row are computed in one branch-free loop
//     (vectorized), with a polynomial exp within 2 ulp of std::exp in float (the backward
//     evaluates the same expressions);
//   * tiles are interleaved over threads (at::parallel_for), a fixed assignment so that the
//     backward's per-thread gradient sums are deterministic;
//   * the backward replays compositing front to back with running sums in double, so no
//     division by (1 - alpha) is needed to recover T; like the forward it walks a row's
//     candidates once each over the pixels they reach (vectorized alphas), which keeps every
//     pixel's order and every Gaussian's order of summation; gradients go to per-thread
//     buffers allocated on the calling thread.

#include <torch/extension.h>
#include <ATen/Parallel.h>
#ifdef __AVX2__
#include <immintrin.h>
#endif

#include <algorithm>
#include <bit>
#include <cmath>
#include <limits>
#include <vector>

namespace {

constexpr double kAlphaMin = 1.0 / 255.0;
constexpr double kAlphaMax = 0.99;
constexpr double kTMin = 1e-4;

template <typename scalar_t>
struct Prim {
  scalar_t mx, my, a, b, c, o, ex, ey;  // centre, conic, opacity, reach in x / y (pixels)
  scalar_t pmin;  // power below which alpha < 1/255 (skips exp); conservative by a margin
};

template <typename scalar_t>
std::vector<Prim<scalar_t>> make_prims(const scalar_t* means2d, const scalar_t* conics,
                                       const scalar_t* opac, int64_t n) {
  std::vector<Prim<scalar_t>> prims(n);
  at::parallel_for(0, n, 4096, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      Prim<scalar_t> p;
      p.mx = means2d[2 * i];
      p.my = means2d[2 * i + 1];
      p.a = conics[3 * i];
      p.b = conics[3 * i + 1];
      p.c = conics[3 * i + 2];
      p.o = opac[i];
      const double det = double(p.a) * p.c - double(p.b) * p.b;
      p.pmin = scalar_t(std::log(kAlphaMin / std::max(double(p.o), 1e-30)) - 1e-3);
      if (!(double(p.o) >= kAlphaMin)) {
        p.ex = p.ey = scalar_t(-1);  // can never reach alpha >= 1/255
        p.pmin = 0;
      } else if (!(det > 0) || !std::isfinite(det)) {
        p.ex = p.ey = std::numeric_limits<scalar_t>::infinity();  // no bound: test every pixel
      } else {
        const double q = 2.0 * std::log(double(p.o) / kAlphaMin);
        p.ex = scalar_t(std::sqrt(q * p.c / det) * 1.001 + 1e-3);
        p.ey = scalar_t(std::sqrt(q * p.a / det) * 1.001 + 1e-3);
      }
      prims[i] = p;
    }
  });
  return prims;
}

struct Grid {
  int64_t width, height, tile, tiles_x, tiles_y;
};

// Indices j (into the tile list) of the Gaussians that may reach row centre py.
template <typename scalar_t>
void row_candidates(const std::vector<Prim<scalar_t>>& prims, const int64_t* list, int64_t start,
                    int64_t end, double py, double x_lo, double x_hi, std::vector<int64_t>& out) {
  out.clear();
  for (int64_t j = start; j < end; ++j) {
    const Prim<scalar_t>& p = prims[list[j]];
    if (std::abs(double(p.my) - py) <= double(p.ey) && double(p.mx) + p.ex >= x_lo &&
        double(p.mx) - p.ex <= x_hi) {
      out.push_back(j);
    }
  }
}

// exp(x) for x <= 0 in float without a library call, so that loops over pixels vectorize:
// Cephes' expf (range reduction by ln 2, degree-5 polynomial, 2^n from the exponent bits),
// within 2 ulp of std::exp on [-87, 0]. Double keeps std::exp.
inline float exp_nonpositive(float x) {
  x = std::max(x, -87.0f);
  const float n = std::floor(x * 1.44269504088896341f + 0.5f);
  float r = x - n * 0.693359375f;
  r = r + n * 2.12194440e-4f;
  float y = 1.9875691500e-4f;
  y = y * r + 1.3981999507e-3f;
  y = y * r + 8.3334519073e-3f;
  y = y * r + 4.1665795894e-2f;
  y = y * r + 1.6666665459e-1f;
  y = y * r + 5.0000001201e-1f;
  y = y * r * r + (r + 1.0f);
  const int32_t bits = (int32_t(n) + 127) << 23;
  return y * std::bit_cast<float>(bits);
}
inline double exp_nonpositive(double x) { return std::exp(x); }

// The Gaussian's exponent at offset (dx, dy) from its centre.
template <typename scalar_t>
inline scalar_t power_at(const Prim<scalar_t>& p, scalar_t dx, scalar_t dy) {
  return scalar_t(-0.5) * (p.a * dx * dx + p.c * dy * dy) - p.b * dx * dy;
}

// Alpha of Gaussian p at pixel centre (px, py); returns false if it is skipped.
template <typename scalar_t>
inline bool eval_alpha(const Prim<scalar_t>& p, scalar_t px, scalar_t py, scalar_t& dx,
                       scalar_t& dy, scalar_t& g, scalar_t& alpha) {
  dx = p.mx - px;
  if (std::abs(dx) > p.ex) return false;
  dy = p.my - py;
  const scalar_t power = power_at(p, dx, dy);
  if (power > 0 || power < p.pmin) return false;
  g = exp_nonpositive(power);
  alpha = std::min(scalar_t(kAlphaMax), p.o * g);
  return alpha >= scalar_t(kAlphaMin);
}

// eval_alpha at the pixel centres xs[0..n) of row py: out[k] = the alpha, or 0 where
// eval_alpha skips the pixel, and (if gs is not null) gs[k] = exp(power) there. xs, out and gs
// hold at least n rounded up to 8 entries.
template <typename scalar_t>
inline void row_alphas(const Prim<scalar_t>& p, const scalar_t* __restrict__ xs, int64_t n,
                       scalar_t py, scalar_t* __restrict__ out, scalar_t* __restrict__ gs) {
  for (int64_t k = 0; k < n; ++k) {
    scalar_t dx, dy, g = 0, alpha;
    out[k] = eval_alpha(p, xs[k], py, dx, dy, g, alpha) ? alpha : scalar_t(0);
    if (gs) gs[k] = g;
  }
}

#ifdef __AVX2__
// exp_nonpositive of 8 floats (the same operations, fused multiply-adds included).
inline __m256 exp_nonpositive8(__m256 x) {
  x = _mm256_max_ps(x, _mm256_set1_ps(-87.0f));
  const __m256 n = _mm256_floor_ps(
      _mm256_fmadd_ps(x, _mm256_set1_ps(1.44269504088896341f), _mm256_set1_ps(0.5f)));
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fmadd_ps(n, _mm256_set1_ps(2.12194440e-4f), r);
  __m256 y = _mm256_set1_ps(1.9875691500e-4f);
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.3981999507e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(8.3334519073e-3f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(4.1665795894e-2f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.6666665459e-1f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(5.0000001201e-1f));
  y = _mm256_fmadd_ps(_mm256_mul_ps(y, r), r, _mm256_add_ps(r, _mm256_set1_ps(1.0f)));
  const __m256i bits = _mm256_slli_epi32(
      _mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_mul_ps(y, _mm256_castsi256_ps(bits));
}

// row_alphas for float, 8 pixels at a time (the tail lanes are computed and ignored).
template <>
inline void row_alphas<float>(const Prim<float>& p, const float* __restrict__ xs, int64_t n,
                              float py, float* __restrict__ out, float* __restrict__ gs) {
  const float dy = p.my - py;
  const __m256 mx = _mm256_set1_ps(p.mx), ex = _mm256_set1_ps(p.ex);
  const __m256 a = _mm256_set1_ps(p.a), b_dy = _mm256_set1_ps(p.b * dy);
  const __m256 c_dy2 = _mm256_set1_ps(p.c * dy * dy), half = _mm256_set1_ps(-0.5f);
  const __m256 zero = _mm256_setzero_ps(), pmin = _mm256_set1_ps(p.pmin);
  const __m256 o = _mm256_set1_ps(p.o), amax = _mm256_set1_ps(float(kAlphaMax));
  const __m256 amin = _mm256_set1_ps(float(kAlphaMin));
  const __m256 abs_mask = _mm256_castsi256_ps(_mm256_set1_epi32(0x7fffffff));
  for (int64_t k = 0; k < n; k += 8) {
    const __m256 dx = _mm256_sub_ps(mx, _mm256_loadu_ps(xs + k));
    // power = -0.5 (a dx^2 + c dy^2) - b dx dy, as power_at
    const __m256 power = _mm256_fnmadd_ps(
        b_dy, dx, _mm256_mul_ps(half, _mm256_fmadd_ps(_mm256_mul_ps(a, dx), dx, c_dy2)));
    const __m256 g = exp_nonpositive8(_mm256_min_ps(power, zero));
    const __m256 alpha = _mm256_min_ps(amax, _mm256_mul_ps(o, g));
    __m256 keep = _mm256_cmp_ps(_mm256_and_ps(dx, abs_mask), ex, _CMP_LE_OQ);
    keep = _mm256_and_ps(keep, _mm256_cmp_ps(power, zero, _CMP_LE_OQ));
    keep = _mm256_and_ps(keep, _mm256_cmp_ps(power, pmin, _CMP_GE_OQ));
    keep = _mm256_and_ps(keep, _mm256_cmp_ps(alpha, amin, _CMP_GE_OQ));
    _mm256_storeu_ps(out + k, _mm256_and_ps(alpha, keep));
    if (gs) _mm256_storeu_ps(gs + k, g);
  }
}
#endif

// The pixels [xa, xb] of the row [x_lo, x_hi) whose centre may lie within mx -+ ex (with a
// pixel of margin; eval_alpha decides exactly). xa > xb when there are none.
template <typename scalar_t>
inline void row_reach(const Prim<scalar_t>& p, int64_t x_lo, int64_t x_hi, int64_t& xa,
                      int64_t& xb) {
  xa = x_lo;
  xb = x_hi - 1;
  const double reach_lo = double(p.mx) - double(p.ex), reach_hi = double(p.mx) + p.ex;
  if (std::isfinite(reach_lo) && std::isfinite(reach_hi)) {
    xa = std::max(xa, int64_t(std::floor(reach_lo - 0.5)) - 1);
    xb = std::min(xb, int64_t(std::ceil(reach_hi - 0.5)) + 1);
  }
}

template <typename scalar_t>
inline double dot(const scalar_t* __restrict__ x, const scalar_t* __restrict__ y, int64_t n) {
  scalar_t s[8] = {0, 0, 0, 0, 0, 0, 0, 0};
  int64_t c = 0;
  for (; c + 8 <= n; c += 8)
    for (int k = 0; k < 8; ++k) s[k] += x[c + k] * y[c + k];
  double total = 0;
  for (; c < n; ++c) total += double(x[c]) * y[c];
  for (int k = 0; k < 8; ++k) total += s[k];
  return total;
}

// Runs fn(tile, slot) over all tiles. Slot s takes tiles s, s + n_slots, ... in order: the
// interleaving balances the load, and the fixed assignment keeps the per-slot gradient sums
// (and so the whole backward) deterministic for a given thread count.
template <typename Fn>
void for_each_tile(int64_t n_tiles, int64_t n_slots, Fn fn) {
  at::parallel_for(0, n_slots, 1, [&](int64_t begin, int64_t end) {
    for (int64_t slot = begin; slot < end; ++slot) {
      for (int64_t t = slot; t < n_tiles; t += n_slots) fn(t, slot);
    }
  });
}

template <typename scalar_t>
void forward_impl(const std::vector<Prim<scalar_t>>& prims, const scalar_t* colors,
                  const int64_t* ranges, const int64_t* list, const scalar_t* bg, int64_t C,
                  const Grid& grid, scalar_t* out, scalar_t* t_final, int32_t* last_contrib) {
  const int64_t n_tiles = grid.tiles_x * grid.tiles_y;
  const int64_t n_slots = std::max<int64_t>(1, at::get_num_threads());
  for_each_tile(n_tiles, n_slots, [&](int64_t tile, int64_t) {
    thread_local std::vector<int64_t> cand;
    const int64_t x_lo = (tile % grid.tiles_x) * grid.tile;
    const int64_t y_lo = (tile / grid.tiles_x) * grid.tile;
    const int64_t x_hi = std::min(x_lo + grid.tile, grid.width);
    const int64_t y_hi = std::min(y_lo + grid.tile, grid.height);
    const int64_t n_px = x_hi - x_lo;
    // row_alphas reads and writes whole blocks of 8 from any start in the row
    const int64_t n_pad = 2 * ((n_px + 7) / 8 * 8);
    std::vector<scalar_t> acc(n_px * C), T(n_px), xs(n_pad), alphas(n_pad);
    std::vector<int32_t> last(n_px);
    std::vector<char> done(n_px);
    for (int64_t k = 0; k < n_pad; ++k) xs[k] = scalar_t(x_lo + k) + scalar_t(0.5);
    for (int64_t y = y_lo; y < y_hi; ++y) {
      const scalar_t py = scalar_t(y) + scalar_t(0.5);
      row_candidates(prims, list, ranges[tile], ranges[tile + 1], double(py), double(x_lo),
                     double(x_hi), cand);
      std::fill(acc.begin(), acc.end(), scalar_t(0));
      std::fill(T.begin(), T.end(), scalar_t(1));
      std::fill(last.begin(), last.end(), 0);
      std::fill(done.begin(), done.end(), 0);
      int64_t n_done = 0;
      // Splat the row's candidates front to back onto the pixels each can reach: every pixel
      // sees the same Gaussians in the same order as a per-pixel loop would (eval_alpha
      // rejects the rest exactly), so the result is the same, without testing every
      // candidate at every pixel.
      for (const int64_t j : cand) {
        if (n_done == n_px) break;
        const int64_t gi = list[j];
        const Prim<scalar_t>& p = prims[gi];
        int64_t xa, xb;
        row_reach(p, x_lo, x_hi, xa, xb);
        const scalar_t* __restrict__ col = colors + gi * C;
        if (xa > xb) continue;
        row_alphas(p, xs.data() + (xa - x_lo), xb - xa + 1, py, alphas.data(),
                   static_cast<scalar_t*>(nullptr));
        for (int64_t x = xa; x <= xb; ++x) {
          const int64_t k = x - x_lo;
          const scalar_t alpha = alphas[x - xa];
          if (alpha == scalar_t(0) || done[k]) continue;
          const scalar_t test_T = T[k] * (scalar_t(1) - alpha);
          if (test_T < scalar_t(kTMin)) {
            done[k] = 1;
            ++n_done;
            continue;
          }
          const scalar_t w = alpha * T[k];
          scalar_t* __restrict__ a = acc.data() + k * C;
          for (int64_t c = 0; c < C; ++c) a[c] += w * col[c];
          T[k] = test_T;
          last[k] = int32_t(j - ranges[tile] + 1);
        }
      }
      for (int64_t k = 0; k < n_px; ++k) {
        const int64_t pix = y * grid.width + x_lo + k;
        scalar_t* o = out + pix * C;
        const scalar_t* a = acc.data() + k * C;
        for (int64_t c = 0; c < C; ++c) o[c] = a[c] + T[k] * bg[c];
        t_final[pix] = T[k];
        last_contrib[pix] = last[k];
      }
    }
  });
}

// Per-pixel state of one row in the backward replay.
struct PixelReplay {
  int64_t last;         // list index one past the last Gaussian composited here
  double total, tail;   // sum_c G_c (out_c - T_final bg_c); dL/dT_final * T_final
  double prefix, T;     // running sum_i w_i (G . c_i) and transmittance, front to back
};

// Gradient buffers of one thread slot: colours [N, C] in scalar_t, and the geometry (2 mean,
// 3 conic, 1 opacity) [N, 6] in double since they sum many signed terms.
template <typename scalar_t>
struct SlotGrads {
  scalar_t* colors;
  double* geo;
};

template <typename scalar_t>
void backward_impl(const std::vector<Prim<scalar_t>>& prims, const scalar_t* colors,
                   const int64_t* ranges, const int64_t* list, const scalar_t* bg, int64_t C,
                   const Grid& grid, const scalar_t* out, const scalar_t* t_final,
                   const int32_t* last_contrib, const scalar_t* g_out, const scalar_t* g_alpha,
                   const std::vector<SlotGrads<scalar_t>>& slots) {
  const int64_t n_tiles = grid.tiles_x * grid.tiles_y;
  const int64_t n_slots = int64_t(slots.size());
  for_each_tile(n_tiles, n_slots, [&](int64_t tile, int64_t slot) {
    scalar_t* __restrict__ bc = slots[slot].colors;
    double* __restrict__ bgeo = slots[slot].geo;
    thread_local std::vector<int64_t> cand;
    const int64_t x_lo = (tile % grid.tiles_x) * grid.tile;
    const int64_t y_lo = (tile / grid.tiles_x) * grid.tile;
    const int64_t x_hi = std::min(x_lo + grid.tile, grid.width);
    const int64_t y_hi = std::min(y_lo + grid.tile, grid.height);
    const int64_t n_px = x_hi - x_lo;
    const int64_t n_pad = 2 * ((n_px + 7) / 8 * 8);
    const int64_t start = ranges[tile];
    std::vector<scalar_t> xs(n_pad), alphas(n_pad), gs(n_pad);
    std::vector<PixelReplay> px(n_px);
    for (int64_t k = 0; k < n_pad; ++k) xs[k] = scalar_t(x_lo + k) + scalar_t(0.5);
    for (int64_t y = y_lo; y < y_hi; ++y) {
      const scalar_t py = scalar_t(y) + scalar_t(0.5);
      int64_t row_last = start;
      for (int64_t k = 0; k < n_px; ++k) {
        const int64_t pix = y * grid.width + x_lo + k;
        PixelReplay& r = px[k];
        r.last = start + last_contrib[pix];
        row_last = std::max(row_last, r.last);
        if (r.last == start) continue;  // nothing composited here: no Gaussian gets gradient
        const scalar_t* G = g_out + pix * C;
        const double Tf = t_final[pix];
        double total = 0, bgdot = 0;
        for (int64_t c = 0; c < C; ++c) {
          total += double(G[c]) * (double(out[pix * C + c]) - Tf * bg[c]);
          bgdot += double(G[c]) * bg[c];
        }
        r.total = total;
        r.tail = Tf * (bgdot - double(g_alpha[pix]));
        r.prefix = 0;
        r.T = 1;
      }
      if (row_last == start) continue;
      row_candidates(prims, list, start, ranges[tile + 1], double(py), double(x_lo),
                     double(x_hi), cand);
      // Replay the row's candidates front to back over the pixels each can reach, as the
      // forward splats them: each pixel sees its Gaussians in compositing order, and each
      // Gaussian's gradient sums its pixels in the same order as a per-pixel loop would.
      for (const int64_t j : cand) {
        if (j >= row_last) break;
        const int64_t gi = list[j];
        const Prim<scalar_t>& p = prims[gi];
        int64_t xa, xb;
        row_reach(p, x_lo, x_hi, xa, xb);
        if (xa > xb) continue;
        row_alphas(p, xs.data() + (xa - x_lo), xb - xa + 1, py, alphas.data(), gs.data());
        const scalar_t* __restrict__ col = colors + gi * C;
        scalar_t* __restrict__ dst = bc + gi * C;
        double* ge = bgeo + gi * 6;
        for (int64_t x = xa; x <= xb; ++x) {
          const int64_t k = x - x_lo;
          const scalar_t alpha = alphas[x - xa];
          PixelReplay& r = px[k];
          if (alpha == scalar_t(0) || j >= r.last) continue;
          const scalar_t* __restrict__ G = g_out + (y * grid.width + x) * C;
          const double w = double(alpha) * r.T;
          const double gdc = dot(G, col, C);
          const scalar_t ws = scalar_t(w);
          for (int64_t c = 0; c < C; ++c) dst[c] += ws * G[c];
          r.prefix += w * gdc;
          const double d_alpha =
              r.T * gdc - (r.total - r.prefix + r.tail) / (1.0 - double(alpha));
          const double g = gs[x - xa];
          if (double(p.o) * g < kAlphaMax) {  // alpha not clamped
            const double dx = double(p.mx - (scalar_t(x) + scalar_t(0.5)));
            const double dy = double(p.my - py);
            const double d_power = d_alpha * alpha;
            ge[0] += d_power * (-double(p.a) * dx - double(p.b) * dy);
            ge[1] += d_power * (-double(p.c) * dy - double(p.b) * dx);
            ge[2] += d_power * (-0.5 * dx * dx);
            ge[3] += d_power * (-dx * dy);
            ge[4] += d_power * (-0.5 * dy * dy);
            ge[5] += d_alpha * g;
          }
          r.T *= 1.0 - double(alpha);
        }
      }
    }
  });
}

// Sums the slots' gradients into the outputs; slot 0's colours are g_colors itself.
template <typename scalar_t>
void reduce_slots(const std::vector<SlotGrads<scalar_t>>& slots, int64_t n, int64_t C,
                  scalar_t* g_means, scalar_t* g_conics, scalar_t* g_colors, scalar_t* g_opac) {
  at::parallel_for(0, n, 1024, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      double geo[6] = {0, 0, 0, 0, 0, 0};
      for (size_t s = 0; s < slots.size(); ++s) {
        if (s > 0) {
          const scalar_t* src = slots[s].colors + i * C;
          for (int64_t c = 0; c < C; ++c) g_colors[i * C + c] += src[c];
        }
        for (int k = 0; k < 6; ++k) geo[k] += slots[s].geo[i * 6 + k];
      }
      g_means[2 * i] = scalar_t(geo[0]);
      g_means[2 * i + 1] = scalar_t(geo[1]);
      for (int k = 0; k < 3; ++k) g_conics[3 * i + k] = scalar_t(geo[2 + k]);
      g_opac[i] = scalar_t(geo[5]);
    }
  });
}

void check_inputs(const torch::Tensor& means2d, const torch::Tensor& conics,
                  const torch::Tensor& colors, const torch::Tensor& opac,
                  const torch::Tensor& ranges, const torch::Tensor& list,
                  const torch::Tensor& bg) {
  const int64_t n = means2d.size(0);
  TORCH_CHECK(means2d.dim() == 2 && means2d.size(1) == 2, "means2d must be [N, 2]");
  TORCH_CHECK(conics.dim() == 2 && conics.size(0) == n && conics.size(1) == 3,
              "conics must be [N, 3]");
  TORCH_CHECK(colors.dim() == 2 && colors.size(0) == n, "colors must be [N, C]");
  TORCH_CHECK(opac.dim() == 1 && opac.size(0) == n, "opacities must be [N]");
  TORCH_CHECK(bg.dim() == 1 && bg.size(0) == colors.size(1), "background must be [C]");
  TORCH_CHECK(ranges.scalar_type() == torch::kLong && list.scalar_type() == torch::kLong,
              "tile ranges and lists must be int64");
  for (const auto* t : {&means2d, &conics, &colors, &opac, &bg}) {
    TORCH_CHECK(t->device().is_cpu() && t->is_contiguous(), "inputs must be contiguous CPU");
    TORCH_CHECK(t->scalar_type() == means2d.scalar_type(), "inputs must share one dtype");
  }
}

std::vector<torch::Tensor> rasterize_forward(torch::Tensor means2d, torch::Tensor conics,
                                             torch::Tensor colors, torch::Tensor opac,
                                             torch::Tensor ranges, torch::Tensor list,
                                             torch::Tensor bg, int64_t width, int64_t height,
                                             int64_t tile) {
  check_inputs(means2d, conics, colors, opac, ranges, list, bg);
  const Grid grid{width, height, tile, (width + tile - 1) / tile, (height + tile - 1) / tile};
  TORCH_CHECK(ranges.numel() == grid.tiles_x * grid.tiles_y + 1, "tile ranges must be [T + 1]");
  const int64_t C = colors.size(1);
  auto out = torch::empty({height, width, C}, colors.options());
  auto t_final = torch::empty({height, width}, colors.options());
  auto last = torch::empty({height, width}, colors.options().dtype(torch::kInt));
  AT_DISPATCH_FLOATING_TYPES(colors.scalar_type(), "rasterize_forward", [&] {
    const auto prims = make_prims(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                                  opac.data_ptr<scalar_t>(), means2d.size(0));
    forward_impl(prims, colors.data_ptr<scalar_t>(), ranges.data_ptr<int64_t>(),
                 list.data_ptr<int64_t>(), bg.data_ptr<scalar_t>(), C, grid,
                 out.data_ptr<scalar_t>(), t_final.data_ptr<scalar_t>(), last.data_ptr<int32_t>());
  });
  return {out, t_final, last};
}

std::vector<torch::Tensor> rasterize_backward(
    torch::Tensor means2d, torch::Tensor conics, torch::Tensor colors, torch::Tensor opac,
    torch::Tensor ranges, torch::Tensor list, torch::Tensor bg, int64_t width, int64_t height,
    int64_t tile, torch::Tensor out, torch::Tensor t_final, torch::Tensor last,
    torch::Tensor g_out, torch::Tensor g_alpha) {
  check_inputs(means2d, conics, colors, opac, ranges, list, bg);
  TORCH_CHECK(g_out.is_contiguous() && g_alpha.is_contiguous(), "gradients must be contiguous");
  const Grid grid{width, height, tile, (width + tile - 1) / tile, (height + tile - 1) / tile};
  const int64_t n = means2d.size(0), C = colors.size(1);
  auto g_means = torch::zeros_like(means2d);
  auto g_conics = torch::zeros_like(conics);
  auto g_colors = torch::zeros_like(colors);
  auto g_opac = torch::zeros_like(opac);
  // Slot buffers are allocated here, on the calling thread, so that they come from (and go
  // back to) its heap rather than a worker thread's.
  const int64_t n_slots = std::max<int64_t>(1, at::get_num_threads());
  auto extra_colors = torch::zeros({std::max<int64_t>(n_slots - 1, 0), n, C}, colors.options());
  auto geo = torch::zeros({n_slots, n, 6}, colors.options().dtype(torch::kDouble));
  AT_DISPATCH_FLOATING_TYPES(colors.scalar_type(), "rasterize_backward", [&] {
    const auto prims = make_prims(means2d.data_ptr<scalar_t>(), conics.data_ptr<scalar_t>(),
                                  opac.data_ptr<scalar_t>(), n);
    std::vector<SlotGrads<scalar_t>> slots(n_slots);
    for (int64_t s = 0; s < n_slots; ++s) {
      slots[s].colors = s == 0 ? g_colors.data_ptr<scalar_t>()
                               : extra_colors.data_ptr<scalar_t>() + (s - 1) * n * C;
      slots[s].geo = geo.data_ptr<double>() + s * n * 6;
    }
    backward_impl(prims, colors.data_ptr<scalar_t>(), ranges.data_ptr<int64_t>(),
                  list.data_ptr<int64_t>(), bg.data_ptr<scalar_t>(), C, grid,
                  out.data_ptr<scalar_t>(), t_final.data_ptr<scalar_t>(),
                  last.data_ptr<int32_t>(), g_out.data_ptr<scalar_t>(),
                  g_alpha.data_ptr<scalar_t>(), slots);
    reduce_slots(slots, n, C, g_means.data_ptr<scalar_t>(), g_conics.data_ptr<scalar_t>(),
                 g_colors.data_ptr<scalar_t>(), g_opac.data_ptr<scalar_t>());
  });
  return {g_means, g_conics, g_colors, g_opac};
}

}  // namespace

void register_projection(pybind11::module& m);  // project_cpu.cpp

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &rasterize_forward, "tile rasterizer forward (CPU)");
  m.def("backward", &rasterize_backward, "tile rasterizer backward (CPU)");
  register_projection(m);
}
