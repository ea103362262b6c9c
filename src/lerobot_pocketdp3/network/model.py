"""The trainable network of PocketDP3: observation encoder + denoiser, its diffusion loss and its DDIM loop."""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor, nn

from ..configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from .ablations import ConditionalUNet1D, VanillaMLPDenoiser
from .encoder import ObservationEncoder
from .mixer import DiffusionMixer
from .sampler import DDIMStep, ddim_steps, initial_noise, training_noise

ACTION_IS_PAD = "action_is_pad"

LEGACY_DENOISER_NAME = "mixer"
"""The name the denoiser had in the state dict of checkpoints saved before it was `denoiser` (whatever denoiser it
was); :meth:`PocketDP3Model.rename_legacy_keys` maps it on load."""


def make_denoiser(config: PocketDP3Config, action_dim: int, cond_dim: int) -> nn.Module:
    """The denoiser `config.denoiser` names: (B, H, A), (B,), (B, G) -> (B, H, A)."""
    if config.denoiser == "mixer":
        return DiffusionMixer(config, action_dim, cond_dim)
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


class PocketDP3Model(nn.Module):
    """The trainable network: an ObservationEncoder (`obs_encoder`) and the denoiser `config.denoiser` names
    (`denoiser`: a DiffusionMixer by default).

    Loading a state dict saved under the denoiser's former name (`mixer.*`) renames it (a load_state_dict pre-hook).
    """

    def __init__(self, config: PocketDP3Config):
        super().__init__()
        self.config = config
        self.obs_encoder = ObservationEncoder(config)
        self.denoiser = make_denoiser(config, config.action_feature.shape[0], self.obs_encoder.output_dim)
        self.register_load_state_dict_pre_hook(_rename_legacy_keys)

    @staticmethod
    def rename_legacy_keys(state_dict: dict[str, Tensor], prefix: str = "") -> None:
        """Renames, in place, the keys `{prefix}mixer.*` of a state dict saved before the denoiser was named
        `denoiser` to `{prefix}denoiser.*`. A state dict holding both names of one tensor is refused."""
        old, new = f"{prefix}{LEGACY_DENOISER_NAME}.", f"{prefix}denoiser."
        for key in [k for k in state_dict if k.startswith(old)]:
            renamed = new + key[len(old) :]
            if renamed in state_dict:
                raise ValueError(
                    f"The state dict holds both {key!r} and {renamed!r}: the same tensor under its old and new name; "
                    "keep one of them"
                )
            state_dict[renamed] = state_dict.pop(key)

    def encode(self, batch: dict[str, Tensor]) -> Tensor:
        """pointcloud (B, T, N, C), state (B, T, S) -> condition (B, G)."""
        return self.obs_encoder(batch[OBS_POINTCLOUD], batch.get(OBS_STATE))

    def compute_loss(
        self, batch: dict[str, Tensor], scheduler: DDIMScheduler, generator: torch.Generator | None = None
    ) -> Tensor:
        """Diffusion loss on a training batch with `action` (B, H, A); masked by `action_is_pad` (B, H)."""
        actions = batch[ACTION]
        cond = self.encode(batch)
        noise, timesteps = training_noise(actions, scheduler.config.num_train_timesteps, generator)
        noisy = scheduler.add_noise(actions, noise, timesteps)
        pred = self.denoiser(noisy, timesteps, cond)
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
        (B, H, A), from `noise` (B, H, A) or noise drawn from `generator` (:func:`~.sampler.initial_noise`)."""
        shape = (cond.shape[0], self.config.horizon, self.config.action_feature.shape[0])
        x = initial_noise(shape, cond.device, noise, generator)
        return self.denoise_from(cond, x, ddim_steps(scheduler, num_inference_steps, ddim_variant))

    def denoise_from(self, cond: Tensor, x: Tensor, steps: list[DDIMStep], native_mixer: bool = False) -> Tensor:
        """The DDIM loop from the initial sample: condition (B, G), noise (B, H, A) -> actions (B, H, A), in the
        condition's dtype. `native_mixer`: the Diffusion Mixer's modulations and steps are its C++
        operators (:meth:`~.mixer.DiffusionMixer.modulations`, :meth:`~.mixer.DiffusionMixer.denoise`)."""
        x = x.to(cond.dtype)
        if not isinstance(self.denoiser, DiffusionMixer):  # the ablation denoisers: one plain call per step
            for step in steps:
                x = step(self.denoiser(x, torch.full((x.shape[0],), step.timestep, device=cond.device), cond), x)
            return x
        timesteps = tuple(step.timestep for step in steps)
        modulations = self.denoiser.modulations(timesteps, cond, native=native_mixer)  # (K, S, B, 3D)
        for i, step in enumerate(steps):
            pred = self.denoiser.denoise(x, modulations[:, i], native=native_mixer)
            x = step(pred, x)
        return x

    def act(
        self, pointcloud: Tensor, state: Tensor | None, noise: Tensor, steps: list[DDIMStep], native_mixer: bool = False
    ) -> Tensor:
        """Observation to actions in one function: pointcloud (B, T, N, C), state (B, T, S), noise (B, H, A) ->
        normalised actions (B, H, A)."""
        return self.denoise_from(self.obs_encoder(pointcloud, state), noise, steps, native_mixer)

    def encode_frame(self, pointcloud: Tensor, state: Tensor | None) -> Tensor:
        """One observation step's part of the condition: pointcloud (B, N, C), state (B, S) -> (B, D)."""
        return self.obs_encoder.encode_steps(pointcloud, state)

    def act_with_history(
        self,
        history: Tensor,
        pointcloud: Tensor,
        state: Tensor | None,
        noise: Tensor,
        steps: list[DDIMStep],
        native_mixer: bool = False,
    ) -> tuple[Tensor, Tensor]:
        """The chunk step of a running episode, whose earlier steps were encoded as they arrived: their features
        history (B, (T-1) * D), the newest step pointcloud (B, N, C), state (B, S), noise (B, H, A) -> normalised
        actions (B, H, A) and the newest step's feature (B, D), for the next chunks. The same condition as `act` on
        the T steps: steps are encoded independently."""
        feature = self.encode_frame(pointcloud, state)  # (B, D)
        return self.denoise_from(torch.cat([history, feature], dim=-1), noise, steps, native_mixer), feature


def _rename_legacy_keys(module: PocketDP3Model, state_dict: dict, prefix: str, *args) -> None:
    """load_state_dict pre-hook of :class:`PocketDP3Model`: :meth:`PocketDP3Model.rename_legacy_keys`."""
    module.rename_legacy_keys(state_dict, prefix)
