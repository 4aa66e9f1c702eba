// CPU (OpenMP) hash-grid encoding: forward, and backward w.r.t. the table and the input positions.
//
// Loop order: levels outermost, so the threads sweep one level's table at a time and it stays in cache
// (a 2^19-row level is 4 MiB; all 16 levels together are not). The backward pass hands whole levels to
// threads: a level's gradient slice then has exactly one writer and needs no atomics, and its sums are
// accumulated in point order (bitwise reproducible). dL/dx, which sums over levels, is accumulated per
// thread and reduced afterwards (its summation order follows which thread took which level).
#include "hashgrid/hashgrid.h"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

namespace slc2 {
namespace hashgrid {

std::string make_layout(int n_levels, int n_features, int64_t n_entries, const float* scale, const uint32_t* res,
                        const uint32_t* offset, const uint32_t* size, Layout* lay) {
  if (n_levels < 1 || n_levels > kMaxLevels)
    return "n_levels must be in [1, " + std::to_string(kMaxLevels) + "], got " + std::to_string(n_levels);
  if (n_features != 1 && n_features != 2 && n_features != 4 && n_features != 8)
    return "features_per_level must be 1, 2, 4 or 8, got " + std::to_string(n_features);
  if (n_entries < 1 || n_entries > (int64_t(1) << 32))
    return "params: row count " + std::to_string(n_entries) + " outside [1, 2^32]";
  lay->n_levels = n_levels;
  lay->n_features = n_features;
  lay->n_entries = n_entries;
  for (int l = 0; l < n_levels; ++l) {
    const std::string at = "level " + std::to_string(l) + ": ";
    // Past 2^24 a float can no longer address every vertex, and floor(scale + 0.5) + 1 must fit 32 bits.
    if (!(scale[l] >= 0.0f && scale[l] < 16777216.0f)) return at + "scale must be in [0, 2^24)";
    if (res[l] < 1) return at + "resolution must be >= 1";
    if (size[l] < 1) return at + "table size must be >= 1";
    if (int64_t(offset[l]) + int64_t(size[l]) > n_entries)
      return at + "rows " + std::to_string(offset[l]) + "+" + std::to_string(size[l]) +
             " exceed the parameter table (" + std::to_string(n_entries) + " rows)";
    // res^3 wraps uint64 past res = 2^21.3 (a wrapped cube could pass a hashed level off as dense); any res
    // above 2^11 gives res^3 > 2^33 > size, so the clamp leaves the decision unchanged.
    const uint64_t r = std::min<uint64_t>(res[l], uint64_t(1) << 11);
    const uint64_t cube = r * r * r;
    const bool hashed = cube > size[l];
    if (hashed && (size[l] & (size[l] - 1)) != 0)
      return at + "a hashed level needs a power-of-two table size, got " + std::to_string(size[l]);
    lay->scale[l] = scale[l];
    lay->res[l] = res[l];
    lay->offset[l] = offset[l];
    lay->size[l] = size[l];
    lay->hashed[l] = hashed ? 1 : 0;
  }
  // The backward gives each level one writer without atomics: two levels sharing rows would race.
  std::vector<int> order(n_levels);
  for (int l = 0; l < n_levels; ++l) order[l] = l;
  std::sort(order.begin(), order.end(), [offset](int a, int b) { return offset[a] < offset[b]; });
  for (int i = 1; i < n_levels; ++i) {
    const int a = order[i - 1], b = order[i];
    if (int64_t(offset[a]) + int64_t(size[a]) > int64_t(offset[b]))
      return "levels " + std::to_string(a) + " and " + std::to_string(b) + " overlap (rows " +
             std::to_string(offset[a]) + "+" + std::to_string(size[a]) + " and " + std::to_string(offset[b]) +
             "+" + std::to_string(size[b]) + "); levels must own disjoint rows";
  }
  return "";
}

namespace {

// Cell of one point in one level: lower vertex and fractional position, as tcnn's pos_fract.
// Multiply then add (no fma) so the cell matches the torch twin bit for bit: dL/dx jumps across cells.
struct Cell {
  uint32_t g[3];
  float t[3];
  bool inside[3];  // x within [0, 1]: the clamp passes the gradient
};

inline Cell locate(const float* p, float scale) {
  Cell c;
  for (int d = 0; d < 3; ++d) {
    const float v = p[d];
    c.inside[d] = v >= 0.0f && v <= 1.0f;
    const float pos = clamp01(v) * scale + 0.5f;
    // pos >= 0.5, so truncation is floor; it is one instruction, std::floor is a libm call before SSE4.1.
    const int32_t gi = static_cast<int32_t>(pos);
    c.g[d] = static_cast<uint32_t>(gi);
    c.t[d] = pos - static_cast<float>(gi);
  }
  return c;
}

inline void corner_weights(const float t[3], float w[8]) {
  const float wx[2] = {1.0f - t[0], t[0]}, wy[2] = {1.0f - t[1], t[1]}, wz[2] = {1.0f - t[2], t[2]};
  SLC2_UNROLL
  for (int c = 0; c < 8; ++c) w[c] = (wx[c & 1] * wy[(c >> 1) & 1]) * wz[(c >> 2) & 1];
}

// Points per block of the backward sweep: the corner rows of a whole block are computed (and their cache
// lines prefetched for writing) before any is touched, so the scattered read-modify-writes of 8 points
// overlap instead of stalling in turn (measured: 1.3-1.5x on the backward). The forward's plain gathers
// gained nothing from it, so it stays a per-point loop.
constexpr int kBlock = 8;

template <int F>
inline void prefetch_rows(const float* table, const uint32_t rows[8], bool write) {
  for (int c = 0; c < 8; ++c) {
    if (write)
      __builtin_prefetch(table + int64_t(rows[c]) * F, 1, 3);
    else
      __builtin_prefetch(table + int64_t(rows[c]) * F, 0, 3);
  }
}

template <int F>
void forward_level(const Layout& lay, int l, const float* __restrict__ x, int64_t n0, int64_t n1,
                   const float* __restrict__ params, float* __restrict__ out, int64_t stride, int64_t col) {
  const float* table = params + int64_t(lay.offset[l]) * F;
  const float scale = lay.scale[l];
  const uint32_t res = lay.res[l], size = lay.size[l];
  const bool hashed = lay.hashed[l] != 0;
  for (int64_t i = n0; i < n1; ++i) {
    const Cell cell = locate(x + 3 * i, scale);
    uint32_t rows[8];
    corner_rows(cell.g[0], cell.g[1], cell.g[2], res, size, hashed, rows);
    float w[8];
    corner_weights(cell.t, w);
    float acc[F] = {};
    SLC2_UNROLL
    for (int c = 0; c < 8; ++c) {
      const float* v = table + int64_t(rows[c]) * F;
      for (int f = 0; f < F; ++f) acc[f] += w[c] * v[f];
    }
    float* o = out + i * stride + col;
    for (int f = 0; f < F; ++f) o[f] = acc[f];
  }
}

// forward_level that also writes d out / d x: jac[i][(l*F + f)*3 + d] (the clamp's zero where x_d is outside
// [0, 1]), from the same corner values; the backward to x is then a [L*F] x [L*F, 3] product per point.
template <int F>
void forward_jacobian_level(const Layout& lay, int l, const float* __restrict__ x, int64_t n0, int64_t n1,
                            const float* __restrict__ params, float* __restrict__ out, float* __restrict__ jac) {
  const float* table = params + int64_t(lay.offset[l]) * F;
  const float scale = lay.scale[l];
  const uint32_t res = lay.res[l], size = lay.size[l];
  const bool hashed = lay.hashed[l] != 0;
  const int64_t stride = int64_t(lay.n_levels) * F;
  for (int64_t i = n0; i < n1; ++i) {
    const Cell cell = locate(x + 3 * i, scale);
    uint32_t rows[8];
    corner_rows(cell.g[0], cell.g[1], cell.g[2], res, size, hashed, rows);
    float w[8];
    corner_weights(cell.t, w);
    float acc[F] = {};
    float v[F][8];
    SLC2_UNROLL
    for (int c = 0; c < 8; ++c) {
      const float* r = table + int64_t(rows[c]) * F;
      for (int f = 0; f < F; ++f) {
        acc[f] += w[c] * r[f];
        v[f][c] = r[f];
      }
    }
    float* o = out + i * stride + int64_t(l) * F;
    float* jo = jac + (i * stride + int64_t(l) * F) * 3;
    for (int f = 0; f < F; ++f) {
      o[f] = acc[f];
      float dt[3];
      trilinear_dt(v[f], cell.t, dt);
      for (int d = 0; d < 3; ++d) jo[f * 3 + d] = cell.inside[d] ? scale * dt[d] : 0.0f;
    }
  }
}

// One level over points [n0, n1): scatter into the level's gradient rows; add dL/dx into dx (may be null).
template <int F>
void backward_level(const Layout& lay, int l, const float* __restrict__ x, int64_t n0, int64_t n1,
                    const float* __restrict__ params, const float* __restrict__ grad_out, int64_t stride,
                    int64_t col, float* __restrict__ grad_params, float* __restrict__ dx,
                    uint8_t* __restrict__ touched) {
  const float* table = params + int64_t(lay.offset[l]) * F;
  float* gtable = grad_params == nullptr ? nullptr : grad_params + int64_t(lay.offset[l]) * F;
  uint8_t* mark = touched == nullptr || gtable == nullptr ? nullptr : touched + lay.offset[l];
  const float scale = lay.scale[l];
  const uint32_t res = lay.res[l], size = lay.size[l];
  const bool hashed = lay.hashed[l] != 0;
  uint32_t rows[kBlock][8];
  Cell cells[kBlock];
  for (int64_t b0 = n0; b0 < n1; b0 += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, n1 - b0));
    for (int j = 0; j < m; ++j) {
      cells[j] = locate(x + 3 * (b0 + j), scale);
      corner_rows(cells[j].g[0], cells[j].g[1], cells[j].g[2], res, size, hashed, rows[j]);
      if (gtable != nullptr) prefetch_rows<F>(gtable, rows[j], true);
      if (dx != nullptr) prefetch_rows<F>(table, rows[j], false);
      if (mark != nullptr)
        for (int c = 0; c < 8; ++c) mark[rows[j][c]] = 1;
    }
    for (int j = 0; j < m; ++j) {
      const int64_t i = b0 + j;
      const Cell& cell = cells[j];
      float w[8];
      corner_weights(cell.t, w);
      const float* go = grad_out + i * stride + col;
      float g[F];
      for (int f = 0; f < F; ++f) g[f] = go[f];
      if (dx == nullptr) {
        SLC2_UNROLL
        for (int c = 0; c < 8; ++c) {
          float* gv = gtable + int64_t(rows[j][c]) * F;
          for (int f = 0; f < F; ++f) gv[f] += w[c] * g[f];
        }
        continue;
      }
      // s[c] = <dL/dy, value of corner c>; dL/dt_d = sum_c s[c] * dw_c/dt_d.
      float s[8];
      SLC2_UNROLL
      for (int c = 0; c < 8; ++c) {
        const int64_t r = int64_t(rows[j][c]) * F;
        float a = 0.0f;
        for (int f = 0; f < F; ++f) a += g[f] * table[r + f];
        if (gtable != nullptr)
          for (int f = 0; f < F; ++f) gtable[r + f] += w[c] * g[f];
        s[c] = a;
      }
      float dt[3];
      trilinear_dt(s, cell.t, dt);
      float* d = dx + 3 * i;
      if (cell.inside[0]) d[0] += scale * dt[0];
      if (cell.inside[1]) d[1] += scale * dt[1];
      if (cell.inside[2]) d[2] += scale * dt[2];
    }
  }
}

// Points per work item inside a level sweep: big enough to amortise scheduling, small enough to balance.
constexpr int64_t kChunk = 4096;

// The caller's thread budget (slc2._backend.num_threads()), capped so that every thread gets at least two
// chunks: a handful of points is not worth waking the team.
int n_threads_for(int64_t work, int budget) {
#ifdef _OPENMP
  const int64_t useful = std::max<int64_t>(1, work / (2 * kChunk));
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(budget, useful)));
#else
  (void)work;
  (void)budget;
  return 1;
