"""The paper's ablation denoisers (Tab. "Ablation on design choices"), selectable with ``--policy.denoiser``.

Both take the same inputs as the Diffusion Mixer (:mod:`.mixer`) and sit behind the same observation encoder:
noisy action chunk (B, H, A), diffusion timestep (B,), observation condition (B, G) -> prediction (B, H, A).

* :class:`VanillaMLPDenoiser` (``denoiser="mlp"``): the paper's "pure MLP architecture with FiLM-based
  conditioning". The paper says the DiM block "augments the MLP with residual connections and a temporal
  fusion module", so this is a DiM without either: per action step, K blocks of a channel MLP
  (LayerNorm, Linear, SiLU, Linear) followed by FiLM from the condition, with no residual path and no mixing
  across the horizon. Its condition vector is built exactly as DiM's. The hidden size is tuned to the paper's
  1.73M parameters with Adroit shapes (the paper: "we tune the hidden size for each setting").
* :class:`ConditionalUNet1D` (``denoiser="unet"``): DP3's conditional 1-D U-Net (the diffusion-policy
  ConditionalUnet1D with FiLM conditioning, kernel 5, GroupNorm of 8 groups, Mish, a 128-d timestep embedding)
  "obtained by reducing the intermediate channel width": channel widths (64, 128, 256) instead of DP3's
  (512, 1024, 2048), which gives the paper's 1.85M parameters with Adroit shapes.

Parameter counts with Adroit shapes (state 24, action 26, horizon 16, 2 observation steps), encoder included:
mixer base 1,735,514 (paper 1.73M), mlp 1,731,194 (paper 1.73M), unet 1,852,442 (paper 1.85M); pinned in
``tests/network/test_ablations.py``.
"""

from __future__ import annotations

import einops
import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn

from .layers import TokenDenoiser, mlp, sinusoidal_embedding

# --------------------------------------------------------------------------------------------------
# Vanilla-MLP
# --------------------------------------------------------------------------------------------------


class FiLMMLPBlock(nn.Module):
    """Channel MLP, then FiLM by the condition; no residual path. x (B, H, D), c (B, D) -> (B, H, D)"""

    def __init__(self, hidden_size: int, mlp_ratio: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden_size)
        self.mlp = mlp(hidden_size, hidden_size * mlp_ratio, hidden_size)
        self.film = nn.Linear(hidden_size, 2 * hidden_size)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        scale, shift = self.film(F.silu(c)).unsqueeze(1).chunk(2, dim=-1)  # 2 x (B, 1, D)
        return self.mlp(self.norm(x)) * (1 + scale) + shift


class VanillaMLPDenoiser(TokenDenoiser):
    """Vanilla-MLP: (B, H, A), (B,), (B, G) -> (B, H, A); the token denoiser of :class:`~.layers.TokenDenoiser`
    (the Diffusion Mixer's condition, input and output) with `num_blocks` :class:`FiLMMLPBlock` blocks."""

    def __init__(
        self, action_dim: int, cond_dim: int, hidden_size: int, num_blocks: int, mlp_ratio: int, timestep_embed_dim: int
    ):
        super().__init__(
            action_dim,
            cond_dim,
            hidden_size,
            timestep_embed_dim,
            num_blocks,
            lambda: FiLMMLPBlock(hidden_size, mlp_ratio),
        )


# --------------------------------------------------------------------------------------------------
# Vanilla-UNet (DP3's conditional 1-D U-Net, narrower)
# --------------------------------------------------------------------------------------------------


