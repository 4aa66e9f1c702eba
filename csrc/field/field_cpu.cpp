// The fused field's driver: the hash grid's kernels for the codes and their gradient, the block kernels
// (field_block.inc) for OneBlob and the MLPs, OpenMP over blocks, and the fixed-order weight-gradient sum.
#include <algorithm>
#include <cstdlib>
#include <cstring>
#include <vector>

#ifdef _OPENMP
#include <omp.h>
#endif

#include "field/field.h"

namespace slc2 {
namespace field {

namespace {

std::string add_net(const char* name, int in, int hidden, int hidden_layers, int out, int64_t* cursor, Net* net) {
  if (hidden_layers < 0 || hidden_layers + 1 > kMaxLayers)
    return std::string(name) + ": hidden layers must be in [0, " + std::to_string(kMaxLayers - 1) + "]";
  if (in < 1 || out < 1 || (hidden_layers > 0 && hidden < 1)) return std::string(name) + ": widths must be >= 1";
  net->n_layers = hidden_layers + 1;
  int width = in;
  for (int j = 0; j < net->n_layers; ++j) {
    net->in[j] = width;
    net->out[j] = j + 1 < net->n_layers ? hidden : out;
    net->w[j] = *cursor;
    *cursor += int64_t(net->in[j]) * net->out[j];
    net->b[j] = *cursor;
    *cursor += net->out[j];
    width = net->out[j];
  }
  return "";
}

int threads_for(int64_t n, int budget) {
#ifdef _OPENMP
  const int64_t useful = std::max<int64_t>(1, n / (4 * kBlock));
  return static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(budget, useful)));
#else
  (void)n;
  (void)budget;
  return 1;
#endif
}

bool cpu_has_avx2() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_cpu_init();
  return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
#else
  return false;
#endif
}

}  // namespace

std::string make_arch(int lf, int bins, int feature, int hidden, int geo_layers, int color_layers, int sem_layers,
                      int n_classes, Arch* arch) {
  if (lf < 1 || bins < 1 || feature < 1) return "code width, OneBlob bins and feature size must be >= 1";
  if (n_classes < 0) return "n_classes must be >= 0";
  Arch a;
  a.lf = lf;
  a.bins = bins;
  a.feature = feature;
  int64_t cursor = 0;
  std::string err = add_net("GeomNet", lf + 3 * bins, hidden, geo_layers, 1 + feature, &cursor, &a.geo);
  if (err.empty()) err = add_net("ColorNet", 3 * bins + feature, hidden, color_layers, 3, &cursor, &a.color);
  if (err.empty() && n_classes > 0) {
    err = add_net("SemNet", 3 * bins + feature, hidden, sem_layers, n_classes, &cursor, &a.sem);
    a.has_sem = true;
  }
  if (!err.empty()) return err;
  a.n_weights = cursor;
  int64_t prep = 0, grad = 0;
  for (Net* net : {&a.geo, &a.color, &a.sem})
    for (int j = 0; j < net->n_layers; ++j) {
      const int in8 = pad8(net->in[j]), out8 = pad8(net->out[j]);
      net->wt[j] = prep;
      prep += int64_t(net->in[j]) * out8;
      net->bp[j] = prep;
      prep += out8;
      net->wn[j] = prep;
      prep += int64_t(net->out[j]) * in8;
      net->gw[j] = grad;
      grad += int64_t(net->out[j]) * in8;
      net->gb[j] = grad;
      grad += out8;
    }
  a.n_prepared = prep;
  a.n_grad_pad = grad;
  *arch = a;
  return "";
}

void prepare(const Arch& arch, const float* weights, float* prepared) {
  std::memset(prepared, 0, sizeof(float) * size_t(arch.n_prepared));
  for (const Net* net : {&arch.geo, &arch.color, &arch.sem})
    for (int j = 0; j < net->n_layers; ++j) {
      const int in = net->in[j], out = net->out[j], in8 = pad8(in), out8 = pad8(out);
      const float* w = weights + net->w[j];
      for (int o = 0; o < out; ++o)
        for (int i = 0; i < in; ++i) {
          prepared[net->wt[j] + int64_t(i) * out8 + o] = w[int64_t(o) * in + i];
          prepared[net->wn[j] + int64_t(o) * in8 + i] = w[int64_t(o) * in + i];
        }
      for (int o = 0; o < out; ++o) prepared[net->bp[j] + o] = weights[net->b[j] + o];
    }
}

