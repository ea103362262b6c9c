// The Diffusion Mixer at inference as two CPU operators: the blocks' modulations of a whole DDIM run
// (mixer_modulations: the timestep MLP and projection, the condition's projection, each block's modulation MLP), and
// one denoising step with those modulations given (mixer_step: the input projection, the blocks' temporal mixing,
// channel mixing and gated modulation, the output projection).
//
// Built on first use by lerobot_pocketdp3/network/native.py, in one library with the other operators; registered as
// torch.ops.lerobot_pocketdp3, each with a Meta kernel so that torch.compile can place it in a program.
//
// In a step, a chunk's activations (H x D floats) stay in the thread's buffers. Every Linear of the blocks is one
// product Y (N x L) = W (N x K) @ X (K x L) + bias with W the Linear's own (out, in) weight: the temporal MLP's on the
// chunk as it is (H x D, L = D), the channel MLP's on its transpose (D x H, L = H). The product's kernel holds a tile
// of 4 rows x 16 columns of Y in vector registers, so each weight is read once per tile. The modulations' Linears
// act on a few rows (S timesteps x B chunks): each output is a dot product along the weight's contiguous rows. SiLU's
// exp is a polynomial (below) that vectorizes. A step spreads the batch's chunks over torch's threads.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <vector>

namespace {

typedef float v8 __attribute__((vector_size(32)));
typedef float v8u __attribute__((vector_size(32), aligned(4)));  // an unaligned load or store
typedef int32_t v8i __attribute__((vector_size(32)));

inline v8 splat(float a) { return v8{a, a, a, a, a, a, a, a}; }

// Lanes of a where mask is set (all bits, as a comparison sets them), of b elsewhere.
inline v8 select(v8i mask, v8 a, v8 b) {
  return reinterpret_cast<v8>((reinterpret_cast<v8i>(a) & mask) | (reinterpret_cast<v8i>(b) & ~mask));
}

// exp(x): x = n ln2 + r with |r| <= ln2 / 2 (ln2 in two parts), exp(r) by its Taylor polynomial of degree 7, times
// 2^n put in the exponent bits: within 1e-7 of exp, relative, on [-87, 88] (SiLU within 1.5e-7; checked against
// double-precision exp on a grid of steps of 0.0007). x is clamped to
// [-87, 88], where 2^n is a normal float; SiLU, its only user here, is 0 or x to float precision beyond that. n is
// rounded to nearest by adding and subtracting 1.5 * 2^23 (exact for |x log2 e| < 2^22).
inline v8 exp_v8(v8 x) {
  const v8 lo = splat(-87.f), hi = splat(88.f), shift = splat(12582912.f);
  x = select(x < lo, lo, x);
  x = select(x > hi, hi, x);
  const v8 nf = (x * splat(1.44269504088896341f) + shift) - shift;
  const v8i n = __builtin_convertvector(nf, v8i);
  const v8 r = (x - nf * splat(0.693145751953125f)) - nf * splat(1.428606765330187045e-06f);
  v8 p = splat(1.f / 5040.f);
  p = p * r + splat(1.f / 720.f);
  p = p * r + splat(1.f / 120.f);
  p = p * r + splat(1.f / 24.f);
  p = p * r + splat(1.f / 6.f);
  p = p * r + splat(0.5f);
  p = p * r + splat(1.f);
  p = p * r + splat(1.f);
  const v8i exponent = (n + v8i{127, 127, 127, 127, 127, 127, 127, 127}) << 23;
  return p * reinterpret_cast<v8>(exponent);
}

inline v8 silu_v8(v8 x) { return x / (splat(1.f) + exp_v8(-x)); }

inline float silu(float x) { return silu_v8(splat(x))[0]; }

// Rows [r0, r0 + R) and columns [c0, c0 + 8 V) of Y = W @ X + bias (SiLU after, with Silu).
template <int R, int V, bool Silu>
inline void tile(const float* __restrict w, const float* __restrict bias, const float* __restrict x,
                 float* __restrict y, int64_t k, int64_t l, int64_t r0, int64_t c0) {
  v8 acc[R][V];
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v) acc[r][v] = splat(bias[r0 + r]);
  for (int64_t j = 0; j < k; ++j) {
    v8 xv[V];
    for (int v = 0; v < V; ++v) xv[v] = *reinterpret_cast<const v8u*>(x + j * l + c0 + 8 * v);
    for (int r = 0; r < R; ++r) {
      const float a = w[(r0 + r) * k + j];
      for (int v = 0; v < V; ++v) acc[r][v] += splat(a) * xv[v];
    }
  }
  for (int r = 0; r < R; ++r)
    for (int v = 0; v < V; ++v)
      *reinterpret_cast<v8u*>(y + (r0 + r) * l + c0 + 8 * v) = Silu ? silu_v8(acc[r][v]) : acc[r][v];
}

