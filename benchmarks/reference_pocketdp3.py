"""Reference PocketDP3 network in plain eager fp32 PyTorch, laid out as the official code lays it out.

Written for this project from the structure of the official code (jhz1192/PocketDP3:
``pocket_diffusion_policy_3d/model/diffusion/diffusion_mixer.py`` and ``policy/pocket_dp3.py``) and of
DP3's point encoder (``diffusion_policy_3d/model/vision/pointnet_extractor.py``); no line is taken from
them. It is the baseline the benchmarks compare against, and ``tests/network/test_reference.py`` checks that it
computes the same function as ``lerobot_pocketdp3`` for the same weights.

Module layout (the official one, not ours)::

    ReferencePocketDP3
      obs_encoder: DP3Encoder
        extractor: PointNetEncoderXYZ (mlp = Sequential of Linear/LayerNorm/ReLU x 3, final_projection)
        state_mlp: Sequential(Linear, ReLU, Linear)
      model: DiffusionMixer
        input_proj, output_proj, time_embed (SinusoidalPosEmb, Linear, SiLU, Linear), time_proj,
        global_cond_proj, blocks[DiMBlock(norm1, norm2, mlp_spatial, mlp_channel, t_modulator)]
      normalizer: MinMaxNormalizer (the official LinearNormalizer in "limits" mode)
      noise_scheduler: diffusers DDIMScheduler

Shapes: B batch, To observation steps, N points, S state dim, T horizon, Da action dim, D hidden size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from torch import Tensor, nn

# --------------------------------------------------------------------------------------------------
# DP3 observation encoder
# --------------------------------------------------------------------------------------------------


def build_mlp(in_dim: int, out_dim: int, hidden: list[int], act: type[nn.Module] = nn.ReLU) -> list[nn.Module]:
    """Linear + activation for each hidden width, then a bare Linear to `out_dim` (DP3's state MLP)."""
    layers: list[nn.Module] = []
    width = in_dim
    for h in hidden:
        layers.append(nn.Linear(width, h))
        layers.append(act())
        width = h
    layers.append(nn.Linear(width, out_dim))
    return layers


class PointNetEncoderXYZ(nn.Module):
    """DP3's xyz PointNet with LayerNorm and a LayerNorm-ed projection. (B, N, 3) -> (B, out_channels)"""

    def __init__(self, in_channels: int = 3, out_channels: int = 64, channels: tuple[int, ...] = (64, 128, 256)):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for c in channels:
            layers.extend([nn.Linear(width, c), nn.LayerNorm(c), nn.ReLU()])
            width = c
        self.mlp = nn.Sequential(*layers)
        self.final_projection = nn.Sequential(nn.Linear(width, out_channels), nn.LayerNorm(out_channels))

    def forward(self, x: Tensor) -> Tensor:
        per_point = self.mlp(x)  # (B, N, channels[-1])
        pooled = torch.max(per_point, dim=1).values  # (B, channels[-1])
        return self.final_projection(pooled)


class DP3Encoder(nn.Module):
    """{'point_cloud': (B, N, 3), 'agent_pos': (B, S)} -> (B, out_channel + state_mlp_size[-1])."""

    def __init__(
        self,
        state_dim: int,
        out_channel: int = 64,
        state_mlp_size: tuple[int, ...] = (64, 64),
        pointnet_channels: tuple[int, ...] = (64, 128, 256),
    ):
        super().__init__()
        self.extractor = PointNetEncoderXYZ(3, out_channel, pointnet_channels)
        self.state_mlp = nn.Sequential(*build_mlp(state_dim, state_mlp_size[-1], list(state_mlp_size[:-1])))
        self.n_output_channels = out_channel + state_mlp_size[-1]

    def forward(self, observations: dict[str, Tensor]) -> Tensor:
        pn_feat = self.extractor(observations["point_cloud"])
        state_feat = self.state_mlp(observations["agent_pos"])
        return torch.cat([pn_feat, state_feat], dim=-1)

    def output_shape(self) -> int:
        return self.n_output_channels


# --------------------------------------------------------------------------------------------------
# Diffusion Mixer
# --------------------------------------------------------------------------------------------------


class SinusoidalPosEmb(nn.Module):
    """(B,) timesteps -> (B, dim): sin half then cos half, frequencies 10000^(-k / (dim/2 - 1))."""

    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, x: Tensor) -> Tensor:
        half = self.dim // 2
        scale = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=x.device, dtype=torch.float32) * -scale)
        args = x.float()[:, None] * freqs[None, :]
        return torch.cat((args.sin(), args.cos()), dim=-1)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """x (B, T, D), shift and scale (B, D) -> x * (1 + scale) + shift, broadcast over T."""
    return x * (1.0 + scale[:, None, :]) + shift[:, None, :]


