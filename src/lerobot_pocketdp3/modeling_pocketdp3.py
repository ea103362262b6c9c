"""PocketDP3: DP3's point-cloud encoder + a Diffusion Mixer (DiM) denoiser + few-step DDIM sampling.

Call tree: PocketDP3Policy -> PocketDP3Model -> (ObservationEncoder -> PointCloudEncoder, StateEncoder;
DiffusionMixer -> MixerBlock). Shapes: B batch, T observation steps, N points, C point channels,
H horizon, A action dim, D hidden size.
"""

from __future__ import annotations

import copy
import logging
import math
import weakref
from collections import deque
from collections.abc import Callable

import einops
import safetensors.torch
import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config

ACTION_IS_PAD = "action_is_pad"

logger = logging.getLogger(__name__)


# --------------------------------------------------------------------------------------------------
# Observation encoder (DP3's)
# --------------------------------------------------------------------------------------------------


class PointCloudEncoder(nn.Module):
    """Per-point MLP (Linear, LayerNorm, ReLU), max-pool over points, Linear + LayerNorm projection.

    (B, N, C) -> (B, out_dim)

    With `winners_backward` (the default), a forward pass with autograd on does the per-point MLP twice:
    once over all points without autograd, to find each channel's arg-max point, then with autograd over the
    winning points only (each appears once), whose features are pooled by gathering. Max-pooling sends each
    channel's gradient to its one arg-max point, so the points that win no channel get no gradient: the
    loss and every gradient are those of the dense path (`winners_backward=False`), up to float rounding,
    with the backward pass on the winning points only (at most one per channel).
    """

    def __init__(self, in_channels: int, hidden_dims: tuple[int, ...], out_dim: int, winners_backward: bool = True):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for h in hidden_dims:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        self.point_mlp = nn.Sequential(*layers)
        self.projection = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))
        self.winners_backward = winners_backward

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
        layers = list(self.point_mlp)
        with torch.no_grad():
            x = points
            for i in range(0, len(layers), 3):
                x = layers[i + 1](layers[i](x))  # Linear, LayerNorm
                if i + 3 < len(layers):
                    x = x.relu_()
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

        Per chunk of clouds the maxima come from `amax` (cheaper than `torch.max` with indices on a CPU); a
        point is a winner where some channel equals its maximum, `(x - max).amax(channels) >= 0`; the
        winners' rows are then matched to their channels exactly (the same float tensor on both sides). Of tied
        points the first is kept, as `torch.max` keeps it. A chunk with NaN or inf features takes `torch.max`'s
        arg-max instead, so that they reach the loss as in the dense path.
        """
        b, n = points.shape[:2]
        clouds_per_chunk = max(1, self.CPU_CHUNK_POINTS // n)
        layers = list(self.point_mlp)
        positive, winners, slots = [], [], []
        found = 0
        with torch.no_grad():
            for first in range(0, b, clouds_per_chunk):
                x = points[first : first + clouds_per_chunk]
                for i in range(0, len(layers), 3):
                    x = layers[i + 1](layers[i](x))  # Linear, LayerNorm
                    if i + 3 < len(layers):
                        x = x.relu_()
                bc, _, width = x.shape
                maxima = x.amax(dim=1)  # (bc, C')
                # (the count of a nonzero, not a scalar read-back: this CPU path uses nonzero anyway)
                if (~torch.isfinite(maxima)).view(-1).nonzero().numel() == 0:
                    pos = maxima > 0
                    bar = torch.where(pos, maxima, torch.inf)  # a non-positive channel has no winner
                    rows = ((x - bar.unsqueeze(1)).amax(dim=2) >= 0).view(-1).nonzero().squeeze(1)  # (k,) in bc * n
                    cloud = rows // n
                    holds = x.view(-1, width)[rows] == maxima[cloud]  # (k, C'): the row holds the channel's maximum
                    row, channel = (holds & pos[cloud]).nonzero(as_tuple=True)
                    # the first tied point, as torch.max picks it (ties are common under bf16 autocast)
                    slot = (
                        torch.zeros(bc * width, dtype=torch.long)
                        .scatter_reduce_(
                            0, cloud[row] * width + channel, row + found, reduce="amin", include_self=False
                        )
                        .view(bc, width)
                    )
                else:  # NaN or inf features: torch.max's arg-max, which carries them into the loss as the dense path
                    pos = ~(maxima <= 0)
                    _, indices = torch.max(x, dim=1)  # (bc, C')
                    flat = (indices + n * torch.arange(bc)[:, None]).reshape(-1)
                    rows = torch.unique(flat)  # sorted
                    slot = (torch.searchsorted(rows, flat) + found).view(bc, width)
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
        return self.mix(x, self.modulation(c).unsqueeze(1))

    def mix(self, x: Tensor, modulation: Tensor) -> Tensor:
        """x (B, H, D), the condition's modulation (B, 1, 3D) -> (B, H, D)."""
        x = x + self.temporal_mlp(self.norm_temporal(x).transpose(1, 2)).transpose(1, 2)
        x = x + self.channel_mlp(self.norm_channel(x))
        gate, scale, shift = modulation.chunk(3, dim=-1)  # 3 x (B, 1, D)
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
        self._embeddings: dict[tuple, Tensor] = {}  # inference: sinusoidal embeddings of fixed timesteps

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

    def modulations(self, timesteps: tuple[int, ...], global_cond: Tensor) -> list[Tensor]:
        """Inference: the blocks' modulations for S fixed timesteps at once, S ints, (B, G) -> K x (S, B, 1, 3D).

        The condition depends on the timestep and the observation only, so a whole DDIM run needs one
        timestep MLP, one condition projection and one modulation MLP per block, batched over the steps. The
        timesteps' sinusoidal embeddings (constants) are computed once per device.
        """
        key = (timesteps, global_cond.device)
        if key not in self._embeddings:
            t = torch.tensor(timesteps, device=global_cond.device)
            self._embeddings[key] = sinusoidal_embedding(t, self.timestep_embed_dim)  # (S, E)
        t = self.timestep_proj(self.timestep_mlp(self._embeddings[key]))
        c = t[:, None] + self.cond_proj(global_cond)[None]  # (S, B, D)
        return [block.modulation(c).unsqueeze(2) for block in self.blocks]

    def denoise(self, sample: Tensor, modulations: list[Tensor]) -> Tensor:
        """Inference: forward() with the blocks' modulations given, (B, H, A), K x (B, 1, 3D) -> (B, H, A)."""
        x = self.input_proj(sample)  # (B, H, D)
        for block, modulation in zip(self.blocks, modulations, strict=True):
            x = block.mix(x, modulation)
        return self.output_proj(x)


