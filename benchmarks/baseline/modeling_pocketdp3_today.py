"""FROZEN COPY (benchmarks/baseline): src/lerobot_pocketdp3/modeling_pocketdp3.py as of commit 8f0f516, the
baseline of the speed benchmarks. Do not edit.

PocketDP3: DP3's point-cloud encoder + a Diffusion Mixer (DiM) denoiser + few-step DDIM sampling.

Call tree: PocketDP3Policy -> PocketDP3Model -> (ObservationEncoder -> PointCloudEncoder, StateEncoder;
DiffusionMixer -> MixerBlock). Shapes: B batch, T observation steps, N points, C point channels,
H horizon, A action dim, D hidden size.
"""

from __future__ import annotations

import copy
import math
from collections import deque

import einops
import safetensors.torch
import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from lerobot_pocketdp3.configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config

ACTION_IS_PAD = "action_is_pad"


# --------------------------------------------------------------------------------------------------
# Observation encoder (DP3's)
# --------------------------------------------------------------------------------------------------


class PointCloudEncoder(nn.Module):
    """Per-point MLP (Linear, LayerNorm, ReLU), max-pool over points, Linear + LayerNorm projection.

    (B, N, C) -> (B, out_dim)
    """

    def __init__(self, in_channels: int, hidden_dims: tuple[int, ...], out_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for h in hidden_dims:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: Tensor) -> Tensor:
        features = self.point_mlp(points)  # (B, N, hidden_dims[-1])
        # torch.max, as the official code: its backward sends each channel's gradient to one arg-max point
        # through the saved indices, about 1.2x faster per training step here than amax's tie-spreading
        # backward (benchmarks/encoder_speedups.py); ties only occur at ReLU's zeros, where both give 0.
        return self.projection(torch.max(features, dim=-2).values)  # (B, out_dim)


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
        self.pointcloud = PointCloudEncoder(self.point_channels, config.pointnet_hidden_dims, config.encoder_output_dim)
        state_ft = config.robot_state_feature
        self.state = StateEncoder(state_ft.shape[0], config.state_mlp_dims) if state_ft is not None else None
        per_step = config.encoder_output_dim + (config.state_mlp_dims[-1] if self.state is not None else 0)
        self.output_dim = per_step * config.n_obs_steps

    def forward(self, pointcloud: Tensor, state: Tensor | None) -> Tensor:
        b, t = pointcloud.shape[:2]
        points = einops.rearrange(pointcloud[..., : self.point_channels], "b t n c -> (b t) n c")
        features = [self.pointcloud(points)]  # (B*T, E)
        if self.state is not None:
            features.append(self.state(einops.rearrange(state, "b t s -> (b t) s")))
        cond = torch.cat(features, dim=-1)  # (B*T, E + S')
        return einops.rearrange(cond, "(b t) d -> b (t d)", b=b, t=t)


# --------------------------------------------------------------------------------------------------
# Diffusion Mixer
# --------------------------------------------------------------------------------------------------


def sinusoidal_embedding(timesteps: Tensor, dim: int) -> Tensor:
    """(B,) integer or float timesteps -> (B, dim) = [sin(t w_k), cos(t w_k)], w_k = 10000^(-k/(dim/2-1))."""
    half = dim // 2
    freqs = torch.exp(
        torch.arange(half, device=timesteps.device, dtype=torch.float32) * (-math.log(10000.0) / (half - 1))
    )
    angles = timesteps.float()[:, None] * freqs[None, :]  # (B, half)
    return torch.cat([angles.sin(), angles.cos()], dim=-1)


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.SiLU(), nn.Linear(d_hidden, d_out))


class MixerBlock(nn.Module):
    """DiM block: temporal mixing, channel mixing, then gated FiLM modulation by the condition.

    x (B, H, D), c (B, D) -> (B, H, D)
    """

    def __init__(self, horizon: int, hidden_size: int, mlp_ratio: int):
        super().__init__()
        self.norm_temporal = nn.LayerNorm(hidden_size)
        self.temporal_mlp = _mlp(horizon, horizon * mlp_ratio, horizon)
        self.norm_channel = nn.LayerNorm(hidden_size)
        self.channel_mlp = _mlp(hidden_size, hidden_size * mlp_ratio, hidden_size)
        self.modulation = _mlp(hidden_size, hidden_size * mlp_ratio, 3 * hidden_size)

    def forward(self, x: Tensor, c: Tensor) -> Tensor:
        x = x + self.temporal_mlp(self.norm_temporal(x).transpose(1, 2)).transpose(1, 2)
        x = x + self.channel_mlp(self.norm_channel(x))
        gate, scale, shift = self.modulation(c).unsqueeze(1).chunk(3, dim=-1)  # 3 x (B, 1, D)
        return x + gate * (x * (1 + scale) + shift)