int64_t act_floats(const Arch& arch) {  // carve() in field_block.inc: blob, z, then every net's activations
  int64_t widths = 2 * pad8(3 * arch.bins);
  for (const Net* net : {&arch.geo, &arch.color, &arch.sem}) {
    if (net->n_layers == 0) continue;
    widths += pad8(net->in[0]);
    for (int j = 0; j < net->n_layers; ++j) widths += pad8(net->out[j]);
  }
  return int64_t(kBlock) * widths;
}

int64_t scratch_floats(const Arch& arch) {  // carve() in field_block.inc takes these widths
  int64_t widths = 2 * pad8(3 * arch.bins) + pad8(arch.color.in[0]) + pad8(arch.geo.in[0]);
  int mw = 0;
  for (const Net* net : {&arch.geo, &arch.color, &arch.sem}) {
    if (net->n_layers == 0) continue;
    widths += pad8(net->in[0]);
    for (int j = 0; j < net->n_layers; ++j) {
      widths += pad8(net->out[j]);
      mw = std::max(mw, std::max(net->in[j], net->out[j]));
    }
  }
  return int64_t(kBlock) * (widths + 2 * pad8(mw));
}

const BlockKernels& kernels() {
  static const BlockKernels* k = [] {
    const char* forced = std::getenv("SLC2_FIELD_ISA");  // "baseline": for testing the two builds against each other
    if (forced != nullptr && std::strcmp(forced, "baseline") == 0) return &kernels_baseline();
    const BlockKernels* a = kernels_avx2();
    return (a != nullptr && cpu_has_avx2()) ? a : &kernels_baseline();
  }();
  return *k;
}

const char* isa_in_use() { return kernels().isa; }

void forward_cpu(const hashgrid::Layout& lay, const Arch& arch, const float* u, int64_t n, const float* table,
                 const float* weights, float* code, float* sdf, float* rgb, float* logits, float* jac, float* acts,
                 int n_threads) {
  if (n == 0) return;
  if (jac != nullptr)
    hashgrid::forward_jacobian_cpu(lay, u, n, table, code, jac, n_threads);
  else
    hashgrid::forward_cpu(lay, u, n, table, code, n_threads);
  std::vector<float> prep(arch.n_prepared);
  prepare(arch, weights, prep.data());
  const BlockKernels& k = kernels();
  const int64_t n_blocks = (n + kBlock - 1) / kBlock;
  const int64_t sf = scratch_floats(arch);
  const int C = arch.has_sem ? arch.sem.width_out() : 0;
#pragma omp parallel num_threads(threads_for(n, n_threads))
  {
    std::vector<float> scratch(sf);
#pragma omp for schedule(dynamic, 16)
    for (int64_t blk = 0; blk < n_blocks; ++blk) {
      const int64_t p0 = blk * kBlock;
      const int m = static_cast<int>(std::min<int64_t>(kBlock, n - p0));
      float* block_acts = acts != nullptr ? acts + blk * act_floats(arch) : nullptr;
      // A short last block leaves rows unwritten: zeros there, so the saved activations are all defined.
      if (block_acts != nullptr && m < kBlock) std::memset(block_acts, 0, sizeof(float) * size_t(act_floats(arch)));
      k.forward(arch, u + 3 * p0, code + p0 * arch.lf, m, prep.data(), scratch.data(), block_acts, sdf + p0,
                rgb + 3 * p0, logits != nullptr ? logits + p0 * C : nullptr);
    }
  }
}