template <int R, bool Silu>
inline void row_block(const float* w, const float* bias, const float* x, float* y, int64_t k, int64_t l, int64_t r0) {
  int64_t c0 = 0;
  for (; c0 + 16 <= l; c0 += 16) tile<R, 2, Silu>(w, bias, x, y, k, l, r0, c0);
  for (; c0 + 8 <= l; c0 += 8) tile<R, 1, Silu>(w, bias, x, y, k, l, r0, c0);
  for (; c0 < l; ++c0)  // the columns past the last multiple of 8
    for (int r = 0; r < R; ++r) {
      float v = bias[r0 + r];
      for (int64_t j = 0; j < k; ++j) v += w[(r0 + r) * k + j] * x[j * l + c0];
      y[(r0 + r) * l + c0] = Silu ? silu(v) : v;
    }
}

// Y (n x l) = W (n x k) @ X (k x l) + bias (n), then SiLU with Silu; rows of X and Y are contiguous.
template <bool Silu>
void linear(const float* w, const float* bias, const float* x, float* y, int64_t n, int64_t k, int64_t l) {
  int64_t r0 = 0;
  for (; r0 + 4 <= n; r0 += 4) row_block<4, Silu>(w, bias, x, y, k, l, r0);
  for (; r0 < n; ++r0) row_block<1, Silu>(w, bias, x, y, k, l, r0);
}

// LayerNorm over each of the h rows of width d: x (h x d) -> y.
void layer_norm(const float* x, const float* gamma, const float* beta, float eps, float* y, int64_t h, int64_t d) {
  for (int64_t t = 0; t < h; ++t) {
    const float* row = x + t * d;
    float sum = 0.f;
#pragma omp simd reduction(+ : sum)
    for (int64_t c = 0; c < d; ++c) sum += row[c];
    const float mean = sum / static_cast<float>(d);
    float squares = 0.f;
#pragma omp simd reduction(+ : squares)
    for (int64_t c = 0; c < d; ++c) squares += (row[c] - mean) * (row[c] - mean);
    const float inv = 1.f / std::sqrt(squares / static_cast<float>(d) + eps);
#pragma omp simd
    for (int64_t c = 0; c < d; ++c) y[t * d + c] = (row[c] - mean) * inv * gamma[c] + beta[c];
  }
}

inline float lanes_sum(v8 v) { return ((v[0] + v[4]) + (v[1] + v[5])) + ((v[2] + v[6]) + (v[3] + v[7])); }