class DiffusionMixer(nn.Module):
    """Denoiser: noisy action chunk (B, H, A), timestep (B,), condition (B, G) -> prediction (B, H, A)."""

    def __init__(self, config: PocketDP3Config, action_dim: int, cond_dim: int):
        super().__init__()
        d = config.hidden_size
        self.timestep_embed_dim = config.timestep_embed_dim
        self.timestep_mlp = _mlp(config.timestep_embed_dim, 4 * config.timestep_embed_dim, config.timestep_embed_dim)
        self.timestep_proj = nn.Linear(config.timestep_embed_dim, d)
        self.cond_proj = nn.Linear(cond_dim, d)
        self.input_proj = nn.Linear(action_dim, d)
        self.blocks = nn.ModuleList([MixerBlock(config.horizon, d, config.mlp_ratio) for _ in range(config.num_blocks)])
        self.output_proj = nn.Linear(d, action_dim)

    def condition(self, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        """(B,), (B, G) -> (B, D): embedded timestep plus projected observation condition."""
        t = self.timestep_mlp(sinusoidal_embedding(timesteps, self.timestep_embed_dim))
        return self.timestep_proj(t) + self.cond_proj(global_cond)

    def forward(self, sample: Tensor, timesteps: Tensor, global_cond: Tensor) -> Tensor:
        c = self.condition(timesteps, global_cond)
        x = self.input_proj(sample)  # (B, H, D)
        for block in self.blocks:
            x = block(x, c)
        return self.output_proj(x)


# --------------------------------------------------------------------------------------------------
# Model: encoder + denoiser + loss + sampler
# --------------------------------------------------------------------------------------------------


def make_noise_scheduler(config: PocketDP3Config) -> DDIMScheduler:
    return DDIMScheduler(
        num_train_timesteps=config.num_train_timesteps,
        beta_start=config.beta_start,
        beta_end=config.beta_end,
        beta_schedule=config.beta_schedule,
        clip_sample=config.clip_sample,
        clip_sample_range=config.clip_sample_range,
        set_alpha_to_one=config.set_alpha_to_one,
        steps_offset=config.steps_offset,
        prediction_type=config.prediction_type,
    )


class PocketDP3Model(nn.Module):
    """The trainable network: ObservationEncoder and DiffusionMixer."""

    def __init__(self, config: PocketDP3Config):
        super().__init__()
        self.config = config
        self.obs_encoder = ObservationEncoder(config)
        self.mixer = DiffusionMixer(config, config.action_feature.shape[0], self.obs_encoder.output_dim)

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """pointcloud (B, T, N, C), state (B, T, S) -> condition (B, G)."""
        return self.obs_encoder(batch[OBS_POINTCLOUD], batch.get(OBS_STATE))

    def compute_loss(
        self, batch: dict[str, Tensor], scheduler: DDIMScheduler, generator: torch.Generator | None = None
    ) -> Tensor:
        """Diffusion loss on a training batch with `action` (B, H, A); masked by `action_is_pad` (B, H)."""
        actions = batch[ACTION]
        b = actions.shape[0]
        cond = self.encode(batch)
        noise = torch.randn(actions.shape, device=actions.device, dtype=actions.dtype, generator=generator)
        timesteps = torch.randint(
            0, scheduler.config.num_train_timesteps, (b,), device=actions.device, generator=generator
        )
        noisy = scheduler.add_noise(actions, noise, timesteps)
        pred = self.mixer(noisy, timesteps, cond)
        target = actions if self.config.prediction_type == "sample" else noise
        loss = F.mse_loss(pred.float(), target.float(), reduction="none")  # (B, H, A)
        if self.config.mask_loss_for_padding and ACTION_IS_PAD in batch:
            valid = (~batch[ACTION_IS_PAD]).unsqueeze(-1).to(loss.dtype)  # (B, H, 1)
            return (loss * valid).sum() / (valid.sum() * loss.shape[-1]).clamp_min(1.0)
        return loss.mean()

    @torch.no_grad()
    def sample(
        self,
        cond: Tensor,
        scheduler: DDIMScheduler,
        num_inference_steps: int,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """DDIM sampling of an action chunk: condition (B, G) -> normalised actions (B, H, A)."""
        b = cond.shape[0]
        shape = (b, self.config.horizon, self.config.action_feature.shape[0])
        if noise is None:
            x = torch.randn(shape, device=cond.device, dtype=cond.dtype, generator=generator)
        else:
            if tuple(noise.shape) != shape:
                raise ValueError(f"`noise` must have shape {shape} (B, horizon, action dim), got {tuple(noise.shape)}")
            x = noise.to(device=cond.device, dtype=cond.dtype)
        scheduler.set_timesteps(num_inference_steps, device=cond.device)
        for t in scheduler.timesteps:
            pred = self.mixer(x, t.expand(b), cond)
            x = scheduler.step(pred, t, x, generator=generator).prev_sample
        return x


# --------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------


def _check_finite(name: str, value: Tensor) -> None:
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).sum().item()
        raise ValueError(f"`{name}` contains {bad} NaN or inf value(s) (shape {tuple(value.shape)})")


def check_observation(batch: dict[str, Tensor], config: PocketDP3Config, step_dims: int) -> None:
    """Checks the policy inputs. `step_dims` is 1 for (B, ...) single-step inputs, 2 for (B, T, ...)."""
    if OBS_POINTCLOUD not in batch:
        raise ValueError(f"PocketDP3 needs `{OBS_POINTCLOUD}` in the batch, got keys {sorted(batch)}")
    pc = batch[OBS_POINTCLOUD]
    channels = config.pointcloud_feature.shape[-1]
    if pc.ndim != step_dims + 2 or pc.shape[-1] != channels or pc.shape[-2] < 1:
        lead = "(B, N, C)" if step_dims == 1 else "(B, T, N, C)"
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have shape {lead} with C={channels} and N >= 1, got {tuple(pc.shape)}"
        )
    if step_dims == 2 and pc.shape[1] != config.n_obs_steps:
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have {config.n_obs_steps} observation steps (dim 1), got {tuple(pc.shape)}"
        )
    _check_finite(OBS_POINTCLOUD, pc)
    state_ft = config.robot_state_feature
    if state_ft is not None:
        if OBS_STATE not in batch:
            raise ValueError(
                f"PocketDP3 was configured with `{OBS_STATE}` {tuple(state_ft.shape)} but the "
                f"batch has none, got keys {sorted(batch)}"
            )
        state = batch[OBS_STATE]
        if state.ndim != step_dims + 1 or state.shape[-1] != state_ft.shape[0]:
            raise ValueError(f"`{OBS_STATE}` must end in dimension {state_ft.shape[0]}, got shape {tuple(state.shape)}")
        _check_finite(OBS_STATE, state)


