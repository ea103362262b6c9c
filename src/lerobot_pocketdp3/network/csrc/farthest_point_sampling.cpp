// Farthest point sampling with no tree: every point checked at every step, as one CPU operator.
//
// Built on first use by lerobot_pocketdp3/network/native.py, in one library with winner_search.cpp; registered as
// torch.ops.lerobot_pocketdp3.farthest_point_sampling.
//
// Each step updates every point's squared distance to the chosen set with the newest point (the coordinates held as
// three contiguous columns, so the update is one vector loop) while it takes the largest, then finds the first point
// holding it. The next point is the farthest from those chosen; among points equally far, the first in the input.
// A chosen point's distance is set below every other, so no point is chosen twice (a cloud of repeated points
// included).
// The squared distance is dx * dx + dy * dy + dz * dz, rounded as written (ISO C++, no fused multiply-add).

#include <ATen/ATen.h>
#include <torch/library.h>

#include <cmath>
#include <limits>
#include <vector>

namespace {

constexpr int64_t kBlock = 16;  // the columns are padded to a multiple of this; the first-index scan reads blocks

at::Tensor farthest_point_sampling(const at::Tensor& points, int64_t n_samples, int64_t start) {
  TORCH_CHECK(points.device().is_cpu(), "farthest_point_sampling runs on the CPU, got points on ", points.device());
  TORCH_CHECK(points.scalar_type() == at::kFloat, "farthest_point_sampling needs float32 points, got ",
              points.scalar_type());
  TORCH_CHECK(points.dim() == 2 && points.size(1) == 3, "points must have shape (M, 3), got ", points.sizes());
  const int64_t m = points.size(0);
  TORCH_CHECK(n_samples >= 1 && n_samples <= m, "cannot sample ", n_samples, " points from a cloud of ", m);
  TORCH_CHECK(start >= 0 && start < m, "the start index must be in [0, ", m, "), got ", start);

  const at::Tensor contiguous = points.contiguous();
  const float* p = contiguous.data_ptr<float>();
  const int64_t padded = (m + kBlock - 1) / kBlock * kBlock;
  std::vector<float> xs(padded, 0.f), ys(padded, 0.f), zs(padded, 0.f);
  std::vector<float> nearest(padded, -1.f);  // the padding never wins: every real distance is >= 0
  for (int64_t i = 0; i < m; ++i) {
    xs[i] = p[3 * i];
    ys[i] = p[3 * i + 1];
    zs[i] = p[3 * i + 2];
    TORCH_CHECK(std::isfinite(xs[i]) && std::isfinite(ys[i]) && std::isfinite(zs[i]),
                "farthest_point_sampling needs finite points, got a NaN or inf at point ", i);
    nearest[i] = std::numeric_limits<float>::infinity();
  }

  at::Tensor chosen = at::empty({n_samples}, points.options().dtype(at::kLong));
  int64_t* out = chosen.data_ptr<int64_t>();
  const float* __restrict x = xs.data();
  const float* __restrict y = ys.data();
  const float* __restrict z = zs.data();
  float* __restrict d = nearest.data();
  int64_t last = start;
  out[0] = last;
  d[last] = -1.f;
  for (int64_t k = 1; k < n_samples; ++k) {
    const float cx = x[last], cy = y[last], cz = z[last];
    float farthest = -1.f;  // stays -1 only if every point is chosen, which n_samples <= M rules out
#pragma omp simd reduction(max : farthest)
    for (int64_t i = 0; i < padded; ++i) {
      const float dx = x[i] - cx, dy = y[i] - cy, dz = z[i] - cz;
      const float squared = dx * dx + dy * dy + dz * dz;
      const float kept = squared < d[i] ? squared : d[i];
      d[i] = kept;
      farthest = kept > farthest ? kept : farthest;
    }
    int64_t next = 0;
    for (int64_t block = 0; block < padded; block += kBlock) {
      int hit = 0;
#pragma omp simd reduction(| : hit)
      for (int64_t j = 0; j < kBlock; ++j) hit |= d[block + j] == farthest;
      if (hit) {
        next = block;
        while (d[next] != farthest) ++next;
        break;
      }
    }
    out[k] = last = next;
    d[last] = -1.f;
  }
  return chosen;
}

}  // namespace

TORCH_LIBRARY_FRAGMENT(lerobot_pocketdp3, m) {
  m.def("farthest_point_sampling(Tensor points, int n_samples, int start) -> Tensor", &farthest_point_sampling);
}