// y (m x n) = x (m x k) @ W (n x k)^T + bias (n), then SiLU with Silu: for a few rows of x, each output a dot product
// along the rows of x and W (contiguous), two rows of x and four of W at once.
template <bool Silu>
void linear_few_rows(const float* __restrict x, const float* __restrict w, const float* __restrict bias,
                     float* __restrict y, int64_t m, int64_t n, int64_t k) {
  const int64_t kv = k / 8 * 8;
  for (int64_t i0 = 0; i0 < m; i0 += 2) {
    const int64_t rows = std::min<int64_t>(2, m - i0);
    for (int64_t j0 = 0; j0 < n; j0 += 4) {
      const int64_t cols = std::min<int64_t>(4, n - j0);
      v8 acc[2][4] = {};
      for (int64_t c = 0; c < kv; c += 8) {
        v8 wv[4];
        for (int64_t j = 0; j < 4; ++j)  // rows past n read row j0 again (never stored)
          wv[j] = *reinterpret_cast<const v8u*>(w + (j0 + (j < cols ? j : 0)) * k + c);
        for (int64_t i = 0; i < 2; ++i) {
          const v8 xv = *reinterpret_cast<const v8u*>(x + (i0 + (i < rows ? i : 0)) * k + c);
          for (int64_t j = 0; j < 4; ++j) acc[i][j] += xv * wv[j];
        }
      }
      for (int64_t i = 0; i < rows; ++i)
        for (int64_t j = 0; j < cols; ++j) {
          float v = lanes_sum(acc[i][j]);
          for (int64_t c = kv; c < k; ++c) v += x[(i0 + i) * k + c] * w[(j0 + j) * k + c];
          v += bias[j0 + j];
          y[(i0 + i) * n + j0 + j] = Silu ? silu(v) : v;
        }
    }
  }
}

constexpr int64_t kHead = 8;  // timestep_mlp W1, b1, W2, b2; timestep_proj W, b; cond_proj W, b
constexpr int64_t kPerModulation = 4;  // a block's modulation MLP: W1, b1, W2, b2

std::vector<at::Tensor> float_cpu_contiguous(at::TensorList weights, const char* op) {
  std::vector<at::Tensor> held;  // contiguous float32 CPU copies where needed, alive for the call
  held.reserve(weights.size());
  for (const at::Tensor& w : weights) {
    TORCH_CHECK(w.device().is_cpu() && w.scalar_type() == at::kFloat, op, " needs float32 CPU weights, got ",
                w.scalar_type(), " on ", w.device());
    held.push_back(w.contiguous());
  }
  return held;
}

void check_linear(const at::Tensor& w, const at::Tensor& b, int64_t in, const char* name) {
  TORCH_CHECK(w.dim() == 2 && w.size(1) == in && b.dim() == 1 && b.size(0) == w.size(0), name,
              " must be a Linear of ", in, " inputs, got a weight ", w.sizes(), " and a bias ", b.sizes());
}

