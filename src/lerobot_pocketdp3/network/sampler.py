"""The diffusion process: the noise schedule, the few-step DDIM sampler, and the noise draws of training and
inference (with their seeding and their slicing over distributed ranks)."""

from __future__ import annotations

import weakref

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from torch import Tensor

from ..configuration_pocketdp3 import PocketDP3Config

SCHEDULE_FIELDS = (
    "num_train_timesteps",
    "beta_start",
    "beta_end",
    "beta_schedule",
    "clip_sample",
    "clip_sample_range",
    "set_alpha_to_one",
    "steps_offset",
    "prediction_type",
)
"""The fields of :class:`PocketDP3Config` that are diffusers ``DDIMScheduler`` arguments of the same name."""


def make_noise_scheduler(config: PocketDP3Config) -> DDIMScheduler:
    """The diffusers DDIM scheduler of the config's noise schedule (training noise, inference timesteps)."""
    return DDIMScheduler(**{name: getattr(config, name) for name in SCHEDULE_FIELDS})


DDIM_VARIANTS = ("textbook", "legacy")
"""The DDIM steps :class:`DDIMStep` runs (``PocketDP3Config.ddim_variant``)."""


class DDIMStep:
    """diffusers' ``DDIMScheduler.step`` (eta = 0) at one fixed timestep, with no bookkeeping.

    ``variant="textbook"`` is the installed diffusers' step: the coefficients are computed once, by the same float32
    tensor operations as diffusers, and the step then runs the same tensor operations in the same order, so the
    result is the tensor diffusers returns (tests/benchmarks/test_speed.py checks it). ``variant="legacy"`` is diffusers
    0.11.1's step, the one DP3 and the official PocketDP3 code ran: the clean-sample estimate ``x0`` is the same,
    but with prediction_type "sample" the noise direction is the prediction itself instead of the noise it
    implies, ``sqrt(a_prev) * clip(pred) + sqrt(1 - a_prev) * pred``, and the clip range is 1
    (tests/network/test_sampler.py pins it against a transcription of that step). `pred` and `sample` are (B, H, A).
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


def initial_noise(
    shape: tuple[int, int, int],
    device: torch.device,
    noise: Tensor | None = None,
    generator: torch.Generator | None = None,
) -> Tensor:
    """The initial sample (B, H, A) of a DDIM run, in float32 on `device`: `noise` checked and moved there, or
    drawn from `generator` (the global generator if None)."""
    if noise is None:
        return torch.randn(shape, device=device, generator=generator)
    if tuple(noise.shape) != tuple(shape):
        raise ValueError(f"`noise` must have shape {tuple(shape)} (B, horizon, action dim), got {tuple(noise.shape)}")
    return noise.to(device, torch.float32)


def distributed_rank_and_world() -> tuple[int, int]:
    """(rank, world size) of this process in torch.distributed (torchrun, accelerate), or (0, 1) outside it."""
    if torch.distributed.is_available() and torch.distributed.is_initialized():
        return torch.distributed.get_rank(), torch.distributed.get_world_size()
    return 0, 1


def training_noise_seed(base_seed: int, step: int) -> int:
    """The seed of the diffusion noise and timesteps of training step `step` (0-based) of a run seeded `base_seed`."""
    return (base_seed * 0x9E3779B97F4A7C15 + step) % (2**63)


def training_noise(
    actions: Tensor, num_train_timesteps: int, generator: torch.Generator | None = None
) -> tuple[Tensor, Tensor]:
    """The diffusion noise (B, H, A), like `actions`, and timesteps (B,) of a training batch `actions` (B, H, A).

    LeRobot seeds every rank alike, so each rank draws the noise and timesteps of all `world` ranks and keeps its
    own slice: ranks never share a draw, and the union is what one process would draw for the effective batch. One
    process (world 1) draws its own batch only.
    """
    b = actions.shape[0]
    rank, world = distributed_rank_and_world()
    mine = slice(rank * b, (rank + 1) * b)
    noise = torch.randn(
        (world * b, *actions.shape[1:]), device=actions.device, dtype=actions.dtype, generator=generator
    )
    timesteps = torch.randint(0, num_train_timesteps, (world * b,), device=actions.device, generator=generator)
    return noise[mine], timesteps[mine]