class DiMBlock(nn.Module):
    """Temporal MLP, channel MLP, gated FiLM by the condition bias. x (B, T, D), bias (B, 1, D) -> (B, T, D)."""

    def __init__(self, spatial_dim: int, hidden_dim: int, mlp_dim: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(hidden_dim)
        self.norm2 = nn.LayerNorm(hidden_dim)
        # The official temporal MLP widens the horizon by a fixed 4, whatever mlp_ratio is.
        self.mlp_spatial = nn.Sequential(
            nn.Linear(spatial_dim, 4 * spatial_dim), nn.SiLU(), nn.Linear(4 * spatial_dim, spatial_dim)
        )
        self.mlp_channel = nn.Sequential(nn.Linear(hidden_dim, mlp_dim), nn.SiLU(), nn.Linear(mlp_dim, hidden_dim))
        self.t_modulator = nn.Sequential(nn.Linear(hidden_dim, mlp_dim), nn.SiLU(), nn.Linear(mlp_dim, 3 * hidden_dim))

    def forward(self, x: Tensor, bias: Tensor) -> Tensor:
        c = bias.squeeze(1)  # (B, D)
        y = self.norm1(x).permute(0, 2, 1)  # (B, D, T)
        x = x + self.mlp_spatial(y).permute(0, 2, 1)
        x = x + self.mlp_channel(self.norm2(x))
        gamma, scale, shift = self.t_modulator(c).chunk(3, dim=-1)  # 3 x (B, D)
        return x + modulate(x, shift, scale) * gamma[:, None, :]


class DiffusionMixer(nn.Module):
    """sample (B, T, Da), timestep (B,) or scalar, global_cond (B, G) -> prediction (B, T, Da)."""

    def __init__(
        self,
        input_dim: int,
        horizon: int,
        hidden_dim: int,
        depth: int = 4,
        mlp_ratio: int = 4,
        diffusion_step_embed_dim: int = 64,
        global_cond_dim: int | None = None,
    ):
        super().__init__()
        e = diffusion_step_embed_dim
        self.input_proj = nn.Linear(input_dim, hidden_dim)
        self.output_proj = nn.Linear(hidden_dim, input_dim)
        self.time_embed = nn.Sequential(SinusoidalPosEmb(e), nn.Linear(e, 4 * e), nn.SiLU(), nn.Linear(4 * e, e))
        self.time_proj = nn.Linear(e, hidden_dim)
        self.global_cond_proj = nn.Linear(global_cond_dim, hidden_dim) if global_cond_dim is not None else None
        self.blocks = nn.ModuleList([DiMBlock(horizon, hidden_dim, hidden_dim * mlp_ratio) for _ in range(depth)])

    def _timesteps(self, timestep: Tensor | int | float, batch: int, device: torch.device) -> Tensor:
        if not torch.is_tensor(timestep):
            timestep = torch.tensor([timestep], dtype=torch.long, device=device)
        elif timestep.dim() == 0:
            timestep = timestep[None]
        return timestep.to(device).expand(batch)

    def condition_bias(self, sample: Tensor, timestep: Tensor | int | float, global_cond: Tensor | None) -> Tensor:
        """(B, 1, D): projected time embedding plus projected observation condition."""
        t = self._timesteps(timestep, sample.shape[0], sample.device)
        bias = self.time_proj(self.time_embed(t))[:, None, :]
        if self.global_cond_proj is not None and global_cond is not None:
            bias = bias + self.global_cond_proj(global_cond.reshape(global_cond.shape[0], -1))[:, None, :]
        return bias

    def forward(self, sample: Tensor, timestep: Tensor | int | float, global_cond: Tensor | None = None) -> Tensor:
        bias = self.condition_bias(sample, timestep, global_cond)
        x = self.input_proj(sample)
        for block in self.blocks:
            x = block(x, bias)
        return self.output_proj(x)


# --------------------------------------------------------------------------------------------------
# Normaliser and policy
# --------------------------------------------------------------------------------------------------


class MinMaxNormalizer(nn.Module):
    """Per-key affine map of [min, max] to [-1, 1] (the official LinearNormalizer's "limits" mode).

    Stats per key have the shape of the last dimension of the data, e.g. (3,) for a cloud (..., N, 3).
    Without stats for a key, the key passes through unchanged.
    """

    def __init__(self, eps: float = 1e-8):
        super().__init__()
        self.eps = eps
        self.scale = nn.ParameterDict()
        self.offset = nn.ParameterDict()

    def fit_min_max(self, key: str, low: Tensor, high: Tensor) -> None:
        span = (high - low).float()
        span = torch.where(span == 0, torch.full_like(span, self.eps), span)
        scale = 2.0 / span
        self.scale[key] = nn.Parameter(scale, requires_grad=False)
        self.offset[key] = nn.Parameter(-1.0 - scale * low.float(), requires_grad=False)

    def normalize(self, data: dict[str, Tensor]) -> dict[str, Tensor]:
        return {k: (v * self.scale[k] + self.offset[k]) if k in self.scale else v for k, v in data.items()}

    def unnormalize(self, key: str, value: Tensor) -> Tensor:
        if key not in self.scale:
            return value
        return (value - self.offset[key]) / self.scale[key]


@dataclass
class ReferenceSpec:
    """Sizes of the reference network (the official config's names)."""

    action_dim: int = 4
    state_dim: int = 9
    horizon: int = 16
    n_obs_steps: int = 2
    n_action_steps: int = 8
    mlp_hidden_dim: int = 64
    mlp_depth: int = 4
    mlp_mlp_ratio: int = 4
    diffusion_step_embed_dim: int = 64
    encoder_output_dim: int = 64
    state_mlp_size: tuple[int, ...] = (64, 64)
    pointnet_channels: tuple[int, ...] = (64, 128, 256)
    num_train_timesteps: int = 100
    num_inference_steps: int = 2
    beta_schedule: str = "squaredcos_cap_v2"
    prediction_type: str = "sample"


def make_ddim(spec: ReferenceSpec) -> DDIMScheduler:
    """The official noise scheduler config (pocket_dp3.yaml)."""
    return DDIMScheduler(
        num_train_timesteps=spec.num_train_timesteps,
        beta_start=0.0001,
        beta_end=0.02,
        beta_schedule=spec.beta_schedule,
        clip_sample=True,
        set_alpha_to_one=True,
        steps_offset=0,
        prediction_type=spec.prediction_type,
    )


class ReferencePocketDP3(nn.Module):
    """Official-style PocketDP3: DP3Encoder + DiffusionMixer + DDIM, observations as a global condition."""

    def __init__(self, spec: ReferenceSpec):
        super().__init__()
        self.spec = spec
        self.obs_encoder = DP3Encoder(
            spec.state_dim, spec.encoder_output_dim, spec.state_mlp_size, spec.pointnet_channels
        )
        self.model = DiffusionMixer(
            input_dim=spec.action_dim,
            horizon=spec.horizon,
            hidden_dim=spec.mlp_hidden_dim,
            depth=spec.mlp_depth,
            mlp_ratio=spec.mlp_mlp_ratio,
            diffusion_step_embed_dim=spec.diffusion_step_embed_dim,
            global_cond_dim=self.obs_encoder.output_shape() * spec.n_obs_steps,
        )
        self.normalizer = MinMaxNormalizer()
        self.noise_scheduler = make_ddim(spec)

    def global_condition(self, nobs: dict[str, Tensor]) -> Tensor:
        """Normalised point_cloud (B, To, N, 3), agent_pos (B, To, S) -> (B, To * (E + S'))."""
        b, to = nobs["point_cloud"].shape[:2]
        flat = {k: v[:, : self.spec.n_obs_steps].reshape(-1, *v.shape[2:]) for k, v in nobs.items()}
        flat["point_cloud"] = flat["point_cloud"][..., :3]
        return self.obs_encoder(flat).reshape(b, -1)

    @torch.no_grad()
    def conditional_sample(
        self, global_cond: Tensor, noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """DDIM loop: (B, G) condition -> normalised trajectory (B, T, Da)."""
        shape = (global_cond.shape[0], self.spec.horizon, self.spec.action_dim)
        if noise is None:
            trajectory = torch.randn(shape, dtype=global_cond.dtype, device=global_cond.device, generator=generator)
        else:
            trajectory = noise.to(device=global_cond.device, dtype=global_cond.dtype).clone()
        scheduler = self.noise_scheduler
        scheduler.set_timesteps(self.spec.num_inference_steps)
        for t in scheduler.timesteps:
            out = self.model(trajectory, t, global_cond=global_cond)
            trajectory = scheduler.step(out, t, trajectory).prev_sample
        return trajectory

    @torch.no_grad()
    def predict_action(self, obs_dict: dict[str, Tensor], noise: Tensor | None = None) -> dict[str, Tensor]:
        """Raw point_cloud (B, To, N, 3), agent_pos (B, To, S) -> action (B, n_action_steps, Da), action_pred."""
        nobs = self.normalizer.normalize(obs_dict)
        naction = self.conditional_sample(self.global_condition(nobs), noise=noise)
        action_pred = self.normalizer.unnormalize("action", naction)
        start = self.spec.n_obs_steps - 1
        return {"action": action_pred[:, start : start + self.spec.n_action_steps], "action_pred": action_pred}

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """Diffusion loss; batch {'obs': {'point_cloud', 'agent_pos'}, 'action': (B, T, Da)} (raw)."""
        nobs = self.normalizer.normalize(batch["obs"])
        nactions = self.normalizer.normalize({"action": batch["action"]})["action"]
        global_cond = self.global_condition(nobs)
        noise = torch.randn(nactions.shape, device=nactions.device)
        timesteps = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (nactions.shape[0],), device=nactions.device
        ).long()
        noisy = self.noise_scheduler.add_noise(nactions, noise, timesteps)
        pred = self.model(noisy, timesteps, global_cond=global_cond)
        target = nactions if self.spec.prediction_type == "sample" else noise
        return nn.functional.mse_loss(pred, target)


# --------------------------------------------------------------------------------------------------
# Loading lerobot_pocketdp3 weights
# --------------------------------------------------------------------------------------------------


def spec_from_config(config) -> ReferenceSpec:
    """ReferenceSpec with the sizes of a PocketDP3Config (xyz-only point clouds)."""
    return ReferenceSpec(
        action_dim=config.action_feature.shape[0],
        state_dim=config.robot_state_feature.shape[0],
        horizon=config.horizon,
        n_obs_steps=config.n_obs_steps,
        n_action_steps=config.n_action_steps,
        mlp_hidden_dim=config.hidden_size,
        mlp_depth=config.num_blocks,
        mlp_mlp_ratio=config.mlp_ratio,
        diffusion_step_embed_dim=config.timestep_embed_dim,
        encoder_output_dim=config.encoder_output_dim,
        state_mlp_size=tuple(config.state_mlp_dims),
        pointnet_channels=tuple(config.pointnet_hidden_dims),
        num_train_timesteps=config.num_train_timesteps,
        num_inference_steps=config.num_inference_steps,
        beta_schedule=config.beta_schedule,
        prediction_type=config.prediction_type,
    )


def key_map(num_blocks: int, n_pointnet_layers: int = 3, n_state_layers: int = 2) -> dict[str, str]:
    """Parameter name prefix in PocketDP3Model -> the same module in ReferencePocketDP3."""
    m = {}
    for i in range(3 * n_pointnet_layers):  # Linear, LayerNorm, ReLU per layer
        m[f"obs_encoder.pointcloud.point_mlp.{i}"] = f"obs_encoder.extractor.mlp.{i}"
    m["obs_encoder.pointcloud.projection.0"] = "obs_encoder.extractor.final_projection.0"
    m["obs_encoder.pointcloud.projection.1"] = "obs_encoder.extractor.final_projection.1"
    for i in range(2 * n_state_layers - 1):
        m[f"obs_encoder.state.mlp.{i}"] = f"obs_encoder.state_mlp.{i}"
    m["denoiser.timestep_mlp.0"] = "model.time_embed.1"  # index 0 there is the sinusoidal embedding
    m["denoiser.timestep_mlp.2"] = "model.time_embed.3"
    m["denoiser.timestep_proj"] = "model.time_proj"
    m["denoiser.cond_proj"] = "model.global_cond_proj"
    m["denoiser.input_proj"] = "model.input_proj"
    m["denoiser.output_proj"] = "model.output_proj"
    for b in range(num_blocks):
        ours, ref = f"denoiser.blocks.{b}", f"model.blocks.{b}"
        m[f"{ours}.norm_temporal"] = f"{ref}.norm1"
        m[f"{ours}.norm_channel"] = f"{ref}.norm2"
        for j in (0, 2):
            m[f"{ours}.temporal_mlp.{j}"] = f"{ref}.mlp_spatial.{j}"
            m[f"{ours}.channel_mlp.{j}"] = f"{ref}.mlp_channel.{j}"
            m[f"{ours}.modulation.{j}"] = f"{ref}.t_modulator.{j}"
    return m


def convert_state_dict(
    ours: dict[str, Tensor], num_blocks: int, n_pointnet_layers: int = 3, n_state_layers: int = 2
) -> dict[str, Tensor]:
    """PocketDP3Model state dict -> ReferencePocketDP3 state dict (network only). Fails on any unmapped key."""
    prefixes = key_map(num_blocks, n_pointnet_layers, n_state_layers)
    out = {}
    for name, value in ours.items():
        module, _, leaf = name.rpartition(".")
        if module not in prefixes:
            raise KeyError(f"no reference module for parameter {name!r}")
        out[f"{prefixes[module]}.{leaf}"] = value
    return out


def reference_from_policy(policy, use_ema: bool = True, dataset_stats: dict | None = None) -> ReferencePocketDP3:
    """A ReferencePocketDP3 with the weights of a PocketDP3Policy (its EMA copy when `use_ema` and present).

    `dataset_stats` ({key: {"min", "max"}} with LeRobot keys) sets the reference's min-max normaliser.
    """
    config = policy.config
    ref = ReferencePocketDP3(spec_from_config(config))
    source = policy.ema if (use_ema and policy.ema is not None) else policy.model
    state = convert_state_dict(
        source.state_dict(), config.num_blocks, len(config.pointnet_hidden_dims), len(config.state_mlp_dims)
    )
    missing, unexpected = ref.load_state_dict(state, strict=False)
    missing = [k for k in missing if not k.startswith("normalizer.")]
    if missing or unexpected:
        raise KeyError(f"weights do not fit the reference: missing {missing}, unexpected {unexpected}")
    if dataset_stats is not None:
        for ours_key, ref_key in (
            ("observation.pointcloud", "point_cloud"),
            ("observation.state", "agent_pos"),
            ("action", "action"),
        ):
            if ours_key in dataset_stats:
                s = dataset_stats[ours_key]
                ref.normalizer.fit_min_max(ref_key, torch.as_tensor(s["min"]), torch.as_tensor(s["max"]))
    return ref.to(next(source.parameters()).device).eval()
