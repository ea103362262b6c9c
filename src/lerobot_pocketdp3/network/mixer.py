"""The Diffusion Mixer (DiM): the denoiser of PocketDP3.

noisy action chunk (B, H, A), timestep (B,), observation condition (B, G) -> prediction (B, H, A).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from ..configuration_pocketdp3 import PocketDP3Config
from .layers import TokenDenoiser, mlp, sinusoidal_embedding


class MixerBlock(nn.Module):
    """DiM block: temporal mixing, channel mixing, then gated FiLM modulation by the condition.

    x (B, H, D), c (B, D) -> (B, H, D)
    """

    def __init__(self, horizon: int, hidden_size: int, mlp_ratio: int):
        super().__init__()
        self.norm_temporal = nn.LayerNorm(hidden_size)
        self.temporal_mlp = mlp(horizon, horizon * mlp_ratio, horizon)
        self.norm_channel = nn.LayerNorm(hidden_size)
        self.channel_mlp = mlp(hidden_size, hidden_size * mlp_ratio, hidden_size)
        self.modulation = mlp(hidden_size, hidden_size * mlp_ratio, 3 * hidden_size)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        return self.mix(x, self.modulation(c).unsqueeze(1))

    def mix(self, x: Tensor, modulation: Tensor) -> Tensor:
        """x (B, H, D), the condition's modulation (B, 1, 3D) -> (B, H, D)."""
        x = x + self.temporal_mlp(self.norm_temporal(x).transpose(1, 2)).transpose(1, 2)
        x = x + self.channel_mlp(self.norm_channel(x))
        gate, scale, shift = modulation.chunk(3, dim=-1)  # 3 x (B, 1, D)
        return x + gate * (x * (1 + scale) + shift)


class DiffusionMixer(TokenDenoiser):
    """The Diffusion Mixer: noisy action chunk (B, H, A), timestep (B,), condition (B, G) -> prediction (B, H, A).

    The token denoiser of :class:`~.layers.TokenDenoiser` with `config.num_blocks` :class:`MixerBlock` blocks of
    width `config.hidden_size`; at inference the blocks' modulations of a whole DDIM run are computed at once
    (`modulations`, then `denoise` per step).
    """

    def __init__(self, config: PocketDP3Config, action_dim: int, cond_dim: int):
        super().__init__(
            action_dim,
            cond_dim,
            config.hidden_size,
            config.timestep_embed_dim,
            config.num_blocks,
            lambda: MixerBlock(config.horizon, config.hidden_size, config.mlp_ratio),
        )
        self._embeddings: dict[tuple, Tensor] = {}  # inference: sinusoidal embeddings of fixed timesteps

    def modulations(self, timesteps: tuple[int, ...], global_cond: Tensor, native: bool = False) -> Tensor:
        """Inference: the blocks' modulations for S fixed timesteps at once, S ints, (B, G) -> (K, S, B, 3D).

        The condition depends on the timestep and the observation only, so a whole DDIM run needs one
        timestep MLP, one condition projection and one modulation MLP per block, batched over the steps. The
        timesteps' sinusoidal embeddings (constants) are computed once per device; a compiled program computes them
        itself (a cache read there would be guarded on, and its first filling would compile the program again).
        `native`: PocketDP3's C++ operator (``torch.ops.lerobot_pocketdp3.mixer_modulations``, float32 on a CPU; the
        caller checks that it is available) computes them after the embeddings, the same values to float rounding.
        """
        key = (timesteps, global_cond.device)
        if torch.compiler.is_compiling():
            embeddings = sinusoidal_embedding(torch.tensor(timesteps, device=key[1]), self.timestep_embed_dim)
        else:
            if key not in self._embeddings:
                t = torch.tensor(timesteps, device=global_cond.device)
                self._embeddings[key] = sinusoidal_embedding(t, self.timestep_embed_dim)  # (S, E)
            embeddings = self._embeddings[key]
        if native:
            return torch.ops.lerobot_pocketdp3.mixer_modulations(global_cond, embeddings, self.modulation_weights())
        t = self.timestep_proj(self.timestep_mlp(embeddings))
        c = t[:, None] + self.cond_proj(global_cond)[None]  # (S, B, D)
        return torch.stack([block.modulation(c) for block in self.blocks])

    def denoise(self, sample: Tensor, modulation: Tensor, native: bool = False) -> Tensor:
        """Inference: forward() with the blocks' modulations of this step given, (B, H, A), (K, B, 3D) -> (B, H, A).

        `native`: the step is PocketDP3's C++ operator (``torch.ops.lerobot_pocketdp3.mixer_step``, float32 on a
        CPU; the caller checks that it is available), the same computation to float rounding."""
        if native:
            weights, eps = self.step_weights()
            return torch.ops.lerobot_pocketdp3.mixer_step(sample, modulation, weights, eps)
        x = self.input_proj(sample)  # (B, H, D)
        for block, m in zip(self.blocks, modulation, strict=True):
            x = block.mix(x, m.unsqueeze(1))
        return self.output_proj(x)

    def modulation_weights(self) -> list[Tensor]:
        """The weights of :meth:`modulations` in the C++ operator's order: the timestep MLP's two Linears' weights and
        biases, the timestep projection's, the condition projection's, then each block's modulation MLP's two."""
        weights = []
        for linear in (self.timestep_mlp[0], self.timestep_mlp[2], self.timestep_proj, self.cond_proj):
            weights += [linear.weight, linear.bias]
        for block in self.blocks:
            weights += [block.modulation[0].weight, block.modulation[0].bias]
            weights += [block.modulation[2].weight, block.modulation[2].bias]
        return weights

    def step_weights(self) -> tuple[list[Tensor], list[float]]:
        """The weights of :meth:`denoise` in the C++ operator's order, and its LayerNorms' eps (2 per block): the
        input projection's weight and bias; per block the temporal LayerNorm's weight and bias, the temporal MLP's
        two Linears' weights and biases, then the same four for the channel side; the output projection's."""
        weights = [self.input_proj.weight, self.input_proj.bias]
        eps = []
        for block in self.blocks:
            for norm, mlp_ in ((block.norm_temporal, block.temporal_mlp), (block.norm_channel, block.channel_mlp)):
                weights += [norm.weight, norm.bias, mlp_[0].weight, mlp_[0].bias, mlp_[2].weight, mlp_[2].bias]
                eps.append(norm.eps)
        return [*weights, self.output_proj.weight, self.output_proj.bias], eps
