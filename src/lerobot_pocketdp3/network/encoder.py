"""DP3's observation encoder: per-point MLP with max-pooling for the point cloud, an MLP for the robot state.

pointcloud (B, T, N, C), state (B, T, S) -> condition (B, G), G = T * (encoder_output_dim + state_mlp_dims[-1]).
"""

from __future__ import annotations

import functools

import einops
import torch
from torch import Tensor, nn

from ..configuration_pocketdp3 import PocketDP3Config
from .compiled import call_compiled, compile_static


class PointCloudEncoder(nn.Module):
    """Per-point MLP (Linear, LayerNorm, ReLU), max-pool over points, Linear + LayerNorm projection.

    (B, N, C) -> (B, out_dim)

    With `winners_backward` (the default), a forward pass with autograd on does the per-point MLP twice:
    once over all points without autograd, to find each channel's arg-max point, then with autograd over the
    winning points only (each appears once), whose features are pooled by gathering. Max-pooling sends each
    channel's gradient to its one arg-max point, so the points that win no channel get no gradient: the
    loss and every gradient are those of the dense path (`winners_backward=False`), up to float rounding,
    with the backward pass on the winning points only (at most one per channel). With `winner_search="compile"`
    the search pass over all points runs on a CPU as one torch.compile program per chunk shape (LayerNorm, ReLU
    and the max reductions fused): the same winners, except between points whose values differ by float rounding.
    """

    def __init__(
        self,
        in_channels: int,
        hidden_dims: tuple[int, ...],
        out_dim: int,
        winners_backward: bool = True,
        winner_search: str = "eager",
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
        positive, winners, slots = self._winners_no_grad(points)
        # K changes every step; rounded up to a multiple of WINNER_BUCKET (with copies of the first winner, which
        # are never pooled and so get no gradient) the matrix shapes repeat, and the CPU matmul library's
        # per-shape caches stop growing (with a new shape every step they would grow without bound).
        winners = torch.cat([winners, winners[:1].expand(-winners.numel() % self.WINNER_BUCKET)])  # (K',)
        features = self.point_mlp(points.reshape(b * n, c)[winners])  # (K', C')
        # A channel whose maximum is <= 0 pools to 0 after the ReLU, with no gradient, as in the dense path.
        return torch.gather(features, 0, slots) * positive  # (B, C')

    def _winners_no_grad(self, points: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The arg-max points of the max-pool without autograd, found without an arg-max reduction (CPU).

        points (B, N, C) -> positive (B, C') bool: the channel's maximum is > 0; winners (K,): sorted flat indices
        into the B * N points of the points that hold some positive channel's maximum, each once; slots (B, C'):
        for each positive channel, the row in `winners` of a point holding its maximum (0 where not positive).

        Per chunk of clouds the maxima come from `amax` (torch's arg-max reduction over the points is ten times
        slower on a CPU), and each channel's arg-max is the first point whose value equals its maximum (the same
        float on both sides, so the test is exact; of tied points the first, as `torch.max` picks it): the
        largest of the points' reversed positions where the value equals the maximum. A chunk with NaN
        features takes `torch.max`'s arg-max instead, so that they reach the loss as in the dense path.
        """
        b, n = points.shape[:2]
        clouds_per_chunk = max(1, self.CPU_CHUNK_POINTS // n)
        reversed_positions = torch.arange(n, 0, -1, dtype=torch.float32).view(1, n, 1)  # n - i at point i, exact
        positive, winners, slots = [], [], []
        found = 0
        with torch.no_grad():
            for first in range(0, b, clouds_per_chunk):
                chunk = points[first : first + clouds_per_chunk]
                bc = chunk.shape[0]
                if self.winner_search == "compile":
                    maxima, indices = call_compiled(
                        _compiled_search(), "pointnet_winner_search", self.point_mlp, chunk, reversed_positions
                    )
                else:
                    maxima, indices = _maxima_and_first_arg_max(self.point_mlp, chunk, reversed_positions)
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
                winners.append(rows + first * n)
                slots.append(slot)
                found += rows.numel()
        return torch.cat(positive), torch.cat(winners), torch.cat(slots)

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


def _point_features(point_mlp: nn.Sequential, x: Tensor) -> Tensor:
    """The per-point MLP without autograd, its ReLUs in place: (B, N, C) -> (B, N, C') before the last ReLU."""
    layers = list(point_mlp)
    for i in range(0, len(layers), 3):
        x = layers[i + 1](layers[i](x))  # Linear, LayerNorm
        if i + 3 < len(layers):
            x = x.relu_()
    return x


def _maxima_and_first_arg_max(point_mlp: nn.Sequential, points: Tensor, reversed_positions: Tensor):
    """points (B, N, C) -> each channel's maximum over the points (B, C') and its first arg-max (B, C'), before the
    last ReLU; `reversed_positions` (1, N, 1) float32 holds N - i at point i."""
    x = _point_features(point_mlp, points)
    maxima = x.amax(dim=1)  # (B, C')
    at_max = x == maxima.unsqueeze(1)  # (B, N, C')
    indices = points.shape[1] - torch.where(at_max, reversed_positions, 0).amax(dim=1).long()
    return maxima, indices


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
