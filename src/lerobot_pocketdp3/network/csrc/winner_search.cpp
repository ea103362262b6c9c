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
#include <mutex>
#include <vector>

namespace {

// Returns the LayerNorm's 1 / std of the row (its mean goes to *mean); with AddBias, first adds `bias` to the row in
// place, in the same pass.
template <bool AddBias>
inline float row_moments(float* row, int64_t width, const float* bias, float eps, float* mean) {
  float sum = 0.f;
#pragma omp simd reduction(+ : sum)
  for (int64_t c = 0; c < width; ++c) {
    if constexpr (AddBias) row[c] += bias[c];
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

inline float bias_and_moments(float* row, int64_t width, const float* bias, float eps, float* mean) {
  return row_moments<true>(row, width, bias, eps, mean);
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


// The backward of the winners' per-point MLP from the search's activations (_WinnerPool.backward's float32 CPU work),
// over tiles of winner rows: per tile, the earlier layers' LayerNorm and ReLU are recomputed from their kept Linear
// outputs, the last layer's gradient goes through its Gram form, and each earlier layer's gradient through its ReLU,
// LayerNorm and Linear, all in the thread's cache; the weight gradients are sums over tiles, kept per thread and
// added up at the end.
//
// points (K, C_0) the winning points; pre_norm: each earlier layer's Linear output at them (K, C_l); params as for
// the search; scale, offset (K,): the last LayerNorm's per-row terms c and a (so that A = [c * h, c, a]);
// entry_rows, entry_channels, entry_values (E,): the last layer's sparse gradient entries S, sorted by row;
// row_starts (K + 1,): where each row's entries begin; q (H + 2, H) = [W~ b~ 1]^T W. Returns P = h^T A (H, H + 2),
// the sparse part of the last weight's gradient S^T h (C, H), then per earlier layer the gradients of its Linear
// weight, Linear bias, LayerNorm weight, LayerNorm bias.
std::vector<at::Tensor> pointnet_winner_backward(const at::Tensor& points, at::TensorList pre_norm,
                                                 at::TensorList params, at::ArrayRef<double> eps,
                                                 const at::Tensor& scale, const at::Tensor& offset,
                                                 const at::Tensor& entry_rows, const at::Tensor& entry_channels,
                                                 const at::Tensor& entry_values, const at::Tensor& row_starts,
                                                 const at::Tensor& q, int64_t tile_rows) {
  const int64_t n_layers = static_cast<int64_t>(params.size()) / 4;
  TORCH_CHECK(n_layers >= 1 && static_cast<int64_t>(pre_norm.size()) == n_layers - 1 &&
                  static_cast<int64_t>(eps.size()) == n_layers,
              "pointnet_winner_backward takes one kept output per layer but the last, got ", pre_norm.size(),
              " for ", n_layers, " layers");
  const int64_t rows = points.size(0);
  const int64_t width = params[4 * (n_layers - 1)].size(0);                                  // C
  const int64_t hidden = n_layers > 1 ? params[4 * (n_layers - 2)].size(0) : points.size(1);  // H
  const auto options = points.options();
  for (const auto* t : {&points, &scale, &offset, &entry_values, &q}) {
    TORCH_CHECK(t->scalar_type() == at::kFloat && t->is_contiguous(), "pointnet_winner_backward takes contiguous "
                "float32 tensors, got ", t->scalar_type());
  }
  for (const auto& z : pre_norm) TORCH_CHECK(z.scalar_type() == at::kFloat && z.is_contiguous() && z.size(0) == rows);
  std::vector<int64_t> widths;
  for (int64_t l = 0; l < n_layers; ++l) widths.push_back(params[4 * l].size(0));
  const int64_t tile = std::max<int64_t>(1, tile_rows);
  const int64_t n_tiles = (rows + tile - 1) / tile;

  // The sums over tiles, one set per thread's range of tiles, added up at the end.
  std::vector<std::pair<int64_t, std::vector<at::Tensor>>> partials;  // (first tile, sums)
  std::mutex partials_lock;
  const float* sp = scale.data_ptr<float>();
  const float* op = offset.data_ptr<float>();
  const int64_t* erow = entry_rows.data_ptr<int64_t>();
  const int64_t* echan = entry_channels.data_ptr<int64_t>();
  const float* eval = entry_values.data_ptr<float>();
  const int64_t* starts = row_starts.data_ptr<int64_t>();
  const at::Tensor last_weight = params[4 * (n_layers - 1)];
  const float* wl = last_weight.data_ptr<float>();

  at::parallel_for(0, n_tiles, 1, [&](int64_t begin, int64_t end) {
    at::Tensor p_sum = at::zeros({hidden, hidden + 2}, options);
    at::Tensor sparse_sum = at::zeros({width, hidden}, options);
    std::vector<at::Tensor> sums;  // per earlier layer: d weight, d bias, d norm weight, d norm bias
    for (int64_t l = 0; l + 1 < n_layers; ++l) {
      sums.push_back(at::zeros_like(params[4 * l]));
      for (int64_t k = 1; k < 4; ++k) sums.push_back(at::zeros({widths[l]}, options));
    }
    std::vector<at::Tensor> xhat, h;  // per earlier layer, for the tile: normalized input, ReLU output
    std::vector<std::vector<float>> rstd(n_layers);
    for (int64_t l = 0; l + 1 < n_layers; ++l) {
      xhat.push_back(at::empty({tile, widths[l]}, options));
      h.push_back(at::empty({tile, widths[l]}, options));
      rstd[l].resize(tile);
    }
    int64_t max_width = hidden;
    for (auto w : widths) max_width = std::max(max_width, w);
    at::Tensor aug = at::empty({tile, hidden + 2}, options);
    at::Tensor dh = at::empty({tile, max_width}, options);
    at::Tensor dz = at::empty({tile, max_width}, options);
    for (int64_t t = begin; t < end; ++t) {
      const int64_t r0 = t * tile, n = std::min(tile, rows - r0);
      // The earlier layers' LayerNorm and ReLU, recomputed from their kept Linear outputs.
      for (int64_t l = 0; l + 1 < n_layers; ++l) {
        const int64_t w = widths[l];
        const float* g = params[4 * l + 2].data_ptr<float>();
        const float* be = params[4 * l + 3].data_ptr<float>();
        const float e = static_cast<float>(eps[l]);
        float* zp = pre_norm[l].data_ptr<float>() + r0 * w;  // read only (no bias added)
        float* xp = xhat[l].data_ptr<float>();
        float* hp = h[l].data_ptr<float>();
        for (int64_t i = 0; i < n; ++i) {
          float* row = zp + i * w;
          float mean;
          const float r = row_moments<false>(row, w, nullptr, e, &mean);
          rstd[l][i] = r;
#pragma omp simd
          for (int64_t c = 0; c < w; ++c) {
            const float x = (row[c] - mean) * r;
            const float y = x * g[c] + be[c];
            xp[i * w + c] = x;
            hp[i * w + c] = y < 0.f ? 0.f : y;
          }
        }
      }
      const at::Tensor input_last = n_layers > 1 ? h[n_layers - 2].narrow(0, 0, n) : points.narrow(0, r0, n);
      const float* hl = input_last.data_ptr<float>();
      // The last layer: A = [c * h, c, a], P += h^T A, S^T h and S W from the tile's entries.
      float* ap = aug.data_ptr<float>();
      for (int64_t i = 0; i < n; ++i) {
        const float c = sp[r0 + i];
#pragma omp simd
        for (int64_t j = 0; j < hidden; ++j) ap[i * (hidden + 2) + j] = c * hl[i * hidden + j];
        ap[i * (hidden + 2) + hidden] = c;
        ap[i * (hidden + 2) + hidden + 1] = op[r0 + i];
      }
      const at::Tensor aug_tile = aug.narrow(0, 0, n);
      p_sum.addmm_(input_last.t(), aug_tile);
      float* sparse = sparse_sum.data_ptr<float>();
      for (int64_t e = starts[r0]; e < starts[r0 + n]; ++e) {
        const float v = eval[e];
        const float* hrow = hl + (erow[e] - r0) * hidden;
        float* out = sparse + echan[e] * hidden;
#pragma omp simd
        for (int64_t j = 0; j < hidden; ++j) out[j] += v * hrow[j];
      }
      if (n_layers == 1) continue;
      at::Tensor grad = dh.view({-1}).narrow(0, 0, n * hidden).view({n, hidden});
      at::mm_out(grad, aug_tile, q);
      float* gp = grad.data_ptr<float>();
      for (int64_t e = starts[r0]; e < starts[r0 + n]; ++e) {
        const float v = eval[e];
        const float* wrow = wl + echan[e] * hidden;
        float* out = gp + (erow[e] - r0) * hidden;
#pragma omp simd
        for (int64_t j = 0; j < hidden; ++j) out[j] += v * wrow[j];
      }
      // The earlier layers, last to first: ReLU, LayerNorm, Linear.
      for (int64_t l = n_layers - 2; l >= 0; --l) {
        const int64_t w = widths[l];
        const float* g = params[4 * l + 2].data_ptr<float>();
        const float* xp = xhat[l].data_ptr<float>();
        const float* hp = h[l].data_ptr<float>();
        float* dzp = dz.data_ptr<float>();
        float* dg = sums[4 * l + 2].data_ptr<float>();
        float* dbe = sums[4 * l + 3].data_ptr<float>();
        for (int64_t i = 0; i < n; ++i) {
          const float* x = xp + i * w;
          const float* hv = hp + i * w;
          float* dy = gp + i * w;  // the gradient at the ReLU's output, then (in place) at its input
          float s1 = 0.f, s2 = 0.f;
#pragma omp simd reduction(+ : s1, s2)
          for (int64_t c = 0; c < w; ++c) {
            const float d = hv[c] > 0.f ? dy[c] : 0.f;
            dy[c] = d;
            const float gx = d * g[c];
            s1 += gx;
            s2 += gx * x[c];
          }
          const float r = rstd[l][i], m1 = s1 / static_cast<float>(w), m2 = s2 / static_cast<float>(w);
          float* out = dzp + i * w;
#pragma omp simd
          for (int64_t c = 0; c < w; ++c) {
            out[c] = r * (dy[c] * g[c] - m1 - x[c] * m2);
            dg[c] += dy[c] * x[c];
            dbe[c] += dy[c];
          }
        }
        const at::Tensor dz_tile = dz.view({-1}).narrow(0, 0, n * w).view({n, w});
        const at::Tensor input = l > 0 ? h[l - 1].narrow(0, 0, n) : points.narrow(0, r0, n);
        sums[4 * l].addmm_(dz_tile.t(), input);
        sums[4 * l + 1].add_(dz_tile.sum(0));
        if (l > 0) {
          grad = dh.view({-1}).narrow(0, 0, n * widths[l - 1]).view({n, widths[l - 1]});
          at::mm_out(grad, dz_tile, params[4 * l]);
          gp = grad.data_ptr<float>();
        }
      }
    }
    std::vector<at::Tensor> mine = {p_sum, sparse_sum};
    for (auto& t : sums) mine.push_back(t);
    std::lock_guard<std::mutex> guard(partials_lock);
    partials.emplace_back(begin, std::move(mine));
  });
  std::sort(partials.begin(), partials.end(), [](const auto& a, const auto& b) { return a.first < b.first; });
  std::vector<at::Tensor> total;  // added in the tiles' order: the same sums for the same thread count
  for (auto& [first, part] : partials) {
    if (total.empty()) {
      total = part;
    } else {
      for (size_t i = 0; i < part.size(); ++i) total[i].add_(part[i]);
    }
  }
  if (total.empty()) {  // no rows
    total = {at::zeros({hidden, hidden + 2}, options), at::zeros({width, hidden}, options)};
    for (int64_t l = 0; l + 1 < n_layers; ++l) {
      total.push_back(at::zeros_like(params[4 * l]));
      for (int64_t k = 1; k < 4; ++k) total.push_back(at::zeros({widths[l]}, options));
    }
  }
  return total;
}

}  // namespace

TORCH_LIBRARY(lerobot_pocketdp3, m) {
  m.def(
      "pointnet_winner_search(Tensor points, Tensor[] params, float[] eps, bool keep_pre_norm, int bucket) "
      "-> Tensor[]",
      &pointnet_winner_search);
  m.def(
      "pointnet_winner_backward(Tensor points, Tensor[] pre_norm, Tensor[] params, float[] eps, Tensor scale, "
      "Tensor offset, Tensor entry_rows, Tensor entry_channels, Tensor entry_values, Tensor row_starts, Tensor q, "
      "int tile_rows) -> Tensor[]",
      &pointnet_winner_backward);
}