void backward_cpu(const hashgrid::Layout& lay, const Arch& arch, const float* u, int64_t n, const float* table,
                  const float* weights, const float* code, const float* jac, const float* acts, const float* grad_sdf,
                  const float* grad_rgb, const float* grad_logits, float* grad_weights, float* grad_table,
                  uint8_t* touched, float* grad_u, int n_threads) {
  if (grad_weights != nullptr) std::memset(grad_weights, 0, sizeof(float) * size_t(arch.n_weights));
  if (grad_u != nullptr) std::memset(grad_u, 0, sizeof(float) * 3 * size_t(n));
  if (n == 0) return;
  std::vector<float> prep(arch.n_prepared);
  prepare(arch, weights, prep.data());
  const BlockKernels& k = kernels();
  const int64_t n_groups = (n + kGroup - 1) / kGroup;
  const int64_t sf = scratch_floats(arch);
  const int C = arch.has_sem ? arch.sem.width_out() : 0;
  const float* gl = arch.has_sem ? grad_logits : nullptr;
  std::vector<float> grad_code(size_t(n) * arch.lf);
  std::vector<float> du_blob(size_t(n) * 3);
  const int64_t G = arch.n_grad_pad;
  std::vector<float> partial(grad_weights != nullptr ? size_t(n_groups) * G : 0);
  std::vector<float> total(grad_weights != nullptr ? size_t(G) : 0);
  const int nt = threads_for(n, n_threads);
#pragma omp parallel num_threads(nt)
  {
    std::vector<float> scratch(sf);
#pragma omp for schedule(dynamic, 1)
    for (int64_t g = 0; g < n_groups; ++g) {
      float* gw = grad_weights != nullptr ? partial.data() + g * G : nullptr;
      const int64_t end = std::min<int64_t>(n, (g + 1) * kGroup);
      for (int64_t p0 = g * kGroup; p0 < end; p0 += kBlock) {
        const int m = static_cast<int>(std::min<int64_t>(kBlock, end - p0));
        k.backward(arch, u + 3 * p0, code + p0 * arch.lf, m, prep.data(),
                   acts != nullptr ? acts + (p0 / kBlock) * act_floats(arch) : nullptr,
                   grad_sdf ? grad_sdf + p0 : nullptr,
                   grad_rgb ? grad_rgb + 3 * p0 : nullptr, gl ? gl + p0 * C : nullptr, scratch.data(), gw,
                   grad_code.data() + p0 * arch.lf, du_blob.data() + 3 * p0);
      }
    }
    if (grad_weights != nullptr) {
      // Groups in order, whatever thread computed them.
#pragma omp for schedule(static)
      for (int64_t i = 0; i < G; ++i) {
        float s = 0.0f;
        for (int64_t g = 0; g < n_groups; ++g) s += partial[size_t(g) * G + i];
        total[i] = s;
      }
    }
  }
  if (grad_weights != nullptr)  // the padded layout back to torch's W [out, in], b [out]
    for (const Net* net : {&arch.geo, &arch.color, &arch.sem})
      for (int j = 0; j < net->n_layers; ++j) {
        const int in = net->in[j], out = net->out[j], in8 = pad8(in);
        for (int o = 0; o < out; ++o) {
          for (int i = 0; i < in; ++i)
            grad_weights[net->w[j] + int64_t(o) * in + i] = total[net->gw[j] + int64_t(o) * in8 + i];
          grad_weights[net->b[j] + o] = total[net->gb[j] + o];
        }
      }
  const bool by_jacobian = jac != nullptr && grad_table == nullptr && grad_u != nullptr;
  if (!by_jacobian && (grad_table != nullptr || grad_u != nullptr))
    hashgrid::backward_cpu(lay, u, n, table, grad_code.data(), grad_table, grad_u, touched, n_threads);
  if (by_jacobian) {
    const int lf = arch.lf;
#pragma omp parallel for schedule(static) num_threads(nt)
    for (int64_t i = 0; i < n; ++i) {
      float d[3] = {0.0f, 0.0f, 0.0f};
      const float* gc = grad_code.data() + i * lf;
      const float* j = jac + i * lf * 3;
      for (int k = 0; k < lf; ++k)
        for (int a = 0; a < 3; ++a) d[a] += gc[k] * j[k * 3 + a];
      for (int a = 0; a < 3; ++a) grad_u[i * 3 + a] = d[a] + du_blob[i * 3 + a];
    }
  } else if (grad_u != nullptr) {
    for (int64_t i = 0; i < 3 * n; ++i) grad_u[i] += du_blob[i];
  }
}

}  // namespace field
}  // namespace slc2