# --------------------------------------------------------------------------------------------------
# Model: encoder + denoiser + loss + sampler
# --------------------------------------------------------------------------------------------------


def distributed_rank_and_world() -> tuple[int, int]:
    """(rank, world size) of this process in torch.distributed (torchrun, accelerate), or (0, 1) outside it."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def training_noise_seed(base_seed: int, step: int) -> int:
    """The seed of the diffusion noise and timesteps of training step `step` (0-based) of a run seeded `base_seed`."""
    return (base_seed * 0x9E3779B97F4A7C15 + step) % (2**63)


def _forget_host_counters(module: nn.Module, incompatible_keys) -> None:
    """load_state_dict post-hook: the host copies of `ema_step` are re-read from the loaded buffer."""
    module._ema_step_host = None
    module._train_step_host = None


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


def make_denoiser(config: PocketDP3Config, action_dim: int, cond_dim: int) -> nn.Module:
    """The denoiser `config.denoiser` names: (B, H, A), (B,), (B, G) -> (B, H, A)."""
    if config.denoiser == "mixer":
        return DiffusionMixer(config, action_dim, cond_dim)
    from .denoisers import ConditionalUNet1D, VanillaMLPDenoiser

    if config.denoiser == "mlp":
        return VanillaMLPDenoiser(
            action_dim, cond_dim, config.hidden_size, config.num_blocks, config.mlp_ratio, config.timestep_embed_dim
        )
    return ConditionalUNet1D(
        action_dim,
        cond_dim,
        config.unet_down_dims,
        config.unet_kernel_size,
        config.unet_n_groups,
        config.unet_timestep_embed_dim,
    )


DDIM_VARIANTS = ("textbook", "legacy")
"""The DDIM steps :class:`DDIMStep` runs (``PocketDP3Config.ddim_variant``)."""


class DDIMStep:
    """diffusers' ``DDIMScheduler.step`` (eta = 0) at one fixed timestep, with no bookkeeping.

    ``variant="textbook"`` is the installed diffusers' step: the coefficients are computed once, by the same float32
    tensor operations as diffusers, and the step then runs the same tensor operations in the same order, so the
    result is the tensor diffusers returns (tests/test_speed.py checks it). ``variant="legacy"`` is diffusers
    0.11.1's step, the one DP3 and the official PocketDP3 code ran: the clean-sample estimate ``x0`` is the same,
    but with prediction_type "sample" the noise direction is the prediction itself instead of the noise it
    implies, ``sqrt(a_prev) * clip(pred) + sqrt(1 - a_prev) * pred``, and the clip range is 1
    (tests/test_ddim_variants.py pins it against a transcription of that step). `pred` and `sample` are (B, H, A).
    """

    def __init__(self, scheduler: DDIMScheduler, timestep: int, num_inference_steps: int, variant: str = "textbook"):
        cfg = scheduler.config
        if cfg.thresholding or cfg.prediction_type not in ("sample", "epsilon"):
            raise ValueError(
                f"DDIMStep covers prediction_type 'sample' or 'epsilon' without thresholding, got "
                f"{cfg.prediction_type=}, {cfg.thresholding=}"
            )
        if variant not in DDIM_VARIANTS:
            raise ValueError(f"DDIM variant must be one of {DDIM_VARIANTS}, got {variant!r}")
        if variant == "legacy" and cfg.clip_sample and cfg.clip_sample_range != 1.0:
            raise ValueError(f"the legacy DDIM step clips to [-1, 1] only, got {cfg.clip_sample_range=}")
        self.variant = variant
        # diffusers 0.11.1 steered along the prediction itself when it predicted the clean sample.
        self.direction_is_pred = variant == "legacy" and cfg.prediction_type == "sample"
        prev = timestep - cfg.num_train_timesteps // num_inference_steps
        alpha = scheduler.alphas_cumprod[timestep]
        alpha_prev = scheduler.alphas_cumprod[prev] if prev >= 0 else scheduler.final_alpha_cumprod
        self.timestep = timestep
        self.predicts_sample = cfg.prediction_type == "sample"
        self.clip_range = cfg.clip_sample_range if cfg.clip_sample else None
        self.sqrt_alpha = alpha**0.5
        self.sqrt_beta = (1 - alpha) ** 0.5
        self.sqrt_alpha_prev = alpha_prev**0.5
        self.sqrt_beta_prev = (1 - alpha_prev) ** 0.5  # diffusers' (1 - alpha_prev - std**2) ** 0.5, std = 0

    def __call__(self, pred: Tensor, sample: Tensor) -> Tensor:
        if self.direction_is_pred:
            x0, eps = pred, pred
        elif self.predicts_sample:
            x0, eps = pred, (sample - self.sqrt_alpha * pred) / self.sqrt_beta
        else:
            x0, eps = (sample - self.sqrt_beta * pred) / self.sqrt_alpha, pred
        if self.clip_range is not None:
            x0 = x0.clamp(-self.clip_range, self.clip_range)
        return self.sqrt_alpha_prev * x0 + self.sqrt_beta_prev * eps


_DDIM_STEPS: weakref.WeakKeyDictionary[DDIMScheduler, dict[tuple[int, str], list[DDIMStep]]] = (
    weakref.WeakKeyDictionary()
)


def ddim_steps(scheduler: DDIMScheduler, num_inference_steps: int, variant: str = "textbook") -> list[DDIMStep]:
    """The scheduler's inference timesteps (``set_timesteps``) as DDIMSteps of ``variant``, first to last; built
    once per scheduler, step count and variant."""
    per_count = _DDIM_STEPS.setdefault(scheduler, {})
    key = (num_inference_steps, variant)
    if key not in per_count:
        scheduler.set_timesteps(num_inference_steps)
        per_count[key] = [DDIMStep(scheduler, t, num_inference_steps, variant) for t in scheduler.timesteps.tolist()]
    return per_count[key]


class PocketDP3Model(nn.Module):
    """The trainable network: ObservationEncoder and the denoiser (DiffusionMixer by default, `mixer`)."""

    def __init__(self, config: PocketDP3Config):
        super().__init__()
        self.config = config
        self.obs_encoder = ObservationEncoder(config)
        self.mixer = make_denoiser(config, config.action_feature.shape[0], self.obs_encoder.output_dim)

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
        # LeRobot seeds every rank alike, so each rank draws the noise and timesteps of all `world` ranks and
        # keeps its own slice: ranks never share a draw, and the union is what one process would draw for
        # the effective batch. One process (world 1) draws its own batch only.
        rank, world = distributed_rank_and_world()
        mine = slice(rank * b, (rank + 1) * b)
        noise = torch.randn(
            (world * b, *actions.shape[1:]), device=actions.device, dtype=actions.dtype, generator=generator
        )[mine]
        timesteps = torch.randint(
            0, scheduler.config.num_train_timesteps, (world * b,), device=actions.device, generator=generator
        )[mine]
        noisy = scheduler.add_noise(actions, noise, timesteps)
        pred = self.mixer(noisy, timesteps, cond)
        target = actions if self.config.prediction_type == "sample" else noise
        loss = F.mse_loss(pred.float(), target.float(), reduction="none")  # (B, H, A)
        if self.config.mask_loss_for_padding and ACTION_IS_PAD in batch:
            valid = (~batch[ACTION_IS_PAD]).unsqueeze(-1).to(loss.dtype)  # (B, H, 1)
            return (loss * valid).sum() / (valid.sum() * loss.shape[-1]).clamp_min(1.0)
        return loss.mean()

    @torch.inference_mode()
    def sample(
        self,
        cond: Tensor,
        scheduler: DDIMScheduler,
        num_inference_steps: int,
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
        ddim_variant: str = "textbook",
    ) -> Tensor:
        """DDIM sampling of an action chunk (the step of `ddim_variant`): condition (B, G) -> normalised actions
        (B, H, A)."""
        b = cond.shape[0]
        shape = (b, self.config.horizon, self.config.action_feature.shape[0])
        if noise is None:
            x = torch.randn(shape, device=cond.device, dtype=cond.dtype, generator=generator)
        else:
            if tuple(noise.shape) != shape:
                raise ValueError(f"`noise` must have shape {shape} (B, horizon, action dim), got {tuple(noise.shape)}")
            x = noise.to(device=cond.device, dtype=cond.dtype)
        return self.denoise_from(cond, x, ddim_steps(scheduler, num_inference_steps, ddim_variant))

    def denoise_from(self, cond: Tensor, x: Tensor, steps: list[DDIMStep]) -> Tensor:
        """The DDIM loop from the initial sample: condition (B, G), noise (B, H, A) -> actions (B, H, A)."""
        if not isinstance(self.mixer, DiffusionMixer):  # the ablation denoisers: one plain call per step
            for step in steps:
                x = step(self.mixer(x, torch.full((x.shape[0],), step.timestep, device=cond.device), cond), x)
            return x
        modulations = self.mixer.modulations(tuple(step.timestep for step in steps), cond)  # K x (S, B, 1, 3D)
        for i, step in enumerate(steps):
            pred = self.mixer.denoise(x, [m[i] for m in modulations])
            x = step(pred, x)
        return x

    def act(self, pointcloud: Tensor, state: Tensor | None, noise: Tensor, steps: list[DDIMStep]) -> Tensor:
        """Observation to actions in one function (what `inference_backend="compile"` compiles):
        pointcloud (B, T, N, C), state (B, T, S), noise (B, H, A) -> normalised actions (B, H, A)."""
        return self.denoise_from(self.obs_encoder(pointcloud, state), noise, steps)

    def encode_frame(self, pointcloud: Tensor, state: Tensor | None) -> Tensor:
        """One observation step's part of the condition: pointcloud (B, N, C), state (B, S) -> (B, D)."""
        return self.obs_encoder.encode_steps(pointcloud, state)

    def act_with_history(
        self, history: Tensor, pointcloud: Tensor, state: Tensor | None, noise: Tensor, steps: list[DDIMStep]
    ) -> tuple[Tensor, Tensor]:
        """The chunk step of a running episode, whose earlier steps were encoded as they arrived: their features
        history (B, (T-1) * D), the newest step pointcloud (B, N, C), state (B, S), noise (B, H, A) -> normalised
        actions (B, H, A) and the newest step's feature (B, D), for the next chunks. The same condition as `act` on
        the T steps: steps are encoded independently."""
        feature = self.encode_frame(pointcloud, state)  # (B, D)
        return self.denoise_from(torch.cat([history, feature], dim=-1), noise, steps), feature


