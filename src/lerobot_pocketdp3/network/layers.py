"""Building blocks shared by the denoisers: the timestep embedding, a two-layer MLP, and the token denoiser
scaffolding (timestep and observation condition, input and output projections) of the Diffusion Mixer and the
Vanilla-MLP ablation."""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn


def sinusoidal_embedding(timesteps: Tensor, dim: int) -> Tensor:
    """(B,) integer or float timesteps -> (B, dim) = [sin(t w_k), cos(t w_k)], w_k = 10000^(-k/(dim/2-1))."""
    half = dim // 2
    freqs = torch.exp(
        torch.arange(half, device=timesteps.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1))
    )
    angles = timesteps.float()[:, None] * freqs[None, :]  # (B, half)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    """Linear, SiLU, Linear: (..., d_in) -> (..., d_out)."""
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_out))


class TokenDenoiser(nn.Module):
    """A denoiser over action tokens of width D: noisy chunk (B, H, A), timestep (B,), condition (B, G) ->
    prediction (B, H, A).

    The timestep's sinusoidal embedding (E) goes through an MLP (E -> 4E -> E) and a projection to D, the
    observation condition through its own projection to D; their sum c (B, D) conditions each block. The chunk is
    projected to D, goes through the blocks ``block(x (B, H, D), c (B, D)) -> (B, H, D)`` in turn, and is projected
    back to A. Subclasses supply the blocks (`make_block`, called `num_blocks` times).
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        hidden_size: int,
        timestep_embed_dim: int,
        num_blocks: int,
        make_block: Callable[[], nn.Module],
    ):
        super().__init__()
        self.timestep_embed_dim = timestep_embed_dim
        self.timestep_mlp = mlp(timestep_embed_dim, 4 * timestep_embed_dim, timestep_embed_dim)
        self.timestep_proj = nn.Linear(timestep_embed_dim, hidden_size)
        self.cond_proj = nn.Linear(cond_dim, hidden_size)
        self.input_proj = nn.Linear(action_dim, hidden_size)
        self.blocks = nn.ModuleList([make_block() for _ in range(num_blocks)])
        self.output_proj = nn.Linear(hidden_size, action_dim)

    def condition(self, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        """(B,), (B, G) -> (B, D): embedded timestep plus projected observation condition."""
        t = self.timestep_mlp(sinusoidal_embedding(timesteps, self.timestep_embed_dim))
        return self.timestep_proj(t) + self.cond_proj(global_cond)

    def forward(self, sample: Tensor, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        c = self.condition(timesteps, global_cond)  # (B, D)
        x = self.input_proj(sample)  # (B, H, D)
        for block in self.blocks:
            x = block(x, c)
        return self.output_proj(x)
