"""Configuration of PocketDP3, registered with LeRobot as policy type ``pocketdp3``."""

from dataclasses import dataclass, field
from typing import Literal

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

OBS_POINTCLOUD = "observation.pointcloud"

# Hidden size of the Diffusion Mixer for each named variant (paper, Tab. "detailed configuration").
VARIANT_HIDDEN_SIZE: dict[str, int] = {"tiny": 64, "base": 128}

_SCHEDULE_NAMES = ("squaredcos_cap_v2", "linear", "scaled_linear")


@PreTrainedConfig.register_subclass("pocketdp3")
@dataclass
class PocketDP3Config(PreTrainedConfig):
    """Configuration class for PocketDP3Policy.

    Defaults are the paper's Adroit / MetaWorld settings (appendix, "Hyperparameter Settings") and the
    official code's network. Inputs: ``observation.pointcloud`` of shape (N, 3) (or (N, C) with extra
    channels), ``observation.state`` (S,) optional; output: ``action`` (A,).

    Args:
        variant: "tiny" (hidden size 64, 0.52M parameters with MetaWorld shapes) or "base" (hidden size
            128, 1.73M). Sets `hidden_size` unless that is given explicitly.
        n_obs_steps: Number of observation steps the policy is conditioned on (current one and the ones
            before it).
        horizon: Length of the predicted action chunk, counted from the first observation step.
        n_action_steps: Number of actions of a chunk that are executed before sampling again. Must be at
            most `horizon - n_obs_steps + 1`.
        normalization_mapping: Normalisation per feature type. The point cloud is stored as a STATE
            feature, so MIN_MAX scales each xyz axis to [-1, 1], as DP3 does.
        drop_n_last_frames: Frames dropped from the end of each episode when sampling training windows.
            None derives `horizon - n_action_steps - n_obs_steps + 1` (DP3's padding rule).
        use_pc_color: Feed the point cloud's channels after xyz (e.g. RGB) to the encoder. Off by default:
            the paper uses xyz only, and extra channels are then ignored.
        pointnet_hidden_dims: Widths of the per-point MLP of the point-cloud encoder.
        encoder_output_dim: Output size of the point-cloud encoder after max-pooling and projection.
        state_mlp_dims: Widths of the state MLP; the last one is its output size.
        pointnet_winners_backward: Training speed-up of the point-cloud encoder, the same loss and gradients
            to float rounding: the per-point MLP runs over all points without autograd, then with autograd
            over only the points that win some channel of the max-pool (the only ones max-pooling sends
            gradient to). False runs autograd over all points (the official code's way).
        hidden_size: Width of the Diffusion Mixer tokens. None takes it from `variant`.
        num_blocks: Number of DiM blocks (K in the paper).
        mlp_ratio: Expansion ratio of the channel and modulation MLPs (the temporal MLP expands the
            horizon by the same ratio).
        timestep_embed_dim: Size of the sinusoidal diffusion-timestep embedding.
        num_train_timesteps: Number of diffusion steps of the forward process.
        num_inference_steps: Number of DDIM steps at inference; can be changed on a trained policy.
        beta_schedule: diffusers beta schedule name.
        beta_start: First beta; read by the "linear" and "scaled_linear" schedules only.
        beta_end: Last beta; read by the "linear" and "scaled_linear" schedules only.
        prediction_type: "sample" (predict the clean action chunk, as the paper) or "epsilon".
        clip_sample: Clip the predicted clean sample to [-clip_sample_range, clip_sample_range].
        clip_sample_range: Range of the clipping above.
        set_alpha_to_one: DDIM's choice for the final step's previous alpha-bar.
        steps_offset: Offset added to the DDIM inference timesteps.
        mask_loss_for_padding: Leave padded actions (``action_is_pad``) out of the loss.
        use_ema: Keep an exponential moving average of the weights, updated after each optimizer step,
            saved with the checkpoint and used for inference.
        ema_power: Power of the EMA warm-up, decay = 1 - (1 + step) ** -power.
        ema_max_decay: Upper bound of the EMA decay.
        optimizer_lr: AdamW learning rate.
        optimizer_betas: AdamW betas.
        optimizer_eps: AdamW epsilon.
        optimizer_weight_decay: AdamW weight decay (1e-8 on Adroit and MetaWorld, 1e-6 on RoboTwin).
        scheduler_name: diffusers learning-rate schedule name.
        scheduler_warmup_steps: Learning-rate warm-up steps.
    """

    variant: Literal["tiny", "base"] = "tiny"

    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8

    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    drop_n_last_frames: int | None = None

    # Observation encoder (DP3's).
    use_pc_color: bool = False
    pointnet_hidden_dims: tuple[int, ...] = (64, 128, 256)
    encoder_output_dim: int = 64
    state_mlp_dims: tuple[int, ...] = (64, 64)
    pointnet_winners_backward: bool = True

    # Diffusion Mixer.
    hidden_size: int | None = None
    num_blocks: int = 4
    mlp_ratio: int = 4
    timestep_embed_dim: int = 64

    # DDIM noise scheduler.
    num_train_timesteps: int = 100
    num_inference_steps: int = 2
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: Literal["sample", "epsilon"] = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0
    set_alpha_to_one: bool = True
    steps_offset: int = 0

    # Loss.
    mask_loss_for_padding: bool = True

    # EMA of the weights.
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999

    # Optimizer and learning-rate schedule presets.
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-8
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500

    def __post_init__(self):
        super().__post_init__()
        if self.variant not in VARIANT_HIDDEN_SIZE:
            raise ValueError(f"`variant` must be one of {list(VARIANT_HIDDEN_SIZE)}, got {self.variant=}")
        if self.hidden_size is None:
            self.hidden_size = VARIANT_HIDDEN_SIZE[self.variant]
        self.pointnet_hidden_dims = tuple(self.pointnet_hidden_dims)
        self.state_mlp_dims = tuple(self.state_mlp_dims)
        self.optimizer_betas = tuple(self.optimizer_betas)

        positive = {
            "n_obs_steps": self.n_obs_steps,
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "hidden_size": self.hidden_size,
            "num_blocks": self.num_blocks,
            "mlp_ratio": self.mlp_ratio,
            "timestep_embed_dim": self.timestep_embed_dim,
            "encoder_output_dim": self.encoder_output_dim,
            "num_train_timesteps": self.num_train_timesteps,
            "num_inference_steps": self.num_inference_steps,
        }
        for name, value in positive.items():
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"`{name}` must be a positive integer, got {name}={value!r}")
        for name, dims in (("pointnet_hidden_dims", self.pointnet_hidden_dims),
                           ("state_mlp_dims", self.state_mlp_dims)):
            if len(dims) == 0 or any(int(d) <= 0 for d in dims):
                raise ValueError(f"`{name}` must be a non-empty tuple of positive sizes, got {name}={dims}")
        if self.timestep_embed_dim % 2 != 0:
            raise ValueError(f"`timestep_embed_dim` must be even (sin and cos halves), got "
                             f"{self.timestep_embed_dim=}")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "`n_action_steps` must be at most `horizon - n_obs_steps + 1` (actions are taken from the "
                f"current observation step on), got {self.n_action_steps=}, {self.horizon=}, "
                f"{self.n_obs_steps=}"
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(f"`num_inference_steps` must be at most `num_train_timesteps`, got "
                             f"{self.num_inference_steps=}, {self.num_train_timesteps=}")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"`prediction_type` must be 'sample' or 'epsilon', got {self.prediction_type=}")
        if self.beta_schedule not in _SCHEDULE_NAMES:
            raise ValueError(f"`beta_schedule` must be one of {_SCHEDULE_NAMES}, got {self.beta_schedule=}")
        if not 0.0 <= self.ema_max_decay < 1.0 or self.ema_power <= 0:
            raise ValueError(f"EMA needs 0 <= ema_max_decay < 1 and ema_power > 0, got "
                             f"{self.ema_max_decay=}, {self.ema_power=}")
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = max(self.horizon - self.n_action_steps - self.n_obs_steps + 1, 0)

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    @property
    def pointcloud_feature(self):
        return self.input_features.get(OBS_POINTCLOUD) if self.input_features else None

    @property
    def point_channels(self) -> int:
        """Channels the encoder reads per point: 3 (xyz), or all of them with `use_pc_color`."""
        return self.pointcloud_feature.shape[-1] if self.use_pc_color else 3

    def validate_features(self) -> None:
        pc = self.pointcloud_feature
        if pc is None:
            raise ValueError(
                f"PocketDP3 needs a point-cloud input feature `{OBS_POINTCLOUD}` of shape (N, 3), got input "
                f"features {sorted(self.input_features or {})}"
            )
        if len(pc.shape) != 2 or pc.shape[-1] < 3:
            raise ValueError(f"`{OBS_POINTCLOUD}` must have shape (N, C) with C >= 3 (xyz first), got "
                             f"{tuple(pc.shape)}")
        if self.use_pc_color and pc.shape[-1] == 3:
            raise ValueError(f"`use_pc_color=True` needs extra channels after xyz in `{OBS_POINTCLOUD}`, "
                             f"got shape {tuple(pc.shape)}")
        if pc.type is not FeatureType.STATE:
            raise ValueError(f"`{OBS_POINTCLOUD}` must be typed STATE so that it is normalised per axis, "
                             f"got {pc.type}")
        if self.action_feature is None:
            raise ValueError(f"PocketDP3 needs an `{ACTION}` output feature, got output features "
                             f"{sorted(self.output_features or {})}")
        if len(self.action_feature.shape) != 1:
            raise ValueError(f"`{ACTION}` must be a vector (A,), got shape {tuple(self.action_feature.shape)}")
        state = (self.input_features or {}).get(OBS_STATE)
        if state is not None and len(state.shape) != 1:
            raise ValueError(f"`{OBS_STATE}` must be a vector (S,), got shape {tuple(state.shape)}")

    @property
    def observation_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
