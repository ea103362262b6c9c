// The winner search of PointCloudEncoder as one CPU operator: the per-point MLP (Linear, LayerNorm, ReLU per layer)
// over every point, each channel's maximum over a cloud's points with its first arg-max point, and the winning
// points with what the backward pass needs at them, without autograd.
//
// Built on first use by lerobot_pocketdp3/network/native.py; registered as torch.ops.lerobot_pocketdp3.
//
// The threads take whole clouds. For one cloud, each layer's Linear is one ATen matrix product (single-threaded
// inside the parallel region) into buffers of the thread's own, then one pass per row adds the bias and normalizes,
// applying ReLU (earlier layers) or, for the last layer, folding the row into the cloud's running maxima. A cloud's
// activations stay in the thread's cache, and the last layer's are never written out. The cloud's winners (its
// positive channels' arg-max points, each once, in order) and their earlier layers' Linear outputs then go to the
// cloud's slot of a staging buffer, from which one pass packs every cloud's rows in order.
//
// The maximum and arg-max follow torch.max: the first point holding the maximum, and the first NaN if any.

#include <ATen/ATen.h>
#include <ATen/Parallel.h>
#include <torch/library.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <limits>
#include <vector>

namespace {

// Adds the bias to the row in place and returns the LayerNorm's 1 / std of the row (its mean goes to *mean).
inline float bias_and_moments(float* row, int64_t width, const float* bias, float eps, float* mean) {
  float sum = 0.f;
#pragma omp simd reduction(+ : sum)
  for (int64_t c = 0; c < width; ++c) {
    row[c] += bias[c];
    sum += row[c];
  }
  const float mu = sum / static_cast<float>(width);
  float squares = 0.f;
#pragma omp simd reduction(+ : squares)
  for (int64_t c = 0; c < width; ++c) {
    const float d = row[c] - mu;
    squares += d * d;
  }
  *mean = mu;
  return 1.f / std::sqrt(squares / static_cast<float>(width) + eps);
}

struct Layer {
  at::Tensor weight_t;  // (C_{l-1}, C_l), a transposed view of the Linear weight
  const float* bias;
  const float* norm_weight;
  const float* norm_bias;
  float eps;
  int64_t width;
};

// points (B, N, C_0) float32; params: per layer Linear weight (C_l, C_{l-1}), Linear bias, LayerNorm weight, LayerNorm
// bias (C_l); eps: per layer; bucket >= 1. Returns
//   positive (B, C) bool: the channel's maximum is > 0 or NaN;
//   winners (K',) int64: sorted flat indices into the B * N points of the points holding some positive channel's
//     maximum, each once, padded to K', a multiple of `bucket`, with copies of the first;
//   slots (B, C) int64: each positive channel's row in `winners` (0 where not positive);
//   maxima (B, C): each channel's maximum over the cloud's points, before the last ReLU;
//   normalized (B, C): the last LayerNorm's (z - mean) * rstd at each channel's arg-max point;
//   rstd (K',): the last LayerNorm's 1 / std at each winner;
//   then with keep_pre_norm each earlier layer's Linear output at the winners (K', C_l).
std::vector<at::Tensor> pointnet_winner_search(const at::Tensor& points, at::TensorList params, at::ArrayRef<double> eps,
                                               bool keep_pre_norm, int64_t bucket) {
  TORCH_CHECK(points.dim() == 3 && points.scalar_type() == at::kFloat && points.device().is_cpu(),
              "pointnet_winner_search takes float32 CPU points (B, N, C), got ", points.sizes(), " ",
              points.scalar_type(), " on ", points.device());
  TORCH_CHECK(!params.empty() && params.size() % 4 == 0 && eps.size() * 4 == params.size(),
              "pointnet_winner_search takes 4 parameters and one eps per layer, got ", params.size(),
              " parameters and ", eps.size(), " eps");
  TORCH_CHECK(bucket >= 1, "pointnet_winner_search needs bucket >= 1, got ", bucket);
  const int64_t batch = points.size(0), n_points = points.size(1);
  const int64_t n_layers = static_cast<int64_t>(params.size()) / 4;
  std::vector<Layer> layers;
  int64_t in_width = points.size(2), max_width = 0;
  for (int64_t l = 0; l < n_layers; ++l) {
    const at::Tensor& w = params[4 * l];
    TORCH_CHECK(w.dim() == 2 && w.size(1) == in_width && w.scalar_type() == at::kFloat && w.device().is_cpu(),
                "layer ", l, ": a float32 CPU weight (C_l, ", in_width, ") expected, got ", w.sizes(), " ",
                w.scalar_type());
    for (int64_t k = 1; k < 4; ++k) {
      const at::Tensor& p = params[4 * l + k];
      TORCH_CHECK(p.dim() == 1 && p.size(0) == w.size(0) && p.scalar_type() == at::kFloat && p.is_contiguous() &&
                      p.device().is_cpu(),
                  "layer ", l, ": contiguous float32 CPU vectors of ", w.size(0), " expected, got ", p.sizes());
    }
    layers.push_back({w.t(), params[4 * l + 1].data_ptr<float>(), params[4 * l + 2].data_ptr<float>(),
                      params[4 * l + 3].data_ptr<float>(), static_cast<float>(eps[l]), w.size(0)});
    max_width = std::max(max_width, w.size(0));
    in_width = w.size(0);
  }
  const int64_t width = layers.back().width;
  const int64_t kept_layers = keep_pre_norm ? n_layers - 1 : 0;
  const auto options = points.options();
  const auto long_options = options.dtype(at::kLong);
  const int64_t capacity = std::min(n_points, width);  // winners per cloud, at most
  auto maxima = at::empty({batch, width}, options);
  auto normalized = at::empty({batch, width}, options);
  auto positive = at::empty({batch, width}, options.dtype(at::kBool));
  auto slots = at::empty({batch, width}, long_options);
  auto counts = at::zeros({batch}, long_options);
  auto staged_winners = at::empty({batch, capacity}, long_options);
  auto staged_rstd = at::empty({batch, capacity}, options);
  std::vector<at::Tensor> staged_rows;
  for (int64_t l = 0; l < kept_layers; ++l) staged_rows.push_back(at::empty({batch, capacity, layers[l].width}, options));
  const auto flat_points = points.contiguous().view({batch * n_points, points.size(2)});

  at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
    std::vector<at::Tensor> z;  // each layer's Linear output for one cloud (N, C_l)
    for (const auto& layer : layers) z.push_back(at::empty({n_points, layer.width}, options));
    auto activations = at::empty({n_points, max_width}, options);
    std::vector<float> run_max(width), run_x(width), rstd(n_points);
    std::vector<int64_t> arg(width), rank(n_points);
    std::vector<char> wins(n_points);
    for (int64_t b = begin; b < end; ++b) {
      at::Tensor input = flat_points.narrow(0, b * n_points, n_points);
      for (int64_t l = 0; l < n_layers; ++l) {
        const Layer& layer = layers[l];
        const int64_t w = layer.width;
        at::mm_out(z[l], input, layer.weight_t);
        float* zp = z[l].data_ptr<float>();
        if (l + 1 < n_layers) {
          float* hp = activations.data_ptr<float>();
          for (int64_t n = 0; n < n_points; ++n) {
            float* row = zp + n * w;
            float mean;
            const float r = bias_and_moments(row, w, layer.bias, layer.eps, &mean);
            float* out = hp + n * w;
#pragma omp simd
            for (int64_t c = 0; c < w; ++c) {
              const float y = (row[c] - mean) * r * layer.norm_weight[c] + layer.norm_bias[c];
              out[c] = y < 0.f ? 0.f : y;  // ReLU, NaN kept as torch keeps it
            }
          }
          input = activations.view({-1}).narrow(0, 0, n_points * w).view({n_points, w});
          continue;
        }
        std::fill(run_max.begin(), run_max.end(), -std::numeric_limits<float>::infinity());
        std::fill(run_x.begin(), run_x.end(), 0.f);
        std::fill(arg.begin(), arg.end(), 0);
        float* m = run_max.data();
        float* x_at = run_x.data();
        int64_t* at = arg.data();
        for (int64_t n = 0; n < n_points; ++n) {
          float* row = zp + n * w;
          float mean;
          const float r = bias_and_moments(row, w, layer.bias, layer.eps, &mean);
          rstd[n] = r;
#pragma omp simd
          for (int64_t c = 0; c < w; ++c) {
            const float x = (row[c] - mean) * r;
            const float y = x * layer.norm_weight[c] + layer.norm_bias[c];
            const bool up = (y > m[c]) | ((y != y) & (m[c] == m[c]));
            m[c] = up ? y : m[c];
            x_at[c] = up ? x : x_at[c];
            at[c] = up ? n : at[c];
          }
        }
      }
      // The cloud's winners in order, each positive channel's rank among them, and what is kept at them.
      std::fill(wins.begin(), wins.end(), 0);
      bool* pos = positive.data_ptr<bool>() + b * width;
      for (int64_t c = 0; c < width; ++c) {
        pos[c] = !(run_max[c] <= 0.f);
        if (pos[c]) wins[arg[c]] = 1;
      }
      int64_t k = 0;
      int64_t* staged = staged_winners.data_ptr<int64_t>() + b * capacity;
      float* staged_r = staged_rstd.data_ptr<float>() + b * capacity;
      for (int64_t n = 0; n < n_points; ++n) {
        if (!wins[n]) continue;
        rank[n] = k;
        staged[k] = b * n_points + n;
        staged_r[k] = rstd[n];
        for (int64_t l = 0; l < kept_layers; ++l) {
          const int64_t w = layers[l].width;
          std::memcpy(staged_rows[l].data_ptr<float>() + (b * capacity + k) * w, z[l].data_ptr<float>() + n * w,
                      w * sizeof(float));
        }
        ++k;
      }
      counts.data_ptr<int64_t>()[b] = k;
      int64_t* slot = slots.data_ptr<int64_t>() + b * width;
      for (int64_t c = 0; c < width; ++c) slot[c] = pos[c] ? rank[arg[c]] : 0;  // the cloud's own rank, for now
      std::copy(run_max.begin(), run_max.end(), maxima.data_ptr<float>() + b * width);
      std::copy(run_x.begin(), run_x.end(), normalized.data_ptr<float>() + b * width);
    }
  });

  // Pack the clouds' staged rows in order, then pad to a multiple of `bucket` with copies of the first row.
  std::vector<int64_t> offsets(batch + 1, 0);
  const int64_t* count = counts.data_ptr<int64_t>();
  for (int64_t b = 0; b < batch; ++b) offsets[b + 1] = offsets[b] + count[b];
  const int64_t found = offsets[batch];
  const int64_t padded = found + (bucket - found % bucket) % bucket;
  auto winners = at::empty({padded}, long_options);
  auto rstd = at::empty({keep_pre_norm ? padded : 0}, options);
  std::vector<at::Tensor> kept;
  for (int64_t l = 0; l < kept_layers; ++l) kept.push_back(at::empty({padded, layers[l].width}, options));
  at::parallel_for(0, batch, 1, [&](int64_t begin, int64_t end) {
    for (int64_t b = begin; b < end; ++b) {
      const int64_t k = count[b], to = offsets[b];
      std::memcpy(winners.data_ptr<int64_t>() + to, staged_winners.data_ptr<int64_t>() + b * capacity,
                  k * sizeof(int64_t));
      int64_t* slot = slots.data_ptr<int64_t>() + b * width;
      const bool* pos = positive.data_ptr<bool>() + b * width;
      for (int64_t c = 0; c < width; ++c) slot[c] = pos[c] ? slot[c] + to : 0;
      if (!keep_pre_norm) continue;
      std::memcpy(rstd.data_ptr<float>() + to, staged_rstd.data_ptr<float>() + b * capacity, k * sizeof(float));
      for (int64_t l = 0; l < kept_layers; ++l) {
        const int64_t w = layers[l].width;
        std::memcpy(kept[l].data_ptr<float>() + to * w, staged_rows[l].data_ptr<float>() + b * capacity * w,
                    k * w * sizeof(float));
      }
    }
  });
  if (found > 0 && padded > found) {
    winners.narrow(0, found, padded - found).fill_(winners[0]);
    if (keep_pre_norm) {
      rstd.narrow(0, found, padded - found).fill_(rstd[0]);
      for (auto& t : kept) t.narrow(0, found, padded - found).copy_(t[0].expand({padded - found, t.size(1)}));
    }
  }
  std::vector<at::Tensor> outputs = {positive, winners, slots, maxima, normalized, rstd};
  for (auto& t : kept) outputs.push_back(t);
  return outputs;
}

}  // namespace

TORCH_LIBRARY(lerobot_pocketdp3, m) {
  m.def(
      "pointnet_winner_search(Tensor points, Tensor[] params, float[] eps, bool keep_pre_norm, int bucket) "
      "-> Tensor[]",
      &pointnet_winner_search);
}
