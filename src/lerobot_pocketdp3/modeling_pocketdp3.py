"""PocketDP3 as a LeRobot policy: DP3's point-cloud encoder + a Diffusion Mixer (DiM) denoiser + few-step DDIM.

This module holds LeRobot's side (the policy class, its training and inference hooks, EMA, checkpoints); the
network is :mod:`lerobot_pocketdp3.network`. Call tree: PocketDP3Policy -> PocketDP3Model -> (ObservationEncoder ->
PointCloudEncoder, StateEncoder; DiffusionMixer -> MixerBlock). Shapes: B batch, T observation steps, N points,
C point channels, S state dim, H horizon, A action dim.
"""

from __future__ import annotations

import copy
import logging
from collections import deque

import safetensors.torch
import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from .allocator import keep_freed_memory
from .configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from .network.checks import FINITE_CHECK_TRAINING_BATCHES, check_action, check_observation
from .network.inference import ChunkSampler
from .network.model import PocketDP3Model
from .network.sampler import make_noise_scheduler, training_noise_seed

logger = logging.getLogger(__name__)


def _forget_host_counters(module: nn.Module, incompatible_keys) -> None:
    """load_state_dict post-hook: the host copies of `ema_step` are re-read from the loaded buffer."""
    module._ema_step_host = None
    module._train_step_host = None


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
        self.register_load_state_dict_pre_hook(_check_loaded_shapes)
        self.register_load_state_dict_post_hook(_forget_host_counters)
        self._queues: dict[str, deque] = {}
        self._sampler = ChunkSampler(config, self.noise_scheduler)  # observation history, compiled programs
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
        self._sampler.reset()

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
        if self.config.cpu_keep_freed_memory and self.training and batch[ACTION].device.type == "cpu":
            keep_freed_memory()  # once per process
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
        counts from 0). Ranks differ by the slice each takes (:func:`~.network.sampler.training_noise`).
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

    @torch.inference_mode()
    def predict_action_chunk(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, generator: torch.Generator | None = None
    ) -> Tensor:
        """Samples `n_action_steps` normalised actions (B, n_action_steps, A).

        With an observation history filled by `select_action` the history is used; otherwise the
        batch must hold pointcloud (B, T, N, C) and state (B, T, S). `noise` (B, horizon, A) pins the
        initial sample.
        """
        if not self._sampler.frames:
            check_observation(batch, self.config, step_dims=2)
        return self._sampler.chunk(self.inference_model, batch, noise, generator)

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
        self._sampler.observe(batch[OBS_POINTCLOUD], state)
        actions = self._queues[ACTION]
        if not actions:
            actions.extend(self.predict_action_chunk(batch, noise=noise, generator=generator).transpose(0, 1))
        elif len(actions) < self.config.n_obs_steps:  # this observation is in the next chunk's history
            with torch.inference_mode():  # as the chunk's calls: a compiled program is not compiled again for it
                self._sampler.encode_newest(self.inference_model)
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
    out_key = "model.denoiser.output_proj.bias"
    if out_key in saved and out_key in expected and saved[out_key] != expected[out_key]:
        parts.append(
            f"the checkpoint acts in {saved[out_key][0]} dimensions but the config (from the env or dataset) in "
            f"{expected[out_key][0]}: the action dimension of the data it was trained on differs from this env's; "
            "evaluate on the env the data came from"
        )
    return "; ".join(parts), bool(mismatched)


def _check_loaded_shapes(module: nn.Module, state_dict: dict, prefix: str, *args) -> None:
    """load_state_dict pre-hook of the policy: refuses tensors of other shapes with one error naming them, and notes
    missing or unexpected names for :meth:`PocketDP3Policy.from_pretrained`, which honours ``strict``. The networks'
    own renaming of old names (:meth:`PocketDP3Model.rename_legacy_keys`, their load hook) is applied first, so that
    the names compared are those the networks load."""
    if prefix:
        return
    for name, child in module.named_children():
        if isinstance(child, PocketDP3Model):
            child.rename_legacy_keys(state_dict, f"{name}.")
    saved = {k: tuple(v.shape) for k, v in state_dict.items()}
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    misfit, fatal = _checkpoint_misfit(saved, expected)
    if fatal:
        raise ValueError(f"Checkpoint does not fit this PocketDP3 config: {misfit}")
    module.__dict__["_checkpoint_misfit"] = misfit


def count_parameters(policy: PocketDP3Policy) -> int:
    """Trainable parameters of the network (the EMA copy is not counted)."""
    return sum(p.numel() for p in policy.model.parameters())