def check_action(batch: dict[str, Tensor], config: PocketDP3Config) -> None:
    if ACTION not in batch:
        raise ValueError(f"Training PocketDP3 needs `{ACTION}` in the batch, got keys {sorted(batch)}")
    action = batch[ACTION]
    a = config.action_feature.shape[0]
    if action.ndim != 3 or action.shape[1:] != (config.horizon, a):
        raise ValueError(f"`{ACTION}` must have shape (B, horizon={config.horizon}, A={a}), got {tuple(action.shape)}")
    _check_finite(ACTION, action)


# --------------------------------------------------------------------------------------------------
# Policy
# --------------------------------------------------------------------------------------------------


class PocketDP3Policy(PreTrainedPolicy):
    """PocketDP3 (pocket-scale 3D diffusion policy) as a LeRobot policy."""

    config_class = PocketDP3Config
    name = "pocketdp3"

    def __init__(self, config: PocketDP3Config, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        self.model = PocketDP3Model(config)
        if config.use_ema:
            self.ema = copy.deepcopy(self.model)
            self.ema.requires_grad_(False)
            self.register_buffer("ema_step", torch.zeros((), dtype=torch.long))
        else:
            self.ema = None
        self.noise_scheduler = make_noise_scheduler(config)
        self._queues: dict[str, deque] = {}
        self.reset()

    # ---- LeRobot hooks -------------------------------------------------------------------------

    def get_optim_params(self):
        return self.model.parameters()

    def reset(self):
        """Clears the observation and action queues; call on env.reset()."""
        self._queues = {
            OBS_POINTCLOUD: deque(maxlen=self.config.n_obs_steps),
            ACTION: deque(maxlen=self.config.n_action_steps),
        }
        if self.config.robot_state_feature is not None:
            self._queues[OBS_STATE] = deque(maxlen=self.config.n_obs_steps)

    def ema_decay(self, step: int) -> float:
        """EMA decay after `step` updates: 0 for the first one (copy), then 1 - (1 + k)^-power, capped."""
        k = step - 1
        if k <= 0:
            return 0.0
        return min(1.0 - (1.0 + k) ** -self.config.ema_power, self.config.ema_max_decay)

    @torch.no_grad()
    def update(self) -> None:
        """Advances the EMA of the weights; lerobot-train calls this after each optimizer step."""
        if self.ema is None:
            return
        decay = self.ema_decay(int(self.ema_step))
        ema_params = list(self.ema.parameters())
        params = [p.detach().to(e.dtype) for p, e in zip(self.model.parameters(), ema_params, strict=True)]
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        self.ema_step += 1

    @property
    def inference_model(self) -> PocketDP3Model:
        return self.ema if self.ema is not None else self.model

    # ---- Training --------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        """Diffusion loss on a batch of pointcloud (B, T, N, C), state (B, T, S), action (B, H, A)."""
        check_observation(batch, self.config, step_dims=2)
        check_action(batch, self.config)
        loss = self.model.compute_loss(batch, self.noise_scheduler, generator=generator)
        return loss, {}

    # ---- Inference -------------------------------------------------------------------------------

    @torch.no_grad()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Samples `n_action_steps` normalised actions (B, n_action_steps, A).

        With observation queues filled by `select_action` the queued history is used; otherwise the
        batch must hold pointcloud (B, T, N, C) and state (B, T, S). `noise` (B, horizon, A) pins the
        initial sample.
        """
        if any(len(self._queues[k]) > 0 for k in self._queues if k != ACTION):
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._queues if k != ACTION}
        else:
            check_observation(batch, self.config, step_dims=2)
        model = self.inference_model
        cond = model.encode(batch)
        actions = model.sample(
            cond, self.noise_scheduler, self.config.num_inference_steps, noise=noise, generator=generator
        )
        start = self.config.n_obs_steps - 1
        # float32 out even under autocast (lerobot-eval with use_amp): envs take numpy float actions.
        return actions[:, start : start + self.config.n_action_steps].float()

    @torch.no_grad()
    def select_action(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """One action (B, A) from a single-step observation: pointcloud (B, N, C), state (B, S).

        Keeps the last `n_obs_steps` observations (the first one repeated at the start of an episode)
        and samples a new chunk of `n_action_steps` actions whenever the action queue runs empty.
        """
        check_observation(batch, self.config, step_dims=1)
        batch = {k: v for k, v in batch.items() if k in self._queues and k != ACTION}
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            actions = self.predict_action_chunk(batch, noise=noise, generator=generator)  # (B, n, A)
            self._queues[ACTION].extend(actions.transpose(0, 1))
        return self._queues[ACTION].popleft()

    # ---- Checkpoints -----------------------------------------------------------------------------

    @classmethod
    def _load_as_safetensor(cls, model, model_file: str, map_location: str, strict: bool):
        """Loads weights, refusing any checkpoint whose tensors do not match the config's network."""
        device = "cpu" if str(map_location) == "mps" else str(map_location)
        saved = safetensors.torch.load_file(model_file, device=device)
        expected = model.state_dict()
        missing = sorted(set(expected) - set(saved))
        unexpected = sorted(set(saved) - set(expected))
        mismatched = [
            f"{k}: checkpoint {tuple(saved[k].shape)} vs config {tuple(expected[k].shape)}"
            for k in sorted(set(saved) & set(expected))
            if saved[k].shape != expected[k].shape
        ]
        if missing or unexpected or mismatched:
            parts = []
            if missing:
                parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
            if unexpected:
                parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
            if mismatched:
                parts.append(f"{len(mismatched)} with other shapes (e.g. {mismatched[:3]})")
            raise ValueError(f"Checkpoint {model_file} does not fit this PocketDP3 config: " + "; ".join(parts))
        model.load_state_dict(saved, strict=True)
        return model


def count_parameters(policy: PocketDP3Policy) -> int:
    """Trainable parameters of the network (the EMA copy is not counted)."""
    return sum(p.numel() for p in policy.model.parameters())