#endif
}

template <int F>
void forward_impl(const Layout& lay, const float* x, int64_t n, const float* params, float* out, int budget) {
  const int64_t n_chunks = (n + kChunk - 1) / kChunk;
#pragma omp parallel num_threads(n_threads_for(n * lay.n_levels, budget))
  for (int l = 0; l < lay.n_levels; ++l) {
    // nowait: chunks of the next level only read the table, so threads need not meet between levels.
    // dynamic: on a shared machine a descheduled thread must not hold the others up.
#pragma omp for schedule(dynamic) nowait
    for (int64_t c = 0; c < n_chunks; ++c)
      forward_level<F>(lay, l, x, c * kChunk, std::min(n, (c + 1) * kChunk), params, out,
                       int64_t(lay.n_levels) * F, int64_t(l) * F);
  }
}

template <int F>
void forward_jacobian_impl(const Layout& lay, const float* x, int64_t n, const float* params, float* out, float* jac,
                           int budget) {
  const int64_t n_chunks = (n + kChunk - 1) / kChunk;
#pragma omp parallel num_threads(n_threads_for(n * lay.n_levels, budget))
  for (int l = 0; l < lay.n_levels; ++l) {
#pragma omp for schedule(dynamic) nowait
    for (int64_t c = 0; c < n_chunks; ++c)
      forward_jacobian_level<F>(lay, l, x, c * kChunk, std::min(n, (c + 1) * kChunk), params, out, jac);
  }
}

