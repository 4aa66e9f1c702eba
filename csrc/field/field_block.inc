// Per-block kernels of the fused field, included once per instruction set by field_block_*.cpp inside
// namespace slc2::field::<isa>. n <= kBlock points; rows are points, padded to whole 8-float vectors
// (field.h, pad8). Every product is one register-tiled kernel (gemm below) on GCC's vector extension, which
// the AVX2 build turns into 8-wide FMAs and the baseline build into pairs of SSE operations.

namespace {

typedef float v8 __attribute__((vector_size(32)));

inline v8 load8(const float* p) {
  v8 v;
  std::memcpy(&v, p, sizeof(v));
  return v;
}
inline void store8(float* p, v8 v) { std::memcpy(p, &v, sizeof(v)); }
inline v8 splat(float s) { return v8{s, s, s, s, s, s, s, s}; }

// A P x 8*NV tile of Y = (Y or bias or 0) + A B, with A(r, k) = a[r * ar + k * ak] and B rows sb floats apart;
// the sum over k runs in order from the starting value (the documented summation order).
template <int NV, int P>
inline void gemm_tile(const float* a, int64_t ar, int64_t ak, int K, const float* b, int64_t sb, float* y, int64_t sy,
                      const float* bias, bool accumulate) {
  v8 acc[P][NV];
  for (int p = 0; p < P; ++p)
    for (int j = 0; j < NV; ++j)
      acc[p][j] = accumulate ? load8(y + p * sy + 8 * j) : (bias != nullptr ? load8(bias + 8 * j) : splat(0.0f));
  for (int k = 0; k < K; ++k) {
    v8 w[NV];
    for (int j = 0; j < NV; ++j) w[j] = load8(b + k * sb + 8 * j);
    for (int p = 0; p < P; ++p) {
      const v8 s = splat(a[p * ar + k * ak]);
      for (int j = 0; j < NV; ++j) acc[p][j] += s * w[j];
    }
  }
  for (int p = 0; p < P; ++p)
    for (int j = 0; j < NV; ++j) store8(y + p * sy + 8 * j, acc[p][j]);
}

template <int NV, int P>
inline void gemm_rows(const float* a, int64_t ar, int64_t ak, int R, int K, const float* b, int64_t sb, float* y,
                      int64_t sy, const float* bias, bool accumulate) {
  int r = 0;
  for (; r + P <= R; r += P) gemm_tile<NV, P>(a + r * ar, ar, ak, K, b, sb, y + r * sy, sy, bias, accumulate);
  for (; r < R; ++r) gemm_tile<NV, 1>(a + r * ar, ar, ak, K, b, sb, y + r * sy, sy, bias, accumulate);
}

// Y [R][C8] (rows sy apart; C8 a multiple of 8) = (Y if accumulate, else bias [C8] or 0) + A [R][K] B [K][C8].
// Column chunks of 32 floats; the row tiling keeps accumulators + one B row within the 16 vector registers.
inline void gemm(const float* a, int64_t ar, int64_t ak, int R, int K, const float* b, int64_t sb, int C8, float* y,
                 int64_t sy, const float* bias, bool accumulate) {
  for (int c0 = 0; c0 < C8; c0 += 32) {
    const float* bc = b + c0;
    float* yc = y + c0;
    const float* bb = bias != nullptr ? bias + c0 : nullptr;
    switch (std::min(4, (C8 - c0) / 8)) {
      case 4: gemm_rows<4, 2>(a, ar, ak, R, K, bc, sb, yc, sy, bb, accumulate); break;
      case 3: gemm_rows<3, 3>(a, ar, ak, R, K, bc, sb, yc, sy, bb, accumulate); break;
      case 2: gemm_rows<2, 4>(a, ar, ak, R, K, bc, sb, yc, sy, bb, accumulate); break;
      default: gemm_rows<1, 8>(a, ar, ak, R, K, bc, sb, yc, sy, bb, accumulate); break;
    }
  }
}

// exp(x) for x <= 88, to about 2 ulp, branch-free so it vectorises (libm's expf does not): Cody-Waite reduction
// by ln 2 and Cephes' degree-5 polynomial. Inputs below -87.3 give exp(-87.3) rather than a denormal or 0.
inline float exp_approx(float x) {
  x = x < -87.3f ? -87.3f : (x > 88.0f ? 88.0f : x);
  // Round x / ln2 to the nearest integer with the 1.5 * 2^23 trick (exact in round-to-nearest).
  const float kMagic = 12582912.0f;
  const float t = x * 1.44269504088896341f + kMagic;
  const float n = t - kMagic;
  float r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  float p = 1.9875691500e-4f;
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const int32_t e = (static_cast<int32_t>(n) + 127) << 23;
  float scale;
  std::memcpy(&scale, &e, sizeof(scale));
  return p * scale;
}

inline float sigmoid(float v) { return 1.0f / (1.0f + exp_approx(-v)); }

// exp_approx on 8 lanes (the same operations, so the same result lane by lane).
typedef int32_t v8i __attribute__((vector_size(32)));
inline v8 exp8(v8 x) {
  x = x < splat(-87.3f) ? splat(-87.3f) : (x > splat(88.0f) ? splat(88.0f) : x);
  const v8 magic = splat(12582912.0f);
  const v8 t = x * 1.44269504088896341f + magic;
  const v8 n = t - magic;
  v8 r = x - n * 0.693359375f;
  r = r - n * -2.12194440e-4f;
  v8 p = splat(1.9875691500e-4f);
  p = p * r + 1.3981999507e-3f;
  p = p * r + 8.3334519073e-3f;
  p = p * r + 4.1665795894e-2f;
  p = p * r + 1.6666665459e-1f;
  p = p * r + 5.0000001201e-1f;
  p = p * r * r + r + 1.0f;
  const v8i e = (__builtin_convertvector(n, v8i) + 127) << 23;
  return p * (v8)e;  // same-size vector cast: the bits, reinterpreted
}

// OneBlob of n points: blob[p][d*bins + k] = exp(-0.5 z^2), z = (clamp01(u_d) - c_k) * bins, c_k = (k + 0.5) / bins
// (the twin's float32 centres), rows of 3*bins; z [n][3*bins] is kept for the backward.
inline void oneblob(const float* u, int n, int bins, float* blob, float* z) {
  const int w = 3 * bins;
  const float fb = static_cast<float>(bins);
  for (int p = 0; p < n; ++p)
    for (int d = 0; d < 3; ++d) {
      const float v = hashgrid::clamp01(u[p * 3 + d]);
      float* zo = z + p * w + d * bins;
      for (int k = 0; k < bins; ++k) zo[k] = (v - (static_cast<float>(k) + 0.5f) / fb) * fb;
    }
  const int total = n * w;
  int i = 0;
  for (; i + 8 <= total; i += 8) {
    const v8 zi = load8(z + i);
    store8(blob + i, exp8(-0.5f * zi * zi));
  }
  for (; i < total; ++i) blob[i] = exp_approx(-0.5f * z[i] * z[i]);
}

// Activations of one net over a block: act[0] its input, act[j + 1] the output of layer j; rows pad8(width).
struct Acts {
  float* act[kMaxLayers + 1];
};

inline void net_forward(const Net& net, const float* prep, int n, Acts& a) {
  for (int j = 0; j < net.n_layers; ++j) {
    const int in = net.in[j], out8 = pad8(net.out[j]);
    float* y = a.act[j + 1];
    gemm(a.act[j], pad8(in), 1, n, in, prep + net.wt[j], out8, out8, y, out8, prep + net.bp[j], false);
    if (j + 1 < net.n_layers)
      for (int i = 0; i < n * out8; ++i) y[i] = y[i] > 0.0f ? y[i] : 0.0f;
  }
}

// Backward of one net from dy (dL/d its output, rows pad8(out); used as scratch): adds dL/dW and dL/db into the
// padded partial g (nullptr: skipped) and writes dL/d its input into dx (rows pad8(in); accumulate: adds).
inline void net_backward(const Net& net, const float* prep, int n, const Acts& a, float* dy, float* tmp, float* g,
                         float* dx, bool accumulate) {
  float* cur = dy;
  for (int j = net.n_layers - 1; j >= 0; --j) {
    const int in = net.in[j], out = net.out[j], in8 = pad8(in), out8 = pad8(out);
    const float* x = a.act[j];
    if (g != nullptr) {
      // dW [o][c] += sum_p dy[p][o] x[p][c]: A(o, p) = dy[p * out8 + o].
      gemm(cur, 1, out8, out, n, x, in8, in8, g + net.gw[j], in8, nullptr, true);
      float* gb = g + net.gb[j];
      for (int p = 0; p < n; ++p)
        for (int c = 0; c < out8; ++c) gb[c] += cur[p * out8 + c];
    }
    float* nxt = j == 0 ? dx : (cur == tmp ? dy : tmp);
    gemm(cur, out8, 1, n, out, prep + net.wn[j], in8, in8, nxt, in8, nullptr, j == 0 && accumulate);
    if (j > 0)  // through the ReLU that produced x (its output is > 0 exactly where it passed)
      for (int i = 0; i < n * in8; ++i) nxt[i] = x[i] > 0.0f ? nxt[i] : 0.0f;
    cur = nxt;
  }
}

// One block's buffers: the activations (act_floats floats, kept by a forward that saves them for its backward)
// and the gradient scratch (the rest of scratch_floats).
struct Block {
  float* blob;  // [n][3 bins]
  float* z;     // [n][3 bins]
  Acts geo, color, sem;
  float* dy;     // [n][max padded width]
  float* tmp;    // [n][max padded width]
  float* dhead;  // [n][pad8(head width)]
  float* dgeo;   // [n][pad8(geo input width)]
};

inline Block carve(const Arch& arch, float* s, float* acts = nullptr) {
  Block b;
  float* grad_part = nullptr;
  if (acts != nullptr) {  // activations elsewhere: the gradient scratch starts the buffer
    grad_part = s;
    s = acts;
  }
  auto take = [&](int width) {
    float* p = s;
    s += int64_t(kBlock) * pad8(width);
    return p;
  };
  b.blob = take(3 * arch.bins);
  b.z = take(3 * arch.bins);
  int mw = 0;
  for (auto [net, acts] : {std::pair{&arch.geo, &b.geo}, std::pair{&arch.color, &b.color},
                           std::pair{&arch.sem, &b.sem}}) {
    for (int j = 0; j <= kMaxLayers; ++j) acts->act[j] = nullptr;
    if (net->n_layers == 0) continue;
    acts->act[0] = take(net->in[0]);
    for (int j = 0; j < net->n_layers; ++j) {
      acts->act[j + 1] = take(net->out[j]);
      mw = std::max(mw, std::max(net->in[j], net->out[j]));
    }
  }
  if (grad_part != nullptr) s = grad_part;
  b.dy = take(mw);
  b.tmp = take(mw);
  b.dhead = take(arch.color.in[0]);
  b.dgeo = take(arch.geo.in[0]);
  return b;
}

// Inputs and activations of every net over a block (the forward, recomputed by the backward).
inline void block_run(const Arch& arch, const float* u, const float* code, int n, const float* prep, Block& b,
                      bool want_z, bool want_sem) {
  (void)want_z;
  oneblob(u, n, arch.bins, b.blob, b.z);
  const int bw = 3 * arch.bins, G = arch.feature, gi8 = pad8(arch.geo.in[0]), hi8 = pad8(arch.color.in[0]);
  const int go8 = pad8(1 + G);
  for (int p = 0; p < n; ++p) {
    float* row = b.geo.act[0] + int64_t(p) * gi8;
    int k = 0;
    for (; k < arch.lf; ++k) row[k] = code[int64_t(p) * arch.lf + k];
    for (int m = 0; m < bw; ++m) row[k + m] = b.blob[p * bw + m];
    for (k += bw; k < gi8; ++k) row[k] = 0.0f;
  }
  net_forward(arch.geo, prep, n, b.geo);
  const float* g = b.geo.act[arch.geo.n_layers];
  for (int p = 0; p < n; ++p) {
    float* row = b.color.act[0] + int64_t(p) * hi8;
    for (int m = 0; m < bw; ++m) row[m] = b.blob[p * bw + m];
    for (int m = 0; m < G; ++m) row[bw + m] = g[int64_t(p) * go8 + 1 + m];
    for (int m = bw + G; m < hi8; ++m) row[m] = 0.0f;
  }
  net_forward(arch.color, prep, n, b.color);
  if (want_sem) {
    std::memcpy(b.sem.act[0], b.color.act[0], sizeof(float) * size_t(n) * hi8);
    net_forward(arch.sem, prep, n, b.sem);
  }
}

void block_forward(const Arch& arch, const float* u, const float* code, int n, const float* prep, float* scratch,
                   float* acts, float* sdf, float* rgb, float* logits) {
  Block b = carve(arch, scratch, acts);
  block_run(arch, u, code, n, prep, b, false, logits != nullptr);
  if (acts != nullptr) {  // kept activations are defined everywhere: blob and z rows are unpadded, zero their tail
    const int64_t used = int64_t(n) * 3 * arch.bins, room = int64_t(kBlock) * pad8(3 * arch.bins);
    std::memset(b.blob + used, 0, sizeof(float) * size_t(room - used));
    std::memset(b.z + used, 0, sizeof(float) * size_t(room - used));
  }
  const int go8 = pad8(1 + arch.feature), co8 = pad8(3);
  const float* g = b.geo.act[arch.geo.n_layers];
  const float* c = b.color.act[arch.color.n_layers];
  for (int p = 0; p < n; ++p) {
    sdf[p] = g[int64_t(p) * go8];
    for (int k = 0; k < 3; ++k) rgb[p * 3 + k] = sigmoid(c[p * co8 + k]);
  }
  if (logits != nullptr) {
    const int C = arch.sem.width_out(), C8 = pad8(C);
    const float* s = b.sem.act[arch.sem.n_layers];
    for (int p = 0; p < n; ++p)
      for (int k = 0; k < C; ++k) logits[int64_t(p) * C + k] = s[int64_t(p) * C8 + k];
  }
}

void block_backward(const Arch& arch, const float* u, const float* code, int n, const float* prep,
                    const float* acts, const float* grad_sdf, const float* grad_rgb, const float* grad_logits,
                    float* scratch, float* g, float* grad_code, float* grad_u) {
  // The forward's activations when it kept them (read only below), else recomputed into the scratch.
  Block b = carve(arch, scratch, const_cast<float*>(acts));
  const bool sem = grad_logits != nullptr;
  if (acts == nullptr) block_run(arch, u, code, n, prep, b, true, sem);
  const int bw = 3 * arch.bins, G = arch.feature, gi8 = pad8(arch.geo.in[0]), hi8 = pad8(arch.color.in[0]);
  const int go8 = pad8(1 + G), co8 = pad8(3);
  // ColorNet, through the sigmoid (rgb' = rgb (1 - rgb)).
  const float* c = b.color.act[arch.color.n_layers];
  for (int p = 0; p < n; ++p)
    for (int k = 0; k < co8; ++k) {
      const float s = sigmoid(c[p * co8 + k]);
      b.dy[p * co8 + k] = (k < 3 && grad_rgb != nullptr) ? grad_rgb[p * 3 + k] * (s * (1.0f - s)) : 0.0f;
    }
  net_backward(arch.color, prep, n, b.color, b.dy, b.tmp, g, b.dhead, false);
  if (sem) {
    const int C = arch.sem.width_out(), C8 = pad8(C);
    for (int p = 0; p < n; ++p)
      for (int k = 0; k < C8; ++k) b.dy[p * C8 + k] = k < C ? grad_logits[int64_t(p) * C + k] : 0.0f;
    net_backward(arch.sem, prep, n, b.sem, b.dy, b.tmp, g, b.dhead, true);
  }
  // GeomNet's output gradient: the SDF's and the feature's (which fed both heads).
  for (int p = 0; p < n; ++p) {
    b.dy[p * go8] = grad_sdf != nullptr ? grad_sdf[p] : 0.0f;
    for (int k = 0; k < G; ++k) b.dy[p * go8 + 1 + k] = b.dhead[int64_t(p) * hi8 + bw + k];
    for (int k = 1 + G; k < go8; ++k) b.dy[p * go8 + k] = 0.0f;
  }
  net_backward(arch.geo, prep, n, b.geo, b.dy, b.tmp, g, b.dgeo, false);
  const float fb = static_cast<float>(arch.bins);
  for (int p = 0; p < n; ++p) {
    const float* dg = b.dgeo + int64_t(p) * gi8;
    for (int k = 0; k < arch.lf; ++k) grad_code[int64_t(p) * arch.lf + k] = dg[k];
    // OneBlob: d blob / du = blob * (-z) * bins, passed only where the clamp did (0 <= u <= 1); the products
    // first (a vector loop), then each coordinate's sum in bin order.
    float* prod = b.tmp;
    const float* dh = b.dhead + int64_t(p) * hi8;
    const float* bl = b.blob + p * bw;
    const float* zp = b.z + p * bw;
    for (int col = 0; col < bw; ++col) prod[col] = (dg[arch.lf + col] + dh[col]) * (bl[col] * (-zp[col]) * fb);
    for (int d = 0; d < 3; ++d) {
      float acc = 0.0f;
      for (int k = 0; k < arch.bins; ++k) acc += prod[d * arch.bins + k];
      const float v = u[p * 3 + d];
      grad_u[p * 3 + d] = (v >= 0.0f && v <= 1.0f) ? acc : 0.0f;
    }
  }
}

}  // namespace

const BlockKernels& block_kernels() {
  static const BlockKernels k{block_forward, block_backward, SLC2_FIELD_ISA_NAME};
  return k;
}