# --------------------------------------------------------------------------------------------------
# Input checks
# --------------------------------------------------------------------------------------------------


FINITE_CHECK_TRAINING_BATCHES = 2
"""Training batches checked for NaN/inf at the start of a run (every one with `check_finite_every_step`)."""


def _check_finite(name: str, value: Tensor) -> None:
    """Raises on NaN or inf. On a GPU this reads one value back to the host: a sync, so not on every step."""
    if not torch.isfinite(value).all():
        bad = (~torch.isfinite(value)).sum().item()
        raise ValueError(
            f"`{name}` contains {bad} NaN or inf value(s) (shape {tuple(value.shape)}); "
            "clean or drop those frames (the dataset's recording or the sensor produced them)"
        )


def check_observation(
    batch: dict[str, Tensor], config: PocketDP3Config, step_dims: int, check_finite: bool = True
) -> None:
    """Checks the policy inputs. `step_dims` is 1 for (B, ...) single-step inputs, 2 for (B, T, ...).

    Shapes are checked on the host (no sync); `check_finite` adds the NaN/inf check, which syncs on a GPU.
    """
    if OBS_POINTCLOUD not in batch:
        raise ValueError(
            f"PocketDP3 needs `{OBS_POINTCLOUD}` in the batch, got keys {sorted(batch)}; record point clouds "
            "with lerobot-pocketdp3-collect or convert depth with lerobot_pocketdp3.pointcloud"
        )
    pc = batch[OBS_POINTCLOUD]
    channels = config.pointcloud_feature.shape[-1]
    if pc.ndim != step_dims + 2 or pc.shape[-1] != channels or pc.shape[-2] < 1:
        lead = "(B, N, C)" if step_dims == 1 else "(B, T, N, C)"
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have shape {lead} with C={channels} and N >= 1, got {tuple(pc.shape)}"
        )
    n_points = config.pointcloud_feature.shape[0]
    if pc.shape[-2] != n_points:
        raise ValueError(
            f"`{OBS_POINTCLOUD}` has {pc.shape[-2]} points per cloud but this policy was configured for "
            f"{n_points} (the dataset's feature shape); every cloud must have {n_points} points: resample with "
            "lerobot_pocketdp3.pointcloud.sample_fixed_size (or the env's n_points)"
        )
    if step_dims == 2 and pc.shape[1] != config.n_obs_steps:
        raise ValueError(
            f"`{OBS_POINTCLOUD}` must have {config.n_obs_steps} observation steps (dim 1), got {tuple(pc.shape)}"
        )
    if check_finite:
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
        if check_finite:
            _check_finite(OBS_STATE, state)