template <int F>
void backward_impl(const Layout& lay, const float* x, int64_t n, const float* params, const float* grad_out,
                   float* grad_params, float* grad_x, uint8_t* touched, int budget) {
  const int L = lay.n_levels;
  // No more threads than levels: a level has one writer.
  const int n_threads = std::min(n_threads_for(n * L, budget), L);
  if (grad_x != nullptr) std::memset(grad_x, 0, sizeof(float) * 3 * size_t(n));
  // Thread 0 adds into grad_x directly; the others into private buffers summed below.
  std::vector<float> dx_private(grad_x != nullptr && n_threads > 1 ? size_t(n_threads - 1) * 3 * n : 0);
#pragma omp parallel num_threads(n_threads)
  {
    int tid = 0;
#ifdef _OPENMP
    tid = omp_get_thread_num();
#endif
    float* dx = grad_x == nullptr ? nullptr : (tid == 0 ? grad_x : dx_private.data() + size_t(tid - 1) * 3 * n);
    // Whole levels are handed out one at a time (dynamic: a descheduled thread does not stall the rest);
    // the dL/dx partial sums are per thread, so any thread may take any level.
#pragma omp for schedule(dynamic, 1)
    for (int l = 0; l < L; ++l)
      backward_level<F>(lay, l, x, 0, n, params, grad_out, int64_t(L) * F, int64_t(l) * F, grad_params, dx,
                        touched);
    if (grad_x != nullptr && n_threads > 1) {
#pragma omp for schedule(static)
      for (int64_t i = 0; i < 3 * n; ++i) {
        float a = grad_x[i];
        for (int t = 1; t < n_threads; ++t) a += dx_private[size_t(t - 1) * 3 * n + i];
        grad_x[i] = a;
      }
    }
  }
}

}  // namespace