// global_cond (B, G), embeddings (S, E) -> (K, S, B, 3D): c = timestep_proj(timestep_mlp(embeddings))[s] +
// cond_proj(global_cond)[b], then each block's modulation MLP (Linear, SiLU, Linear) on c.
at::Tensor mixer_modulations(const at::Tensor& global_cond, const at::Tensor& embeddings, at::TensorList weights) {
  TORCH_CHECK(global_cond.device().is_cpu() && embeddings.device().is_cpu(), "mixer_modulations runs on the CPU, got ",
              global_cond.device(), " and ", embeddings.device());
  TORCH_CHECK(global_cond.scalar_type() == at::kFloat && embeddings.scalar_type() == at::kFloat,
              "mixer_modulations needs float32, got ", global_cond.scalar_type(), " and ", embeddings.scalar_type());
  TORCH_CHECK(global_cond.dim() == 2 && embeddings.dim() == 2, "global_cond must be (B, G) and embeddings (S, E), got ",
              global_cond.sizes(), " and ", embeddings.sizes());
  TORCH_CHECK(weights.size() >= kHead + kPerModulation && (weights.size() - kHead) % kPerModulation == 0,
              "weights must be the timestep MLP's 4, the timestep and condition projections' 4 and 4 per block, got ",
              weights.size());
  const std::vector<at::Tensor> held = float_cpu_contiguous(weights, "mixer_modulations");
  auto p = [&](int64_t i) { return held[i].data_ptr<float>(); };
  const int64_t b = global_cond.size(0), g = global_cond.size(1), s = embeddings.size(0), e = embeddings.size(1);
  const int64_t n_blocks = static_cast<int64_t>(weights.size() - kHead) / kPerModulation;
  check_linear(held[0], held[1], e, "timestep_mlp[0]");
  const int64_t e_hidden = held[0].size(0);
  check_linear(held[2], held[3], e_hidden, "timestep_mlp[2]");
  check_linear(held[4], held[5], held[2].size(0), "timestep_proj");
  const int64_t d = held[4].size(0);
  check_linear(held[6], held[7], g, "cond_proj");
  TORCH_CHECK(held[6].size(0) == d, "cond_proj must give ", d, " outputs (the timestep projection's), got ",
              held[6].size(0));
  const int64_t hidden = held[kHead].size(0), width = held[kHead + 2].size(0);
  for (int64_t blk = 0; blk < n_blocks; ++blk) {
    const int64_t o = kHead + kPerModulation * blk;
    check_linear(held[o], held[o + 1], d, "a block's modulation[0]");
    check_linear(held[o + 2], held[o + 3], hidden, "a block's modulation[2]");
    TORCH_CHECK(held[o].size(0) == hidden && held[o + 2].size(0) == width,
                "the blocks' modulation MLPs must have one shape, got block ", blk, "'s ", held[o].sizes(), " and ",
                held[o + 2].sizes());
  }
  const at::Tensor cond = global_cond.contiguous();
  const at::Tensor emb = embeddings.contiguous();
  std::vector<float> t_hidden(s * e_hidden), t_out(s * held[2].size(0)), t_proj(s * d), c_proj(b * d), c(s * b * d);
  linear_few_rows<true>(emb.data_ptr<float>(), p(0), p(1), t_hidden.data(), s, e_hidden, e);
  linear_few_rows<false>(t_hidden.data(), p(2), p(3), t_out.data(), s, held[2].size(0), e_hidden);
  linear_few_rows<false>(t_out.data(), p(4), p(5), t_proj.data(), s, d, held[2].size(0));
  linear_few_rows<false>(cond.data_ptr<float>(), p(6), p(7), c_proj.data(), b, d, g);
  for (int64_t si = 0; si < s; ++si)
    for (int64_t bi = 0; bi < b; ++bi)
      for (int64_t j = 0; j < d; ++j) c[(si * b + bi) * d + j] = t_proj[si * d + j] + c_proj[bi * d + j];
  at::Tensor out = at::empty({n_blocks, s, b, width}, global_cond.options());
  float* op = out.data_ptr<float>();
  const int64_t rows = s * b;
  // the blocks spread over torch's threads: their weights (most of the bytes read) are streamed side by side
  at::parallel_for(0, n_blocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> h(rows * hidden);
    for (int64_t blk = begin; blk < end; ++blk) {
      const int64_t o = kHead + kPerModulation * blk;
      linear_few_rows<true>(c.data(), p(o), p(o + 1), h.data(), rows, hidden, d);
      linear_few_rows<false>(h.data(), p(o + 2), p(o + 3), op + blk * rows * width, rows, width, hidden);
    }
  });
  return out;
}

at::Tensor mixer_modulations_meta(const at::Tensor& global_cond, const at::Tensor& embeddings, at::TensorList weights) {
  const int64_t n_blocks = static_cast<int64_t>(weights.size() - kHead) / kPerModulation;
  return at::empty({n_blocks, embeddings.size(0), global_cond.size(0), weights[kHead + 2].size(0)},
                   global_cond.options());
}

constexpr int64_t kPerBlock = 12;  // norm_temporal w, b; temporal_mlp W1, b1, W2, b2; norm_channel w, b; channel_mlp ...

