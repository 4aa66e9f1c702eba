// The scene field as the SLAM evaluates it, fused on the CPU: hash-grid codes -> OneBlob -> GeomNet (SDF +
// feature) -> ColorNet (sigmoid rgb) and SemNet (logits), forward and backward in one pass over blocks of points
// whose activations stay in cache (python/slc2/model/field.py is the torch twin; slc2/ops/field.py the wrapper).
//
//   u       [N, 3]   normalised coordinates (clamped to [0, 1] for the lookup, as the hash grid does)
//   code    [N, L*F] the hash-grid codes (written by the forward, read by the backward)
//   blob    [N, 3*B] OneBlob of clamp01(u): exp(-0.5 z^2), z = (u_d - (k + 0.5) / B) * B, coordinate-major
//   GeomNet [code, blob]            -> g [1 + G]:  sdf = g[0], feature = g[1:]
//   ColorNet [blob, feature]        -> rgb = sigmoid(.) [3]
//   SemNet  [blob, feature]         -> logits [C]
// Every net: `hidden_layers` x (Linear(width) + ReLU), then Linear(out). Weights travel as one flat float32
// buffer in torch's nn.Linear layout: for GeomNet, then ColorNet, then SemNet, each layer's W [out, in] then
// b [out].
//
// Summation orders (so a result does not depend on the thread count):
//   * a layer's output sums its inputs in index order, starting from the bias;
//   * a weight's gradient sums points in order within fixed groups of kGroup points, then the groups in order;
//   * the table gradient and the hash part of dL/du are the hash grid's backward (hashgrid.h).
// Two builds of the block kernels: baseline x86-64 (SSE2) and, where the CPU has them, AVX2 + FMA (picked at run
// time), whose fused multiply-adds round differently from the baseline: the two agree to float rounding only.
#pragma once
#include <cstdint>
#include <string>

#include "hashgrid/hashgrid.h"

namespace slc2 {
namespace field {

constexpr int kMaxLayers = 8;  // per net (hidden layers + output)
constexpr int kBlock = 32;     // points per block (activations of a block stay in L1)
constexpr int kGroup = 1024;   // points per partial weight gradient (fixed: thread-count independent)

// One MLP: n_layers linear layers, ReLU after all but the last.
// Widths padded to whole 8-float vectors: activations, prepared weights and gradient partials are stored with
// padded rows (zeros in the padding), so every inner loop runs over whole vectors.
inline int pad8(int n) { return (n + 7) & ~7; }

struct Net {
  int n_layers = 0;
  int in[kMaxLayers] = {};
  int out[kMaxLayers] = {};
  int64_t w[kMaxLayers] = {};  // offsets into the flat weight buffer (torch layout W [out, in], b [out])
  int64_t b[kMaxLayers] = {};
  // Offsets into the prepared buffer (prepare()): W^T [in][pad8(out)], b [pad8(out)] and W [out][pad8(in)].
  int64_t wt[kMaxLayers] = {};
  int64_t bp[kMaxLayers] = {};
  int64_t wn[kMaxLayers] = {};
  // Offsets into a padded gradient partial: dW [out][pad8(in)], db [pad8(out)].
  int64_t gw[kMaxLayers] = {};
  int64_t gb[kMaxLayers] = {};
  int width_in() const { return in[0]; }
  int width_out() const { return out[n_layers - 1]; }
};

struct Arch {
  int lf = 0;        // hash code width L*F
  int bins = 0;      // OneBlob bins per axis
  int feature = 0;   // G
  Net geo, color, sem;
  bool has_sem = false;
  int64_t n_weights = 0;  // floats in the flat buffer
  int64_t n_prepared = 0; // floats of the prepared (padded, transposed) weights
  int64_t n_grad_pad = 0; // floats of one padded gradient partial
};

// The weights as the block kernels read them (Net::wt, bp, wn), built once per call.
void prepare(const Arch& arch, const float* weights, float* prepared);

// Builds the architecture from the sizes (FieldConfig's); returns "" or why the sizes are unusable.
std::string make_arch(int lf, int bins, int feature, int hidden, int geo_layers, int color_layers, int sem_layers,
                      int n_classes, Arch* arch);

// Forward. weights: [n_weights]; code: [N, lf] written (kept for the backward); sdf [N], rgb [N, 3] written;
// logits [N, C] written when not nullptr (needs arch.has_sem); jac [N, lf, 3] (d code / d u) written when not
// nullptr (hashgrid::forward_jacobian_cpu), for a backward that needs dL/du but no table gradient; acts
// [ceil(N / kBlock), act_floats] written when not nullptr: every block's activations, so that the backward
// need not recompute them (the memory the torch twin's autograd keeps too).
void forward_cpu(const hashgrid::Layout& lay, const Arch& arch, const float* u, int64_t n, const float* table,
                 const float* weights, float* code, float* sdf, float* rgb, float* logits, float* jac, float* acts,
                 int n_threads);

// Backward from dL/dsdf [N], dL/drgb [N, 3] and dL/dlogits [N, C] (either of the last two may be nullptr: zero).
// grad_weights [n_weights] or nullptr: overwritten. grad_table [E, F] or nullptr: added into, rows marked in
// touched [E] (or nullptr). grad_u [N, 3] or nullptr: overwritten. jac: the forward's, or nullptr; with it and no
// grad_table, the hash part of dL/du is sum_k dL/dcode_k jac_k (per point, codes in order) instead of the table sweep.
void backward_cpu(const hashgrid::Layout& lay, const Arch& arch, const float* u, int64_t n, const float* table,
                  const float* weights, const float* code, const float* jac, const float* acts, const float* grad_sdf,
                  const float* grad_rgb, const float* grad_logits, float* grad_weights, float* grad_table,
                  uint8_t* touched, float* grad_u, int n_threads);

// The per-block kernels, built once per instruction set (field_block.inc).
struct BlockKernels {
  // prepared: prepare()'s buffer; grad_pad: a padded gradient partial (Net::gw, gb) added into, or nullptr.
  // acts: the block's act_floats activations, written by the forward (kept for the backward) or nullptr; the
  // backward reads them, or recomputes them where nullptr.
  void (*forward)(const Arch&, const float* u, const float* code, int n, const float* prepared, float* scratch,
                  float* acts, float* sdf, float* rgb, float* logits);
  void (*backward)(const Arch&, const float* u, const float* code, int n, const float* prepared, const float* acts,
                   const float* grad_sdf, const float* grad_rgb, const float* grad_logits, float* scratch,
                   float* grad_pad, float* grad_code, float* grad_u);
  const char* isa;
};
// Floats of scratch one block needs, and of the part of it that holds the activations.
int64_t scratch_floats(const Arch& arch);
int64_t act_floats(const Arch& arch);
const BlockKernels& kernels_baseline();
const BlockKernels* kernels_avx2();  // nullptr when not built
const BlockKernels& kernels();       // the best this CPU runs
const char* isa_in_use();

}  // namespace field
}  // namespace slc2