void forward_cpu(const Layout& lay, const float* x, int64_t n, const float* params, float* out, int n_threads) {
  if (n == 0) return;
  switch (lay.n_features) {
    case 1: return forward_impl<1>(lay, x, n, params, out, n_threads);
    case 2: return forward_impl<2>(lay, x, n, params, out, n_threads);
    case 4: return forward_impl<4>(lay, x, n, params, out, n_threads);
    case 8: return forward_impl<8>(lay, x, n, params, out, n_threads);
  }
}

void forward_jacobian_cpu(const Layout& lay, const float* x, int64_t n, const float* params, float* out, float* jac,
                          int n_threads) {
  if (n == 0) return;
  switch (lay.n_features) {
    case 1: return forward_jacobian_impl<1>(lay, x, n, params, out, jac, n_threads);
    case 2: return forward_jacobian_impl<2>(lay, x, n, params, out, jac, n_threads);
    case 4: return forward_jacobian_impl<4>(lay, x, n, params, out, jac, n_threads);
    case 8: return forward_jacobian_impl<8>(lay, x, n, params, out, jac, n_threads);
  }
}

void backward_cpu(const Layout& lay, const float* x, int64_t n, const float* params, const float* grad_out,
                  float* grad_params, float* grad_x, uint8_t* touched, int n_threads) {
  if (n == 0 || (grad_params == nullptr && grad_x == nullptr)) return;
  switch (lay.n_features) {
    case 1: return backward_impl<1>(lay, x, n, params, grad_out, grad_params, grad_x, touched, n_threads);
    case 2: return backward_impl<2>(lay, x, n, params, grad_out, grad_params, grad_x, touched, n_threads);
    case 4: return backward_impl<4>(lay, x, n, params, grad_out, grad_params, grad_x, touched, n_threads);
    case 8: return backward_impl<8>(lay, x, n, params, grad_out, grad_params, grad_x, touched, n_threads);
  }
}

}  // namespace hashgrid
}  // namespace slc2