def check_action(batch: dict[str, Tensor], config: PocketDP3Config, check_finite: bool = True) -> None:
    """Checks the training target `action` (B, horizon, A); `check_finite` as in :func:`check_observation`."""
    if ACTION not in batch:
        raise ValueError(f"Training PocketDP3 needs `{ACTION}` in the batch, got keys {sorted(batch)}")
    action = batch[ACTION]
    a = config.action_feature.shape[0]
    if action.ndim != 3 or action.shape[1:] != (config.horizon, a):
        raise ValueError(f"`{ACTION}` must have shape (B, horizon={config.horizon}, A={a}), got {tuple(action.shape)}")
    if check_finite:
        _check_finite(ACTION, action)


# --------------------------------------------------------------------------------------------------
# Policy
# --------------------------------------------------------------------------------------------------


class _Frame:
    """One observation step of the running episode's history: pointcloud (B, N, C), state (B, S) or None, and
    once computed its feature (B, D), the step's part of the condition."""

    __slots__ = ("pointcloud", "state", "feature")

    def __init__(self, pointcloud: Tensor, state: Tensor | None):
        self.pointcloud, self.state = pointcloud, state
        self.feature: Tensor | None = None


class PocketDP3Policy(PreTrainedPolicy):
    """PocketDP3 (pocket-scale 3D diffusion policy) as a LeRobot policy."""

    config_class = PocketDP3Config
    name = "pocketdp3"

    def __init__(self, config: PocketDP3Config, **kwargs):
        if not isinstance(config, PocketDP3Config):
            kind = getattr(config, "type", None) or type(config).__name__
            raise TypeError(
                f"PocketDP3Policy needs a PocketDP3Config, got {type(config).__name__} (policy type {kind!r}): "
                f"this checkpoint or config belongs to another policy; load it with its own class "
                f"(lerobot.policies.factory.get_policy_class({kind!r})) or pass it as --policy.path to lerobot-eval"
            )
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
        self._checked_training_batches = 0
        # A host copy of `ema_step`, so that update() does not read the device buffer (a sync) every step;
        # cleared when a state dict is loaded.
        self._ema_step_host: int | None = None
        # Training forward calls so far (the step whose noise is drawn next), restored from `ema_step` on load.
        self._train_step_host: int | None = None
        self._noise_generators: dict[torch.device, torch.Generator] = {}
        # inference_backend="compile": per (model, method name), the method compiled
        self._compiled: dict[tuple[int, str], Callable] = {}
        self.register_load_state_dict_pre_hook(_check_loaded_shapes)
        self.register_load_state_dict_post_hook(_forget_host_counters)
        self._queues: dict[str, deque] = {}
        self._frames: deque[_Frame] = deque()
        self.reset()

    # ---- LeRobot hooks -------------------------------------------------------------------------

    def get_optim_params(self) -> list[dict]:
        """The trained model's parameters (not the EMA copy) as one parameter group; with `optimizer_fused` the
        group asks torch's Adam/AdamW for its fused kernel (torch reads `fused` per group)."""
        group: dict = {"params": list(self.model.parameters())}
        if self.config.optimizer_fused:
            group["fused"] = True
        return [group]

    def reset(self):
        """Clears the observation history and the action queue; call on env.reset()."""
        self._queues = {ACTION: deque(maxlen=self.config.n_action_steps)}
        self._frames = deque(maxlen=self.config.n_obs_steps)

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
        if self._ema_step_host is None:  # once per policy object (and after a load): reading a buffer syncs
            self._ema_step_host = int(self.ema_step)
        decay = self.ema_decay(self._ema_step_host)
        ema_params = list(self.ema.parameters())
        params = [p.detach().to(e.dtype) for p, e in zip(self.model.parameters(), ema_params, strict=True)]
        torch._foreach_lerp_(ema_params, params, 1.0 - decay)
        self.ema_step += 1
        self._ema_step_host += 1

    @property
    def inference_model(self) -> PocketDP3Model:
        return self.ema if self.ema is not None else self.model

    # ---- Training --------------------------------------------------------------------------------

    def forward(self, batch: dict[str, Tensor], generator: torch.Generator | None = None) -> tuple[Tensor, dict]:
        """Diffusion loss on a batch of pointcloud (B, T, N, C), state (B, T, S), action (B, H, A)."""
        # NaN/inf checks sync a GPU with the host: only the first batches, unless `check_finite_every_step`.
        check_finite = (
            self.config.check_finite_every_step or self._checked_training_batches < FINITE_CHECK_TRAINING_BATCHES
        )
        check_observation(batch, self.config, step_dims=2, check_finite=check_finite)
        check_action(batch, self.config, check_finite=check_finite)
        self._checked_training_batches += int(check_finite)
        if generator is None:
            generator = self._training_generator(batch[ACTION].device)
        loss = self.model.compute_loss(batch, self.noise_scheduler, generator=generator)
        return loss, {}

    def _training_generator(self, device: torch.device) -> torch.Generator:
        """The generator of this training step's noise and timesteps, seeded from (torch seed, step).

        Seeding each step from the run's seed (``torch.initial_seed()``, which lerobot-train sets from ``--seed``)
        and the step count makes the draws a function of the step alone: a resumed run draws what the
        uninterrupted one drew (the global generator would not do: lerobot-train's data loader takes a draw from
        it after restoring it on resume), and nothing else that uses the global generator shifts them. The step
        count is kept on the host and restored from ``ema_step`` with the checkpoint (without EMA a resumed run
        counts from 0). Ranks differ by the slice each takes (:meth:`PocketDP3Model.compute_loss`).
        """
        if self._train_step_host is None:  # once per policy object (and after a load)
            self._train_step_host = int(self.ema_step) if self.ema is not None else 0
        step = self._train_step_host
        if self.training:
            self._train_step_host += 1
        generator = self._noise_generators.get(device)
        if generator is None:
            generator = self._noise_generators[device] = torch.Generator(device=device)
        return generator.manual_seed(training_noise_seed(torch.initial_seed(), step))

    # ---- Inference -------------------------------------------------------------------------------

    def _ddim_steps(self) -> list[DDIMStep]:
        """The DDIM steps the config asks for (`num_inference_steps`, `ddim_variant`)."""
        return ddim_steps(self.noise_scheduler, self.config.num_inference_steps, self.config.ddim_variant)

    @torch.inference_mode()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Samples `n_action_steps` normalised actions (B, n_action_steps, A).

        With an observation history filled by `select_action` the history is used; otherwise the
        batch must hold pointcloud (B, T, N, C) and state (B, T, S). `noise` (B, horizon, A) pins the
        initial sample.
        """
        if self._frames:
            return self._chunk_from_history(noise, generator)
        check_observation(batch, self.config, step_dims=2)
        model = self.inference_model
        if self.config.inference_backend == "compile":
            noise = self._initial_noise(batch[OBS_POINTCLOUD], noise, generator)
            actions = self._run_compiled(
                model, "act", batch[OBS_POINTCLOUD], batch.get(OBS_STATE), noise, self._ddim_steps()
            )
        else:
            cond = model.encode(batch)
            actions = model.sample(
                cond,
                self.noise_scheduler,
                self.config.num_inference_steps,
                noise=noise,
                generator=generator,
                ddim_variant=self.config.ddim_variant,
            )
        return self._executed_part(actions)

    def _executed_part(self, actions: Tensor) -> Tensor:
        """(B, horizon, A) -> the `n_action_steps` actions from the current step on, (B, n_action_steps, A)."""
        start = self.config.n_obs_steps - 1
        # float32 out even under autocast (lerobot-eval with use_amp): envs take numpy float actions.
        return actions[:, start : start + self.config.n_action_steps].float()

    def _chunk_from_history(self, noise: Tensor | None, generator: torch.Generator | None) -> Tensor:
        """A chunk from the history kept by `select_action`: the earlier steps' features are reused (encoded as
        they arrived, or here if not yet), so the call encodes the newest point cloud only."""
        frames = list(self._frames)
        newest, earlier = frames[-1], frames[:-1]
        model = self.inference_model
        self._encode_frames(model, earlier)
        if self.config.inference_backend == "compile":
            # At an episode's first chunk the earlier frames are the newest one repeated: encoded above, and once
            # more inside the program (one extra point-cloud pass per episode, for one program fewer).
            noise = self._initial_noise(newest.pointcloud, noise, generator)
            steps = self._ddim_steps()
            if earlier:
                history = torch.cat([f.feature for f in earlier], dim=-1)  # (B, (T-1) * D)
                actions, newest.feature = self._run_compiled(
                    model, "act_with_history", history, newest.pointcloud, newest.state, noise, steps
                )
            else:  # n_obs_steps == 1
                state = newest.state.unsqueeze(1) if newest.state is not None else None
                actions = self._run_compiled(model, "act", newest.pointcloud.unsqueeze(1), state, noise, steps)
        else:
            if newest.feature is None:
                newest.feature = model.encode_frame(newest.pointcloud, newest.state)
            cond = torch.cat([f.feature for f in frames], dim=-1)  # (B, T * D)
            actions = model.sample(
                cond,
                self.noise_scheduler,
                self.config.num_inference_steps,
                noise=noise,
                generator=generator,
                ddim_variant=self.config.ddim_variant,
            )
        return self._executed_part(actions)

    @torch.inference_mode()
    def _encode_frames(self, model: PocketDP3Model, frames: list[_Frame]) -> None:
        """Computes the features of the frames that have none yet (a frame repeated in the history, once)."""
        for frame in frames:
            if frame.feature is None:
                if self.config.inference_backend == "compile":
                    frame.feature = self._run_compiled(model, "encode_frame", frame.pointcloud, frame.state)
                else:
                    frame.feature = model.encode_frame(frame.pointcloud, frame.state)

    def _initial_noise(self, pointcloud: Tensor, noise: Tensor | None, generator: torch.Generator | None) -> Tensor:
        """The initial sample (B, horizon, A) for a compiled call, drawn in float32 as the eager path draws it for a
        float32 condition, so the same noise or generator gives the same actions."""
        shape = (pointcloud.shape[0], self.config.horizon, self.config.action_feature.shape[0])
        if noise is None:
            return torch.randn(shape, device=pointcloud.device, generator=generator)
        if tuple(noise.shape) != shape:
            raise ValueError(f"`noise` must have shape {shape} (B, horizon, action dim), got {tuple(noise.shape)}")
        return noise.to(pointcloud.device, torch.float32)

    def _run_compiled(self, model: PocketDP3Model, name: str, *args) -> Tensor:
        """`model.<name>` (`act`, `act_with_history` or `encode_frame`) through torch.compile (Inductor), compiled
        on its first call for each input shape, dtype and device, then one fused program per call. The same
        inputs give the eager path's values to float rounding (tests/test_compile_backend.py).

        Inductor's C++ wrapper (``cpp_wrapper``) launches the program's kernels and matrix calls from C++ instead of
        a generated Python function, which costs less per call at the same compile time. The weights are inputs of
        the program, not constants, so an optimizer step or `load_state_dict` is seen by the next call (Inductor's
        weight freezing, which would make them constants, is not used)."""
        compiled = self._compiled.get((id(model), name))
        if compiled is None:
            compiled = self._compiled[(id(model), name)] = torch.compile(
                getattr(model, name), dynamic=False, options={"cpp_wrapper": True}
            )
        try:
            return compiled(*args)
        except torch._dynamo.exc.BackendCompilerFailed as e:  # e.g. no C++ compiler on a CPU, no Triton on a GPU
            device = args[0].device.type
            raise RuntimeError(
                f"inference_backend='compile' could not compile for {device} "
                f"({type(e.inner_exception).__name__}: {e.inner_exception}); it needs a C++ compiler "
                "on a CPU or Triton on a GPU. Use --policy.inference_backend=eager instead."
            ) from e

    @torch.no_grad()
    def select_action(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """One action (B, A) from a single-step observation: pointcloud (B, N, C), state (B, S).

        Keeps the last `n_obs_steps` observations (the first one repeated at the start of an episode)
        and samples a new chunk of `n_action_steps` actions whenever the action queue runs empty. A step whose
        observation the next chunk will use (one of the last `n_obs_steps - 1` before it) encodes it as it
        arrives, so the chunk step encodes only its own point cloud: the same work per chunk, spread over the
        steps, and the same actions (to float rounding) as encoding the whole history in the chunk step.
        """
        check_observation(batch, self.config, step_dims=1)
        state = batch[OBS_STATE] if self.config.robot_state_feature is not None else None
        frame = _Frame(batch[OBS_POINTCLOUD], state)
        if not self._frames:  # the first observation of an episode fills the history
            self._frames.extend([frame] * self.config.n_obs_steps)
        else:
            self._frames.append(frame)
        actions = self._queues[ACTION]
        if not actions:
            actions.extend(self.predict_action_chunk(batch, noise=noise, generator=generator).transpose(0, 1))
        elif len(actions) < self.config.n_obs_steps:  # this observation is in the next chunk's history
            self._encode_frames(self.inference_model, [frame])
        return actions.popleft()

    # ---- Checkpoints -----------------------------------------------------------------------------

    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, strict: bool = True, **kwargs) -> PocketDP3Policy:
        """LeRobot's ``from_pretrained``, with one clear error for weights that cannot be read or do not fit.

        ``strict`` defaults to True here (LeRobot's default is False): a PocketDP3 network with a layer left at its
        random initialisation, or with its EMA weights dropped, acts wrongly with no other sign, so weights whose
        names are not exactly the config's network's are refused; ``strict=False`` loads those that fit and logs the
        rest. Weights of another shape are refused either way (torch cannot load them), naming the action dimension
        when that is what differs.
        """
        try:
            policy = super().from_pretrained(pretrained_name_or_path, strict=False, **kwargs)
        except safetensors.SafetensorError as err:
            raise ValueError(
                f"Checkpoint {pretrained_name_or_path}: model.safetensors cannot be read ({type(err).__name__}: "
                f"{err}): the file is truncated or corrupted (an interrupted copy, download or save?); copy or "
                "download it again, or use another checkpoint (lerobot-train keeps one per --save_freq steps)"
            ) from err
        misfit = policy.__dict__.pop("_checkpoint_misfit", None)
        if misfit:
            message = f"Checkpoint {pretrained_name_or_path} does not fit this PocketDP3 config: {misfit}"
            if strict:
                raise ValueError(f"{message} (strict=False loads the weights that fit)")
            logger.warning(message)
        return policy


def _checkpoint_misfit(saved: dict[str, tuple], expected: dict[str, tuple]) -> tuple[str, bool]:
    """What differs between a checkpoint's and a network's tensor shapes (name -> shape), and whether any shape does
    (which no loading can accept); ("", False) when they fit."""
    missing = sorted(set(expected) - set(saved))
    unexpected = sorted(set(saved) - set(expected))
    mismatched = [
        f"{k}: checkpoint {saved[k]} vs config {expected[k]}"
        for k in sorted(set(saved) & set(expected))
        if saved[k] != expected[k]
    ]
    parts = []
    if missing:
        parts.append(f"{len(missing)} missing (e.g. {missing[:3]})")
    if unexpected:
        parts.append(f"{len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    if mismatched:
        parts.append(f"{len(mismatched)} with other shapes (e.g. {mismatched[:3]})")
    out_key = "model.mixer.output_proj.bias"
    if out_key in saved and out_key in expected and saved[out_key] != expected[out_key]:
        parts.append(
            f"the checkpoint acts in {saved[out_key][0]} dimensions but the config (from the env or dataset) in "
            f"{expected[out_key][0]}: the action dimension of the data it was trained on differs from this env's; "
            "evaluate on the env the data came from"
        )
    return "; ".join(parts), bool(mismatched)


def _check_loaded_shapes(module: nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """load_state_dict pre-hook of the policy: refuses tensors of other shapes with one error naming them, and notes
    missing or unexpected names for :meth:`PocketDP3Policy.from_pretrained`, which honours ``strict``."""
    if prefix:
        return
    saved = {k: tuple(v.shape) for k, v in state_dict.items()}
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    misfit, fatal = _checkpoint_misfit(saved, expected)
    if fatal:
        raise ValueError(f"Checkpoint does not fit this PocketDP3 config: {misfit}")
    module.__dict__["_checkpoint_misfit"] = misfit


def count_parameters(policy: PocketDP3Policy) -> int:
    """Trainable parameters of the network (the EMA copy is not counted)."""
    return sum(p.numel() for p in policy.model.parameters())
