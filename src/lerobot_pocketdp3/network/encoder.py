"""DP3's observation encoder: per-point MLP with max-pooling for the point cloud, an MLP for the robot state.

pointcloud (B, T, N, C), state (B, T, S) -> condition (B, G), G = T * (encoder_output_dim + state_mlp_dims[-1]).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import einops
import torch
from torch import Tensor, nn

from ..configuration_pocketdp3 import PocketDP3Config
from . import native
from .compiled import call_compiled, compile_static


class Winners(NamedTuple):
    """The winning points of a batch's max-pool, found without autograd (:meth:`PointCloudEncoder._winners_no_grad`).

    positive (B, C') bool: the channel's maximum is > 0 (or NaN); winners (K,): sorted flat indices into the B * N
    points of the points that hold some positive channel's maximum, each once; slots (B, C'): for each positive
    channel, the row in `winners` of a point holding its maximum (0 where not positive); maxima (B, C'): each
    channel's maximum before the last ReLU. When asked for (else empty): pre_norm, each layer's Linear output at the
    winners, (K, C_l) per layer but the last; last_normalized (B, C'), the last LayerNorm's normalized input (before
    its scale and shift) at each channel's arg-max point; last_rstd (K,), the last LayerNorm's 1 / std at each winner.
    """

    positive: Tensor
    winners: Tensor
    slots: Tensor
    maxima: Tensor
    pre_norm: list[Tensor]
    last_normalized: Tensor
    last_rstd: Tensor


class PointCloudEncoder(nn.Module):
    """Per-point MLP (Linear, LayerNorm, ReLU), max-pool over points, Linear + LayerNorm projection.

    (B, N, C) -> (B, out_dim)

    With `winners_backward` (the default), a forward pass with autograd on does the per-point MLP twice:
    once over all points without autograd, to find each channel's arg-max point, then with autograd over the
    winning points only (each appears once), whose features are pooled by gathering. Max-pooling sends each
    channel's gradient to its one arg-max point, so the points that win no channel get no gradient: the
    loss and every gradient are those of the dense path (`winners_backward=False`), up to float rounding,
    with the backward pass on the winning points only (at most one per channel). On a CPU, `winner_search` picks
    how the search pass over all points runs: "fused" (what "auto", the default, runs in float32 without autocast
    where the C++ operator of :mod:`.native` builds) as one C++ call, the threads taking whole clouds, with its
    backward in C++ too (:func:`_fused_backward`); "compile" as one torch.compile program per chunk shape (LayerNorm,
    ReLU and the max reductions fused); "eager" op by op. All find the same winners, except between points whose
    values differ by float rounding.

    On a CPU in float32 (no autocast) the winners' features are not recomputed (:class:`_WinnerPool`): the pooled
    features are the search's maxima, and the backward pass goes through the layers from the Linear outputs the
    search kept at the winning points, so their matrix products run once, in the backward; the last layer's
    backward uses that each winning point gets gradient in few channels (:func:`_last_layer_backward`). Under
    autocast (bf16) the winners are recomputed with autograd.
    """

    def __init__(
        self,
        in_channels: int,
        hidden_dims: tuple[int, ...],
        out_dim: int,
        winners_backward: bool = True,
        winner_search: str = "auto",
    ):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for h in hidden_dims:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))
        self.winners_backward = winners_backward
        self.winner_search = winner_search

    CPU_CHUNK_POINTS = 4096
    WINNER_BUCKET = 1024
    per_channel_winners = False
    """Use the sync-free per-channel recomputation on a CPU too (it is always used on other devices)."""
    reuse_search_activations = True
    """On a CPU in float32, backpropagate from the search's own activations at the winners (:class:`_WinnerPool`)
    instead of recomputing the winners' features with autograd."""

    def forward(self, points: Tensor) -> Tensor:
        if not torch.is_grad_enabled():
            return self.projection(self._max_pool_no_grad(points, with_indices=False)[0])
        if self.winners_backward:
            return self.projection(self._max_pool_through_winners(points))
        # torch.max, as the official code: its backward sends each channel's gradient to one arg-max point
        # through the saved indices, which is cheaper than amax's tie-spreading backward
        # (benchmarks/encoder_speedups.py); ties only occur at ReLU's zeros, where both give 0.
        return self.projection(torch.max(self.point_mlp(points), dim=-2).values)  # (B, out_dim)

    def _max_pool_no_grad(self, points: Tensor, with_indices: bool = True) -> tuple[Tensor, Tensor | None]:
        """Max-pooled features (B, C') and, if asked, their arg-max points (B, C'), without autograd.

        The same values as `point_mlp` then `torch.max`: the ReLUs run in place, and the last one after the
        pooling (ReLU commutes with max; where a channel's maximum is <= 0 its pooled value is 0 either way).
        Without indices the pooling is `amax` (cheaper than `torch.max`, the same values). On a CPU the
        clouds go through in chunks of about CPU_CHUNK_POINTS points, so that their activations stay in the
        cache (the same values as one pass).
        """
        b, n = points.shape[:2]
        clouds_per_chunk = max(1, self.CPU_CHUNK_POINTS // n)
        if points.device.type == "cpu" and b > clouds_per_chunk:
            chunks = points.split(clouds_per_chunk)
            pooled = [self._max_pool_no_grad(chunk, with_indices) for chunk in chunks]
            values = torch.cat([v for v, _ in pooled])
            return values, torch.cat([i for _, i in pooled]) if with_indices else None
        with torch.no_grad():
            x = _point_features(self.point_mlp, points)
            if not with_indices:
                return x.amax(dim=-2).relu_(), None  # (B, C')
            values, indices = torch.max(x, dim=-2)  # (B, C')
            return values.relu_(), indices

    def _max_pool_through_winners(self, points: Tensor) -> Tensor:
        """(B, N, C) -> max-pooled features (B, C'), with autograd through the winning points only."""
        b, n, c = points.shape
        if points.device.type != "cpu" or self.per_channel_winners:
            _, indices = self._max_pool_no_grad(points)  # (B, C')
            return self._pool_per_channel_winners(points, indices)
        reuse = self.reuse_search_activations and self._float32_without_autocast(points)
        # K changes every step; rounded up to a multiple of WINNER_BUCKET (with copies of the first winner, which
        # are never pooled and so get no gradient) the matrix shapes repeat, and the CPU matmul library's
        # per-shape caches stop growing (with a new shape every step they would grow without bound).
        found = self._winners_no_grad(points, keep_pre_norm=reuse, bucket=self.WINNER_BUCKET)
        winner_points = points.reshape(b * n, c)[found.winners]  # (K', C)
        if reuse:
            return _WinnerPool.apply(
                self.point_mlp,
                self._search_kind(points) == "fused",
                found.maxima,
                found.slots,
                found.positive,
                found.last_normalized,
                found.last_rstd,
                winner_points,
                *found.pre_norm,
                *self.point_mlp.parameters(),
            )
        features = self.point_mlp(winner_points)  # (K', C')
        # A channel whose maximum is <= 0 pools to 0 after the ReLU, with no gradient, as in the dense path.
        return torch.gather(features, 0, found.slots) * found.positive  # (B, C')

    def _float32_without_autocast(self, points: Tensor) -> bool:
        """Whether the per-point MLP runs in plain float32 here (the condition of :class:`_WinnerPool`)."""
        return (
            points.dtype == torch.float32
            and not points.requires_grad
            and not torch.is_autocast_enabled(points.device.type)
            and all(p.dtype == torch.float32 for p in self.point_mlp.parameters())
        )

    def _winners_no_grad(self, points: Tensor, keep_pre_norm: bool = False, bucket: int = 1) -> Winners:
        """The arg-max points of the max-pool without autograd, chunk by chunk of clouds (CPU).

        points (B, N, C) -> :class:`Winners`; with `keep_pre_norm` also what :class:`_WinnerPool` backpropagates
        from: each layer's Linear output at the winners but the last layer's, and the last LayerNorm's normalized
        input at the arg-max entries and 1 / std at the winners. With `bucket`, `winners` and the kept rows are
        padded to K' rows, a multiple of it, by copies of their first row (no slot points at them).

        Each channel's arg-max is its first point holding the maximum, as `torch.max` picks it among tied points.
        The eager search reduces blocks of points by `amax` and runs torch.max's arg-max over the blocks' maxima and
        then over one block (:func:`_first_max_by_blocks`); the compiled search fuses `amax` and an equality pass
        (:func:`_first_equal_to_max`: the first point whose value equals the maximum, the same float on both sides,
        so the test is exact). A chunk with NaN features takes `torch.max`'s arg-max over all its points, so that
        they reach the loss as in the dense path. The fused search (:meth:`_winners_fused`) returns the same fields
        from one C++ call, with no chunks.
        """
        if self._search_kind(points) == "fused":
            return self._winners_fused(points, keep_pre_norm, bucket)
        b, n = points.shape[:2]
        clouds_per_chunk = max(1, self.CPU_CHUNK_POINTS // n)
        positive, winners, slots, maxima_per_chunk, normalized_per_chunk = [], [], [], [], []
        # The kept rows go straight into buffers of at most one row per point and positive channel, padding
        # included (no concatenation of the chunks' rows: on a CPU each copy of them is a pass through memory).
        widths = [layer.out_features for layer in list(self.point_mlp)[::3]]
        capacity = min(b * n, b * widths[-1]) + bucket - 1
        kept = [torch.empty(capacity, w, dtype=points.dtype) for w in widths[:-1]] if keep_pre_norm else []
        kept_rstd = torch.empty(capacity if keep_pre_norm else 0, dtype=points.dtype)
        found = 0
        with torch.no_grad():
            for first in range(0, b, clouds_per_chunk):
                chunk = points[first : first + clouds_per_chunk]
                bc = chunk.shape[0]
                if self.winner_search == "compile":
                    maxima, indices, last = call_compiled(
                        _compiled_search(),
                        "pointnet_winner_search",
                        self.point_mlp,
                        chunk,
                        keep_pre_norm,
                        "equality",
                    )
                else:
                    maxima, indices, last = _maxima_and_first_arg_max(self.point_mlp, chunk, keep_pre_norm)
                # (the count of a nonzero, not a scalar read-back, which tests/test_modeling_sync.py counts as a sync)
                if maxima.isnan().view(-1).nonzero().numel() != 0:
                    # torch.max's arg-max, which carries NaN into the loss as the dense path does
                    _, indices = torch.max(_point_features(self.point_mlp, chunk), dim=1)  # (bc, C')
                pos = ~(maxima <= 0)  # > 0, and NaN, which must reach the loss
                # the positive channels' arg-max points, each once and in order, and each channel's rank among them
                flat = indices + n * torch.arange(bc).unsqueeze(1)  # (bc, C') into the chunk's bc * n points
                wins = torch.zeros(bc * n, dtype=torch.bool)
                wins[flat[pos]] = True
                rows = wins.nonzero().squeeze(1)  # (k,) sorted
                rank = wins.cumsum(0) - 1
                slot = torch.where(pos, rank[flat] + found, 0)
                positive.append(pos)
                maxima_per_chunk.append(maxima)
                winners.append(rows + first * n)
                slots.append(slot)
                if keep_pre_norm:
                    *pre_norm, z, mean, rstd = last
                    for buffer, z_l in zip(kept, pre_norm, strict=True):
                        torch.index_select(z_l.reshape(bc * n, -1), 0, rows, out=buffer[found : found + rows.numel()])
                    torch.index_select(rstd.reshape(bc * n), 0, rows, out=kept_rstd[found : found + rows.numel()])
                    at = indices.unsqueeze(1)  # (bc, 1, C')
                    z_at, mean_at, rstd_at = (torch.gather(t.expand_as(z), 1, at) for t in (z, mean, rstd))
                    normalized_per_chunk.append(((z_at - mean_at) * rstd_at).squeeze(1))  # (bc, C')
                found += rows.numel()
            pad = -found % bucket
            winners = torch.cat([*winners, winners[0][:1].expand(pad)])  # (K',)
            for buffer in [*kept, kept_rstd] if keep_pre_norm else []:
                buffer[found : found + pad] = buffer[0]
        return Winners(
            torch.cat(positive),
            winners,
            torch.cat(slots),
            torch.cat(maxima_per_chunk),
            [buffer[: found + pad] for buffer in kept],
            torch.cat(normalized_per_chunk) if keep_pre_norm else torch.empty(0, dtype=points.dtype),
            kept_rstd[: found + pad],
        )

    def _search_kind(self, points: Tensor) -> str:
        """The winner search that runs for `points` on a CPU: "fused", "compile" or "eager" (`winner_search` with
        "auto" resolved: "fused" in float32 without autocast where the C++ operator builds, else "eager")."""
        if self.winner_search == "auto":
            return "fused" if self._float32_without_autocast(points) and native.winner_search_available() else "eager"
        if self.winner_search == "fused" and not self._float32_without_autocast(points):
            raise ValueError(
                "pointnet_winner_search='fused' runs the search in float32 without autocast, got points of "
                f"{points.dtype} with autocast {'on' if torch.is_autocast_enabled('cpu') else 'off'}; use "
                "--policy.pointnet_winner_search=auto or eager"
            )
        return self.winner_search

    def _winners_fused(self, points: Tensor, keep_pre_norm: bool, bucket: int) -> Winners:
        """:meth:`_winners_no_grad` as one call of the C++ operator (:mod:`.native`), the threads taking whole
        clouds."""
        layers = list(self.point_mlp)
        params = [p.detach() for p in self.point_mlp.parameters()]  # per layer: Linear weight, bias; norm weight, bias
        eps = [layers[i + 1].eps for i in range(0, len(layers), 3)]
        op = native.winner_search_op_for("pointnet_winner_search")
        positive, winners, slots, maxima, normalized, rstd, *pre_norm = op(points, params, eps, keep_pre_norm, bucket)
        if not keep_pre_norm:
            normalized = torch.empty(0, dtype=points.dtype)
        return Winners(positive, winners, slots, maxima, pre_norm, normalized, rstd)

    def _pool_per_channel_winners(self, points: Tensor, indices: Tensor) -> Tensor:
        """The winners' recomputation without a host sync (the GPU path): one row per channel, (B, C') rows.

        Each channel's arg-max point is recomputed once for that channel (a point winning several channels is
        recomputed once per channel) and its own channel is kept: fixed shapes, no `nonzero`, so nothing waits
        for the device; the backward covers C' rows per cloud instead of the unique winners.
        """
        b, _, c = points.shape
        rows = torch.gather(points, 1, indices.unsqueeze(-1).expand(b, indices.shape[1], c))  # (B, C', C)
        features = self.point_mlp(rows)  # (B, C', C')
        return torch.diagonal(features, dim1=1, dim2=2)  # (B, C'): channel j of the row of channel j's winner


def _point_features(point_mlp: nn.Sequential, x: Tensor, pre_norm: list[Tensor] | None = None) -> Tensor:
    """The per-point MLP without autograd, its ReLUs in place: (B, N, C) -> (B, N, C') before the last ReLU.
    `pre_norm`, if given, receives each layer's Linear output (B, N, C_l), before its LayerNorm."""
    layers = list(point_mlp)
    for i in range(0, len(layers), 3):
        x = layers[i](x)  # Linear
        if pre_norm is not None:
            pre_norm.append(x)
        x = layers[i + 1](x)  # LayerNorm
        if i + 3 < len(layers):
            x = x.relu_()
    return x


def _maxima_and_first_arg_max(
    point_mlp: nn.Sequential,
    points: Tensor,
    keep_pre_norm: bool = False,
    arg_max: str = "blocks",
) -> tuple[Tensor, Tensor, list[Tensor]]:
    """points (B, N, C) -> each channel's maximum over the points (B, C') and its first arg-max (B, C'), before the
    last ReLU, and with `keep_pre_norm` a list: each layer's Linear output (B, N, C_l), the last one's included, then
    the last LayerNorm's mean and 1 / std (B, N, 1) (else an empty list). `arg_max`: "blocks"
    (:func:`_first_max_by_blocks`, the eager search) or "equality" (:func:`_first_equal_to_max`, the compiled search:
    compiled, torch.max's reduction does not always keep the first of tied points)."""
    pre_norm: list[Tensor] = []
    layers = list(point_mlp)
    x = points
    for i in range(0, len(layers) - 3, 3):  # every layer but the last: Linear, LayerNorm, ReLU in place
        x = layers[i](x)
        if keep_pre_norm:
            pre_norm.append(x)
        x = layers[i + 1](x).relu_()
    z = layers[-3](x)  # the last Linear
    norm = layers[-2]
    x, mean, rstd = torch.native_layer_norm(z, norm.normalized_shape, norm.weight, norm.bias, norm.eps)
    if arg_max == "blocks":
        maxima, indices = _first_max_by_blocks(x)  # (B, C'), the first arg-max
    else:
        maxima, indices = _first_equal_to_max(x)
    return maxima, indices, [*pre_norm, z, mean, rstd] if keep_pre_norm else []


def _first_equal_to_max(x: Tensor) -> tuple[Tensor, Tensor]:
    """x (B, N, C') -> each channel's maximum (B, C') and the first point equal to it (B, C'), from `amax` and an
    equality pass: torch.max's values and arg-max, NaN aside (the largest of the points' reversed positions N - i
    where the value equals the maximum; exact in float32)."""
    n = x.shape[1]
    reversed_positions = torch.arange(n, 0, -1, dtype=torch.float32, device=x.device).view(1, n, 1)
    maxima = x.amax(dim=1)  # (B, C')
    at_max = x == maxima.unsqueeze(1)  # (B, N, C')
    return maxima, x.shape[1] - torch.where(at_max, reversed_positions, 0).amax(dim=1).long()


def _first_max_by_blocks(x: Tensor, block: int = 16) -> tuple[Tensor, Tensor]:
    """x (B, N, C') -> each channel's maximum (B, C') and its first arg-max (B, C'): torch.max's values and indices,
    with its reduction over 1 / `block` of the points only. Each block of `block` consecutive points is reduced by
    `amax` (one vectorized pass over x); torch.max over the blocks' maxima gives the first block holding the maximum,
    which holds its first point; torch.max over that block's points gives it. N not a multiple of `block`: torch.max.
    """
    b, n, c = x.shape
    if n % block:
        return torch.max(x, dim=1)
    block_maxima = x.view(b, n // block, block, c).amax(dim=2)  # (B, N / block, C')
    maxima, first_block = torch.max(block_maxima, dim=1)  # (B, C')
    start = first_block.unsqueeze(1) * block  # (B, 1, C')
    _, within = torch.max(torch.gather(x, 1, start + torch.arange(block).view(1, block, 1)), dim=1)
    return maxima, start.squeeze(1) + within


class _WinnerPool(torch.autograd.Function):
    """The max-pooled features (B, C') through the winning points, backpropagated from the search's activations.

    ``apply(point_mlp, fused, maxima, slots, positive, last_normalized, last_rstd, points, z_1, ..., z_{L-1},
    *point_mlp.parameters())``: `fused`, whether the backward runs in the C++ operator (:func:`_fused_backward`, the
    fused search's companion) or op by op; the search's :class:`Winners` (maxima, slots, positive (B, C'); the last
    LayerNorm's normalized input at the arg-max entries (B, C') and its 1 / std at the winners (K,)), the winning
    points (K, C) and the Linear output z_l (K, C_l) at them of every layer but the last, as the search computed them
    (float32, no autocast).

    Forward: the pooled features after the last ReLU, `maxima` where `positive` (else 0): the dense path's values.
    Backward: the gradient of channel j of cloud b lands on the last layer's output at row `slots[b, j]`, channel j
    (a few channels per row), and the last layer's backward works from those entries (:func:`_last_layer_backward`);
    the earlier layers go through autograd's own LayerNorm backward with their LayerNorm and ReLU recomputed from z_l
    (elementwise), and each of their Linears gets its weight and bias gradients from the kept inputs. The gradients
    are those of the dense path up to float rounding; the points get none. Fused, the same arithmetic runs over tiles
    of winner rows in one C++ call.
    """

    @staticmethod
    def forward(
        ctx, point_mlp: nn.Sequential, fused: bool, maxima: Tensor, slots: Tensor, positive: Tensor, *tensors: Tensor
    ):
        n_layers = len(point_mlp) // 3
        ctx.n_layers = n_layers
        ctx.fused = fused
        ctx.eps = [point_mlp[3 * i + 1].eps for i in range(n_layers)]
        ctx.save_for_backward(slots, positive, *tensors)
        return torch.where(positive, maxima, 0)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad: Tensor):
        slots, positive, last_normalized, last_rstd, points, *saved = ctx.saved_tensors
        n_layers = ctx.n_layers
        last = n_layers - 1
        pre_norm, params = saved[:last], saved[last:]
        if ctx.fused:
            grads = _fused_backward(
                grad * positive, slots, last_normalized, last_rstd, points, pre_norm, params, ctx.eps
            )
            return None, None, None, None, None, None, None, None, *([None] * last), *grads
        # Each layer's input: the points, then the ReLU of the previous LayerNorm (recomputed from its z).
        inputs, stats = [points], []
        for i in range(last):
            weight, bias = params[4 * i + 2], params[4 * i + 3]
            normed, mean, rstd = torch.native_layer_norm(pre_norm[i], (weight.numel(),), weight, bias, ctx.eps[i])
            inputs.append(normed.relu_())
            stats.append((mean, rstd))
        grads: list[Tensor | None] = [None] * len(params)
        dh, *grads[4 * last : 4 * last + 4] = _last_layer_backward(
            grad * positive,
            slots,
            last_normalized,
            last_rstd,
            inputs[last],
            params[4 * last],
            params[4 * last + 1],
            params[4 * last + 2],
            input_grad=last > 0,
        )
        for i in reversed(range(last)):
            grad = torch.ops.aten.threshold_backward(dh, inputs[i + 1], 0)  # through layer i's ReLU
            norm_w, norm_b = params[4 * i + 2], params[4 * i + 3]
            mean, rstd = stats[i]
            dz, grads[4 * i + 2], grads[4 * i + 3] = torch.ops.aten.native_layer_norm_backward(
                grad, pre_norm[i], [norm_w.numel()], mean, rstd, norm_w, norm_b, [True, True, True]
            )  # (K, C_l), (C_l,), (C_l,)
            grads[4 * i] = (inputs[i].t() @ dz).t()  # (C_l, C_{l-1}); the faster order for few inputs
            grads[4 * i + 1] = dz.sum(0)
            if i > 0:
                dh = dz @ params[4 * i]  # (K, C_{l-1})
        return None, None, None, None, None, None, None, None, *([None] * last), *grads


class _LastLayerTerms(NamedTuple):
    """What the last layer's Gram-form backward needs besides the matrix products (:func:`_last_layer_backward`):
    d_norm_weight, d_norm_bias (C,); entries S (B, C) at rows `rows` (B * C,), flat `slots`; per row the terms
    offset a and scale c (K,); centered [W~ b~ 1] (C, H + 2)."""

    d_norm_weight: Tensor
    d_norm_bias: Tensor
    entries: Tensor
    rows: Tensor
    offset: Tensor
    scale: Tensor
    centered: Tensor


def _last_layer_terms(
    pooled_grad: Tensor,
    slots: Tensor,
    normalized: Tensor,
    rstd: Tensor,
    weight: Tensor,
    bias: Tensor,
    norm_weight: Tensor,
) -> _LastLayerTerms:
    """:class:`_LastLayerTerms` from the pooled gradient (B, C), its rows `slots` (B, C), the normalized input x at
    them (B, C), the LayerNorm's 1 / std per row (K,) and the layer's weight (C, H), bias and norm weight (C,)."""
    c = slots.shape[1]
    d_norm_bias, d_norm_weight = pooled_grad.sum(0), (pooled_grad * normalized).sum(0)
    g = pooled_grad * norm_weight  # (B, C)
    rows = slots.reshape(-1)
    row_sums = torch.zeros(2, rstd.shape[0], dtype=rstd.dtype)
    row_sums[0].index_add_(0, rows, g.reshape(-1))
    row_sums[1].index_add_(0, rows, (g * normalized).reshape(-1))
    offset = rstd * row_sums[0] / -c  # a (K,)
    scale = rstd * rstd * row_sums[1] / -c  # c (K,)
    entries = g * rstd[slots]  # S at the entries (B, C)
    centered = torch.cat(
        [weight - weight.mean(0), (bias - bias.mean()).unsqueeze(1), torch.ones_like(bias)[:, None]], 1
    )  # (C, H + 2)
    return _LastLayerTerms(d_norm_weight, d_norm_bias, entries, rows, offset, scale, centered)


def _fused_backward(
    pooled_grad: Tensor,
    slots: Tensor,
    normalized: Tensor,
    rstd: Tensor,
    points: Tensor,
    pre_norm: list[Tensor],
    params: list[Tensor],
    eps: list[float],
) -> list[Tensor]:
    """:class:`_WinnerPool`'s backward with the C++ operator (:mod:`.native`) doing the work over the K winner rows:
    the same gradients as the eager backward (:func:`_last_layer_backward` and the layers before it) to float
    rounding. The per-entry and per-channel terms are computed here (a few (B, C) and (K,) tensors); the operator goes
    through tiles of rows (the earlier layers' LayerNorm and ReLU recomputed, P = h^T A, S^T h, then every earlier
    layer's backward) and sums the weight gradients over them. Returns every parameter's gradient, in order."""
    last = len(params) // 4 - 1
    weight, bias, norm_weight = params[4 * last].detach(), params[4 * last + 1], params[4 * last + 2]
    k, (b, c) = points.shape[0], slots.shape
    width = weight.shape[1]
    t = _last_layer_terms(pooled_grad, slots, normalized, rstd, weight, bias, norm_weight)
    order = torch.argsort(t.rows, stable=True)
    starts = torch.zeros(k + 1, dtype=torch.long)
    torch.cumsum(torch.bincount(t.rows, minlength=k), 0, out=starts[1:])
    op = native.winner_backward_op()
    p, sparse_w, *earlier = op(
        points,
        pre_norm,
        [param.detach() for param in params],
        eps,
        t.scale,
        t.offset,
        t.rows[order],
        torch.arange(c).repeat(b)[order],
        t.entries.reshape(-1)[order],
        starts,
        t.centered.t() @ weight,
        FUSED_BACKWARD_TILE_ROWS,
    )
    d_weight = sparse_w.addmm_(t.centered, p.t())
    d_bias = t.entries.sum(0) + t.centered @ torch.cat([p[:, width], torch.stack([t.scale.sum(), t.offset.sum()])])
    return [*earlier, d_weight, d_bias, t.d_norm_weight, t.d_norm_bias]


FUSED_BACKWARD_TILE_ROWS = 512
"""Winner rows per tile of the fused backward: a tile's activations and gradients stay in a core's cache."""


def _last_layer_backward(
    pooled_grad: Tensor,
    slots: Tensor,
    normalized: Tensor,
    rstd: Tensor,
    h: Tensor,
    weight: Tensor,
    bias: Tensor,
    norm_weight: Tensor,
    input_grad: bool = True,
) -> tuple[Tensor | None, Tensor, Tensor, Tensor, Tensor]:
    """The backward of y = LayerNorm(h W^T + b) where y's gradient is `pooled_grad[b, j]` at row `slots[b, j]`,
    channel j, and 0 elsewhere, without forming z = h W^T + b or its dense gradient.

    pooled_grad, slots, normalized (B, C): the gradient entries, their rows, x = (z - mean) * rstd at them; rstd (K,)
    the LayerNorm's 1 / std per row; h (K, H) the layer's input; weight (C, H), bias (C,), norm_weight (C,) ->
    dh (K, H) (None without `input_grad`), d_weight (C, H), d_bias (C,), d_norm_weight (C,), d_norm_bias (C,).

    With g the weighted entries (norm_weight * their gradient, S = rstd * g per entry) and per row k the sums
    s_g, s_gx of g and g * x over its entries, LayerNorm's input gradient is dz_k = S_k + a_k 1 + c_k x_k / rstd_k,
    a_k = -rstd_k s_g / C, c_k = -rstd_k^2 s_gx / C. Since x_k / rstd_k = W~ h_k + b~, with W~ and b~ the weight's
    rows and the bias centered over the C channels (the row mean of z is the mean of W's rows times h_k plus that of
    b), every dense term is a product with h: dW = S^T h + [W~ b~ 1] P^T and dh = S W + A Q, where
    A = [c * h, c, a] (K, H + 2), P = h^T A and Q = [W~ b~ 1]^T W. The matrix products are over H x H (plus two)
    instead of C x H, and the sparse products gather one row per entry.
    """
    k, width = h.shape
    b, c = slots.shape
    d_norm_weight, d_norm_bias, entries, rows, a, scale, centered = _last_layer_terms(
        pooled_grad, slots, normalized, rstd, weight, bias, norm_weight
    )
    aug = torch.empty(k, width + 2, dtype=h.dtype)  # A
    torch.mul(h, scale.unsqueeze(1), out=aug[:, :width])
    aug[:, width], aug[:, width + 1] = scale, a
    p = h.t() @ aug  # (H, H + 2)
    # S^T h: for each channel, the sum over clouds of its entry times its row of h
    sparse_w = nn.functional.embedding_bag(
        slots.t().reshape(-1), h, torch.arange(0, b * c, b), mode="sum", per_sample_weights=entries.t().reshape(-1)
    )  # (C, H)
    d_weight = sparse_w.addmm_(centered, p.t())
    d_bias = entries.sum(0) + centered @ torch.cat([p[:, width], aug[:, width:].sum(0)])
    if not input_grad:
        return None, d_weight, d_bias, d_norm_weight, d_norm_bias
    # S W: for each row, the sum over its entries of the entry times its channel's row of W (W detached: with a
    # weight that requires grad, embedding_bag runs its autograd variant, several times slower, even here)
    order = torch.argsort(rows, stable=True)
    counts = torch.bincount(rows, minlength=k)
    channels = torch.arange(c).repeat(b)
    dh = nn.functional.embedding_bag(
        channels[order],
        weight.detach(),
        counts.cumsum(0) - counts,
        mode="sum",
        per_sample_weights=entries.reshape(-1)[order],
    )  # (K, H)
    return dh.addmm_(aug, centered.t() @ weight), d_weight, d_bias, d_norm_weight, d_norm_bias


@functools.cache
def _compiled_search():
    """:func:`_maxima_and_first_arg_max` compiled, shared by every encoder: one program per chunk shape, a few large
    kernels, so launched from Python (no C++ wrapper)."""
    return compile_static(_maxima_and_first_arg_max, cpp_wrapper=False)


class StateEncoder(nn.Module):
    """MLP with ReLU between layers and none after the last. (B, S) -> (B, dims[-1])"""

    def __init__(self, state_dim: int, dims: tuple[int, ...]):
        super().__init__()
        layers: list[nn.Module] = []
        width = state_dim
        for i, d in enumerate(dims):
            layers.append(nn.Linear(width, d))
            if i < len(dims) - 1:
                layers.append(nn.ReLU())
            width = d
        self.mlp = nn.Sequential(*layers)

    def forward(self, state: Tensor) -> Tensor:
        return self.mlp(state)


class ObservationEncoder(nn.Module):
    """Encodes each observation step (point cloud, state), concatenates, flattens over steps.

    pointcloud (B, T, N, C), state (B, T, S) -> condition (B, T * (encoder_output_dim + state_mlp_dims[-1]))
    """

    def __init__(self, config: PocketDP3Config):
        super().__init__()
        self.point_channels = config.point_channels
        self.pointcloud = PointCloudEncoder(
            self.point_channels,
            config.pointnet_hidden_dims,
            config.encoder_output_dim,
            winners_backward=config.pointnet_winners_backward,
            winner_search=config.pointnet_winner_search,
        )
        state_ft = config.robot_state_feature
        self.state = StateEncoder(state_ft.shape[0], config.state_mlp_dims) if state_ft is not None else None
        per_step = config.encoder_output_dim + (config.state_mlp_dims[-1] if self.state is not None else 0)
        self.output_dim = per_step * config.n_obs_steps

    def forward(self, pointcloud: Tensor, state: Tensor | None) -> Tensor:
        b, t = pointcloud.shape[:2]
        steps = self.encode_steps(
            einops.rearrange(pointcloud, "b t n c -> (b t) n c"),
            einops.rearrange(state, "b t s -> (b t) s") if self.state is not None else None,
        )
        return einops.rearrange(steps, "(b t) d -> b (t d)", b=b, t=t)

    def encode_steps(self, pointcloud: Tensor, state: Tensor | None) -> Tensor:
        """Observation steps one by one: pointcloud (K, N, C), state (K, S) -> (K, E + S'), one row per step."""
        features = [self.pointcloud(pointcloud[..., : self.point_channels])]  # (K, E)
        if self.state is not None:
            features.append(self.state(state))  # (K, S')
        return torch.cat(features, dim=-1)