class Conv1dBlock(nn.Module):
    """Conv1d (same padding) -> GroupNorm -> Mish. (B, C_in, H) -> (B, C_out, H)"""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.block = nn.Sequential(
            nn.Conv1d(in_channels, out_channels, kernel_size, padding=kernel_size // 2),
            nn.GroupNorm(n_groups, out_channels),
            nn.Mish(),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM (scale, bias) from the condition between them, plus a residual projection.

    x (B, C_in, H), cond (B, E) -> (B, C_out, H)
    """

    def __init__(self, in_channels: int, out_channels: int, cond_dim: int, kernel_size: int, n_groups: int):
        super().__init__()
        self.first = Conv1dBlock(in_channels, out_channels, kernel_size, n_groups)
        self.second = Conv1dBlock(out_channels, out_channels, kernel_size, n_groups)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, 2 * out_channels))
        self.residual = nn.Conv1d(in_channels, out_channels, 1) if in_channels != out_channels else nn.Identity()

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        scale, bias = einops.rearrange(self.film(cond), "b (two c) -> two b c 1", two=2)
        out = scale * self.first(x) + bias
        return self.second(out) + self.residual(x)


class ConditionalUNet1D(nn.Module):
    """DP3's conditional U-Net over the horizon: (B, H, A), (B,), (B, G) -> (B, H, A).

    Down path: per level two residual blocks, then a stride-2 conv (not after the last level); two middle
    blocks; up path over the levels but the first, each taking the skip of its own resolution, two residual
    blocks and a transposed conv back up; a final conv block and a 1x1 conv.
    The condition of every block is the timestep embedding (sinusoidal, MLP with Mish) concatenated with the
    observation condition. The horizon must be divisible by 2 ** (levels - 1).
    """

    def __init__(
        self,
        action_dim: int,
        cond_dim: int,
        down_dims: tuple[int, ...],
        kernel_size: int,
        n_groups: int,
        timestep_embed_dim: int,
    ):
        super().__init__()
        self.timestep_embed_dim = timestep_embed_dim
        self.timestep_mlp = nn.Sequential(
            nn.Linear(timestep_embed_dim, 4 * timestep_embed_dim),
            nn.Mish(),
            nn.Linear(4 * timestep_embed_dim, timestep_embed_dim),
        )
        block_cond = timestep_embed_dim + cond_dim
        widths = [action_dim, *down_dims]
        levels = list(zip(widths[:-1], widths[1:], strict=True))  # (in, out) per level

        def block(c_in: int, c_out: int) -> ConditionalResidualBlock1D:
            return ConditionalResidualBlock1D(c_in, c_out, block_cond, kernel_size, n_groups)

        self.down = nn.ModuleList()
        for i, (c_in, c_out) in enumerate(levels):
            last = i == len(levels) - 1
            resample = nn.Identity() if last else nn.Conv1d(c_out, c_out, 3, stride=2, padding=1)
            self.down.append(nn.ModuleList([block(c_in, c_out), block(c_out, c_out), resample]))
        self.mid = nn.ModuleList([block(down_dims[-1], down_dims[-1]), block(down_dims[-1], down_dims[-1])])
        self.up = nn.ModuleList()
        for c_in, c_out in reversed(levels[1:]):  # one upsampling per downsampling; level 0's skip is unused
            upsample = nn.ConvTranspose1d(c_in, c_in, 4, stride=2, padding=1)
            self.up.append(nn.ModuleList([block(2 * c_out, c_in), block(c_in, c_in), upsample]))
        self.final = nn.Sequential(
            Conv1dBlock(down_dims[0], down_dims[0], kernel_size, n_groups), nn.Conv1d(down_dims[0], action_dim, 1)
        )

    def forward(self, sample: Tensor, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        t = self.timestep_mlp(sinusoidal_embedding(timesteps, self.timestep_embed_dim))
        cond = torch.cat([t, global_cond], dim=-1)  # (B, E + G)
        x = einops.rearrange(sample, "b h a -> b a h")
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, cond), cond)
            skips.append(x)
            x = downsample(x)
        for mid in self.mid:
            x = mid(x, cond)
        for first, second, upsample in self.up:
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, cond), cond))
        return einops.rearrange(self.final(x), "b a h -> b h a")