at::Tensor mixer_step(const at::Tensor& sample, const at::Tensor& modulation, at::TensorList weights,
                      at::ArrayRef<double> eps) {
  TORCH_CHECK(sample.device().is_cpu() && modulation.device().is_cpu(), "mixer_step runs on the CPU, got ",
              sample.device(), " and ", modulation.device());
  TORCH_CHECK(sample.scalar_type() == at::kFloat && modulation.scalar_type() == at::kFloat,
              "mixer_step needs float32, got ", sample.scalar_type(), " and ", modulation.scalar_type());
  TORCH_CHECK(sample.dim() == 3, "sample must be (B, H, A), got ", sample.sizes());
  TORCH_CHECK(weights.size() >= 4 && (weights.size() - 4) % kPerBlock == 0,
              "weights must be the input projection's 2, 12 per block and the output projection's 2, got ",
              weights.size());
  const int64_t n_blocks = static_cast<int64_t>(weights.size() - 4) / kPerBlock;
  TORCH_CHECK(static_cast<int64_t>(eps.size()) == 2 * n_blocks, "eps must hold 2 per block (", 2 * n_blocks,
              "), got ", eps.size());
  const int64_t b = sample.size(0), h = sample.size(1), a = sample.size(2);
  const int64_t d = weights[0].size(0);
  TORCH_CHECK(modulation.dim() == 3 && modulation.size(0) == n_blocks && modulation.size(1) == b &&
                  modulation.size(2) == 3 * d,
              "modulation must be (blocks, B, 3 D) = (", n_blocks, ", ", b, ", ", 3 * d, "), got ",
              modulation.sizes());
  const std::vector<at::Tensor> held = float_cpu_contiguous(weights, "mixer_step");
  auto p = [&](int64_t i) { return held[i].data_ptr<float>(); };
  const int64_t ht = weights[4].size(0), dc = weights[10].size(0);  // the temporal and channel MLPs' hidden widths
  TORCH_CHECK(weights[0].sizes() == at::IntArrayRef({d, a}), "input projection must be (D, A) = (", d, ", ", a,
              "), got ", weights[0].sizes());
  check_linear(held[0], held[1], a, "input_proj");
  for (int64_t blk = 0; blk < n_blocks; ++blk) {
    const int64_t o = 2 + kPerBlock * blk;
    TORCH_CHECK(weights[o + 2].sizes() == at::IntArrayRef({ht, h}) && weights[o + 4].sizes() == at::IntArrayRef({h, ht}) &&
                    weights[o + 8].sizes() == at::IntArrayRef({dc, d}) &&
                    weights[o + 10].sizes() == at::IntArrayRef({d, dc}),
                "block ", blk, "'s MLP weights do not fit a chunk of horizon ", h, " and width ", d);
    for (const int64_t norm : {o, o + 6})
      TORCH_CHECK(held[norm].sizes() == at::IntArrayRef({d}) && held[norm + 1].sizes() == at::IntArrayRef({d}),
                  "block ", blk, "'s LayerNorms must have ", d, " weights and biases, got ", held[norm].sizes(), " and ",
                  held[norm + 1].sizes());
    for (const int64_t linear : {o + 2, o + 4, o + 8, o + 10})
      check_linear(held[linear], held[linear + 1], held[linear].size(1), "a block's MLP Linear");
  }
  TORCH_CHECK(weights[2 + kPerBlock * n_blocks].sizes() == at::IntArrayRef({a, d}),
              "output projection must be (A, D) = (", a, ", ", d, "), got ", weights[2 + kPerBlock * n_blocks].sizes());
  check_linear(held[2 + kPerBlock * n_blocks], held[3 + kPerBlock * n_blocks], d, "output_proj");

  const at::Tensor s = sample.contiguous();
  const at::Tensor m = modulation.contiguous();
  at::Tensor out = at::empty({b, h, a}, sample.options());
  const float* sp = s.data_ptr<float>();
  const float* mp = m.data_ptr<float>();
  float* op = out.data_ptr<float>();
  at::parallel_for(0, b, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> x(h * d), xn(h * d), xt(d * h), hidden(std::max(ht * d, dc * h)), mixed(h * d);
    for (int64_t bi = begin; bi < end; ++bi) {
      const float* in_w = p(0);
      const float* in_b = p(1);
      for (int64_t t = 0; t < h; ++t)
        for (int64_t c = 0; c < d; ++c) {
          float v = in_b[c];
          for (int64_t j = 0; j < a; ++j) v += sp[(bi * h + t) * a + j] * in_w[c * a + j];
          x[t * d + c] = v;
        }
      for (int64_t blk = 0; blk < n_blocks; ++blk) {
        const int64_t o = 2 + kPerBlock * blk;
        // temporal: x += (W2 @ SiLU(W1 @ LN(x) + b1) + b2), mixing the H steps of each channel
        layer_norm(x.data(), p(o), p(o + 1), static_cast<float>(eps[2 * blk]), xn.data(), h, d);
        linear<true>(p(o + 2), p(o + 3), xn.data(), hidden.data(), ht, h, d);
        linear<false>(p(o + 4), p(o + 5), hidden.data(), mixed.data(), h, ht, d);
        for (int64_t i = 0; i < h * d; ++i) x[i] += mixed[i];
        // channel: x += (W2 @ SiLU(W1 @ LN(x)^T + b1) + b2)^T, mixing the D channels of each step
        layer_norm(x.data(), p(o + 6), p(o + 7), static_cast<float>(eps[2 * blk + 1]), xn.data(), h, d);
        for (int64_t t = 0; t < h; ++t)
          for (int64_t c = 0; c < d; ++c) xt[c * h + t] = xn[t * d + c];
        linear<true>(p(o + 8), p(o + 9), xt.data(), hidden.data(), dc, d, h);
        linear<false>(p(o + 10), p(o + 11), hidden.data(), xt.data(), d, dc, h);
        // x + gate * (x * (1 + scale) + shift), modulation = [gate, scale, shift]
        const float* gate = mp + (blk * b + bi) * 3 * d;
        const float* scale = gate + d;
        const float* shift = gate + 2 * d;
        for (int64_t t = 0; t < h; ++t)
#pragma omp simd
          for (int64_t c = 0; c < d; ++c) {
            const float v = x[t * d + c] + xt[c * h + t];
            x[t * d + c] = v + gate[c] * (v * (1.f + scale[c]) + shift[c]);
          }
      }
      const float* out_w = p(2 + kPerBlock * n_blocks);
      const float* out_b = p(3 + kPerBlock * n_blocks);
      for (int64_t t = 0; t < h; ++t)
        for (int64_t j = 0; j < a; ++j) {
          float v = 0.f;
#pragma omp simd reduction(+ : v)
          for (int64_t c = 0; c < d; ++c) v += x[t * d + c] * out_w[j * d + c];
          op[(bi * h + t) * a + j] = v + out_b[j];
        }
    }
  });
  return out;
}

at::Tensor mixer_step_meta(const at::Tensor& sample, const at::Tensor& modulation, at::TensorList weights,
                           at::ArrayRef<double> eps) {
  return at::empty_like(sample, sample.options(), at::MemoryFormat::Contiguous);
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(lerobot_pocketdp3, m) {
  m.def("mixer_modulations(Tensor global_cond, Tensor embeddings, Tensor[] weights) -> Tensor");
  m.def("mixer_step(Tensor sample, Tensor modulation, Tensor[] weights, float[] eps) -> Tensor");
}

TORCH_LIBRARY_IMPL(lerobot_pocketdp3, CPU, m) {
  m.impl("mixer_modulations", &mixer_modulations);
  m.impl("mixer_step", &mixer_step);
}

TORCH_LIBRARY_IMPL(lerobot_pocketdp3, Meta, m) {
  m.impl("mixer_modulations", &mixer_modulations_meta);
  m.impl("mixer_step", &mixer_step_meta);
}
