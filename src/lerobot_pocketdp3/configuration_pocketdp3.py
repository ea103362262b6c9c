"""Configuration of PocketDP3, registered with LeRobot as policy type ``pocketdp3``."""

from dataclasses import dataclass, field
from typing import Any, Literal

from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.configs.types import FeatureType, PolicyFeature
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from . import fast_loading
from .precision import resolve_use_amp

OBS_POINTCLOUD = "observation.pointcloud"

# Hidden size of the Diffusion Mixer for each named variant (paper, Tab. "detailed configuration").
VARIANT_HIDDEN_SIZE: dict[str, int] = {"tiny": 64, "base": 128}

DENOISERS = ("mixer", "mlp", "unet")
# The ablation denoisers sized to each variant's parameter budget (paper, Tab. "Ablation on design choices": base
# only; counts with Adroit shapes in lerobot_pocketdp3.network.ablations). Vanilla-MLP: hidden size; Vanilla-UNet:
# widths.
MLP_HIDDEN_SIZE: dict[str, int] = {"tiny": 99, "base": 197}
UNET_DOWN_DIMS: dict[str, tuple[int, ...]] = {"tiny": (16, 32, 64), "base": (32, 64, 128)}

_SCHEDULE_NAMES = ("squaredcos_cap_v2", "linear", "scaled_linear")


@PreTrainedConfig.register_subclass("pocketdp3")
@dataclass
class PocketDP3Config(PreTrainedConfig):
    """Configuration class for PocketDP3Policy.

    Defaults are the paper's Adroit / MetaWorld settings (appendix, "Hyperparameter Settings") and the
    official code's network. Inputs: ``observation.pointcloud`` of shape (N, 3) (or (N, C) with extra
    channels), ``observation.state`` (S,) optional; output: ``action`` (A,).

    Args:
        use_amp: bf16 autocast for training and inference (LeRobot's field). None (the default) chooses it from the
            hardware of `device` when the config is built: on where bf16 is native (CUDA with bf16, a CPU with AMX
            or AVX512-BF16), off elsewhere, where torch emulates bf16 at several times float32's cost
            (`lerobot_pocketdp3.precision`). True or False overrides; True on a CPU without native bf16 logs one
            warning. A checkpoint saves the choice as made (None stays None), so it is made again where it loads.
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
            gradient to). False runs autograd over all points (the official code's way). On a CPU the unique
            winners are found (finding them takes a `nonzero`) and, in float32, backpropagated from the
            activations the search computed (under autocast they are recomputed); on other devices, which that
            would stall with a device-to-host sync, one row per channel is recomputed (fixed shapes, no sync).
        pointnet_winner_search: How the winners-only backward finds the winning points on a CPU. "auto" (default):
            "fused" in float32 without autocast where its C++ operator builds, else "eager" (with one warning when
            the build fails). "fused": one C++ operator (`lerobot_pocketdp3.network.native`: built with the
            machine's C++ compiler at the first training batch, once per machine and torch version, then cached)
            in which torch's threads take whole clouds, each layer's Linear is a matrix product over one cloud, and
            the bias, LayerNorm, ReLU and max reductions are one pass over its rows, in the cache; float32 without
            autocast only. "eager": op by op. "compile": a torch.compile program (Inductor) that fuses the
            LayerNorms and ReLUs with the max reductions, compiled at the first training batch for each chunk
            shape. All find the same winners, hence the same loss and gradients, except between points whose values
            differ by float rounding (docs/benchmarks.md compares their speed). Read only when training on a CPU
            with `pointnet_winners_backward`.
        denoiser: "mixer" (the Diffusion Mixer, PocketDP3 itself), or one of the paper's ablation denoisers at the
            same parameter budget: "mlp" (Vanilla-MLP: channel MLPs with FiLM, no residuals, no temporal mixing)
            or "unet" (Vanilla-UNet: DP3's conditional 1-D U-Net with narrower channels). See
            `lerobot_pocketdp3.network.ablations`.
        hidden_size: Width of the denoiser's tokens ("mixer" and "mlp"). None takes it from `variant` (and, for
            "mlp", from the parameter budget of `variant`). Must stay None with "unet".
        num_blocks: Number of DiM blocks (K in the paper); of FiLM blocks with "mlp"; not read by "unet".
        mlp_ratio: Expansion ratio of the channel and modulation MLPs (the temporal MLP expands the
            horizon by the same ratio); not read by "unet".
        unet_down_dims: Channel widths of the U-Net levels ("unet" only; None takes them from `variant`). Must
            stay None with the other denoisers.
        unet_kernel_size: Convolution kernel size of the U-Net ("unet" only; DP3: 5).
        unet_n_groups: GroupNorm groups of the U-Net ("unet" only; DP3: 8).
        unet_timestep_embed_dim: Timestep embedding size of the U-Net ("unet" only; DP3: 128).
        timestep_embed_dim: Size of the sinusoidal diffusion-timestep embedding.
        num_train_timesteps: Number of diffusion steps of the forward process.
        num_inference_steps: Number of DDIM steps at inference; can be changed on a trained policy.
        inference_backend: "eager" (default) runs inference op by op. "compile" runs the observation-to-actions
            path (encoder, condition, DDIM steps) as torch.compile (Inductor, C++ wrapper) programs: in an episode,
            one that encodes an observation as it arrives and one for the chunk step; each is compiled on its first
            call for each batch shape (seconds per program; a C++ compiler on a CPU, Triton on a GPU), then
            faster per call (docs/benchmarks.md). The same noise gives the same actions to
            float rounding. Can be changed on a trained policy (`--policy.inference_backend=compile`).
        ddim_variant: The DDIM step. "textbook" (default): eta = 0 DDIM, whose noise direction is the noise the
            prediction implies (diffusers from 0.15 on). "legacy": diffusers 0.11.1's step, which DP3 and the
            official PocketDP3 code pin: with prediction_type "sample" it takes the predicted clean sample itself as
            the noise direction (with "epsilon" the two agree), and it clips to [-1, 1]. Can be changed on a
            trained policy.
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
        optimizer_fused: Run AdamW as torch's fused kernel (one kernel over all parameters instead of a loop over the
            parameter tensors): the same update to float rounding (tests/benchmarks/test_speed.py), in less time per
            step (docs/benchmarks.md). lerobot-train's stock AdamW gets it through the parameter group that
            `get_optim_params` returns. False: torch's default.
        cpu_keep_freed_memory: Training on a CPU, keep freed memory in the process for the next step (glibc's mmap
            and trim thresholds raised at the first training batch, `lerobot_pocketdp3.allocator`) instead of
            returning it to the OS and faulting it back in every step: the same numbers in less time per step
            (docs/benchmarks.md); the process keeps its peak resident memory. Process-wide, set once, only where
            glibc is the C library. False leaves malloc as it is.
        scheduler_name: diffusers learning-rate schedule name.
        scheduler_warmup_steps: Learning-rate warm-up steps.
        optimizer_grad_clip_norm: Gradient-norm clipping threshold that lerobot-train applies (0 disables it).
            LeRobot's AdamW preset clips at 10; the official DP3 and PocketDP3 code never clips. Wherever the
            gradient norm stays below the threshold the clip factor min(1, threshold / norm) is 1 and training is
            the official unclipped one; the threshold only caps an outlier batch (the norms of real runs are in
            benchmarks/results/grad_norm_cpu.md). Set 0 to match the official code in that case too.
        check_finite_every_step: Check every training batch for NaN and inf. Off (the default), only the first
            two training batches of a run and every inference call are checked: the check reads a value back
            from the device, which on a GPU stalls the training step until the device catches up.
        depth_key: Depth observation to turn into `observation.pointcloud` by the processor step
            `pocketdp3_depth_to_pointcloud` (e.g. "observation.images.top_depth", as lerobot-record names a
            RealSense's depth). None (default): the data already holds point clouds.
        depth_camera_file: Camera file (intrinsics, depth scale, camera-to-base pose; see
            `lerobot_pocketdp3.camera`). None takes the calibration stored with `depth_key` in the dataset.
        depth_camera: The camera file's content, filled from `depth_camera_file` or the dataset and saved
            with the checkpoint (a rollout needs no camera file).
        depth_box: Workspace crop box in the robot base frame, metres: (x_min, y_min, z_min, x_max, y_max,
            z_max). Required with `depth_key`; it also gives the point cloud's MIN_MAX normalisation.
        depth_n_points: Points per cloud made from depth.
        depth_pixel_stride: Keep every n-th depth pixel in each direction before back-projection.
        depth_max_points_before_fps: At most this many cropped points go to farthest point sampling.
        depth_float_unit: Unit of float depth: "mm" (LeRobot's dataset reader) or "m". Integer depth is raw
            camera units times the camera file's depth scale.
        depth_min_points: Fewest points the box may keep before a depth frame is refused.
        depth_intrinsics_key: Per-frame intrinsics, LeRobot's `observation.intrinsics.<cam>` (3, 3) for
            `depth_key` `observation.images.<cam>_depth`; with `depth_extrinsics_key`, every frame is converted
            with its own calibration and no camera file is needed. Filled from the dataset when it carries both
            and no camera file is given.
        depth_extrinsics_key: Per-frame camera-to-base transform, `observation.extrinsics.<cam>` (4, 4), OpenCV
            camera axes (x right, y down, z forward), metres.
        depth_scale: Metres per raw unit of integer depth with per-frame calibration; None means 1e-3
            (millimetres, as LeRobot records depth; 2.5e-4 for an L515). A camera file carries its own.
        depth_fps_search_height: KD-tree height of the depth step's farthest point sampling search. None (default)
            is fpsample's own tree; 4 searches a lower tree from the same start point, 0 searches with no tree
            (every point checked at every step, in PocketDP3's C++ operator, built on first use; the tree of
            height 7 where it cannot be built, with one warning): faster per frame, the same points except where
            two candidates tie in float32, which each search breaks its own way (so it is an option;
            benchmarks/depth_latency.py).
    """

    use_amp: bool | None = None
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
    pointnet_winner_search: Literal["auto", "eager", "compile", "fused"] = "auto"

    # Denoiser: the Diffusion Mixer, or an ablation baseline.
    denoiser: Literal["mixer", "mlp", "unet"] = "mixer"
    hidden_size: int | None = None
    num_blocks: int = 4
    mlp_ratio: int = 4
    timestep_embed_dim: int = 64
    unet_down_dims: tuple[int, ...] | None = None
    unet_kernel_size: int = 5
    unet_n_groups: int = 8
    unet_timestep_embed_dim: int = 128

    # DDIM noise scheduler.
    num_train_timesteps: int = 100
    num_inference_steps: int = 2
    inference_backend: Literal["eager", "compile"] = "eager"
    ddim_variant: Literal["textbook", "legacy"] = "textbook"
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
    optimizer_grad_clip_norm: float = 10.0
    optimizer_fused: bool = True
    cpu_keep_freed_memory: bool = True

    # Input checks.
    check_finite_every_step: bool = False

    # Depth camera -> point cloud (processor step `pocketdp3_depth_to_pointcloud`), on when depth_key is set.
    depth_key: str | None = None
    depth_camera_file: str | None = None
    depth_camera: dict[str, Any] | None = None
    depth_box: tuple[float, ...] | None = None
    depth_n_points: int = 512
    depth_pixel_stride: int = 4
    depth_max_points_before_fps: int = 2048
    depth_float_unit: str = "mm"
    depth_min_points: int = 32
    depth_intrinsics_key: str | None = None
    depth_extrinsics_key: str | None = None
    depth_scale: float | None = None
    depth_fps_search_height: int | None = None

    def __post_init__(self):
        super().__post_init__()
        self._use_amp_requested = self.use_amp
        self.use_amp = resolve_use_amp(self.use_amp, self.device)
        if self.variant not in VARIANT_HIDDEN_SIZE:
            raise ValueError(f"`variant` must be one of {list(VARIANT_HIDDEN_SIZE)}, got {self.variant=}")
        if self.denoiser not in DENOISERS:
            raise ValueError(f"`denoiser` must be one of {DENOISERS}, got {self.denoiser=}")
        if self.denoiser == "unet":
            if self.hidden_size is not None:
                raise ValueError(
                    f"`hidden_size` is not read by the U-Net denoiser (its widths are `unet_down_dims`), "
                    f"got {self.hidden_size=}"
                )
            self.unet_down_dims = tuple(self.unet_down_dims or UNET_DOWN_DIMS[self.variant])
            self._check_unet()
        else:
            if self.unet_down_dims is not None:
                raise ValueError(
                    f"`unet_down_dims` is read only with `denoiser='unet'`, got {self.denoiser=}, "
                    f"{self.unet_down_dims=}"
                )
            if self.hidden_size is None:
                table = MLP_HIDDEN_SIZE if self.denoiser == "mlp" else VARIANT_HIDDEN_SIZE
                self.hidden_size = table[self.variant]
        self.pointnet_hidden_dims = tuple(self.pointnet_hidden_dims)
        self.state_mlp_dims = tuple(self.state_mlp_dims)
        self.optimizer_betas = tuple(self.optimizer_betas)

        positive = {
            "n_obs_steps": self.n_obs_steps,
            "horizon": self.horizon,
            "n_action_steps": self.n_action_steps,
            "hidden_size": self.hidden_size if self.denoiser != "unet" else 1,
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
        for name, dims in (
            ("pointnet_hidden_dims", self.pointnet_hidden_dims),
            ("state_mlp_dims", self.state_mlp_dims),
        ):
            if len(dims) == 0 or any(int(d) <= 0 for d in dims):
                raise ValueError(f"`{name}` must be a non-empty tuple of positive sizes, got {name}={dims}")
        if self.timestep_embed_dim % 2 != 0:
            raise ValueError(f"`timestep_embed_dim` must be even (sin and cos halves), got {self.timestep_embed_dim=}")
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                "`n_action_steps` must be at most `horizon - n_obs_steps + 1` (actions are taken from the "
                f"current observation step on), got {self.n_action_steps=}, {self.horizon=}, "
                f"{self.n_obs_steps=}"
            )
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError(
                f"`num_inference_steps` must be at most `num_train_timesteps`, got "
                f"{self.num_inference_steps=}, {self.num_train_timesteps=}"
            )
        if self.pointnet_winner_search not in ("auto", "eager", "compile", "fused"):
            raise ValueError(
                "`pointnet_winner_search` must be 'auto', 'eager', 'compile' or 'fused', got "
                f"{self.pointnet_winner_search=}"
            )
        if self.inference_backend not in ("eager", "compile"):
            raise ValueError(f"`inference_backend` must be 'eager' or 'compile', got {self.inference_backend=}")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"`prediction_type` must be 'sample' or 'epsilon', got {self.prediction_type=}")
        if self.ddim_variant not in ("textbook", "legacy"):
            raise ValueError(f"`ddim_variant` must be 'textbook' or 'legacy', got {self.ddim_variant=}")
        if self.ddim_variant == "legacy" and self.clip_sample and self.clip_sample_range != 1.0:
            raise ValueError(
                f"the legacy DDIM step (diffusers 0.11.1) clips to [-1, 1] only, got {self.clip_sample_range=}"
            )
        if self.beta_schedule not in _SCHEDULE_NAMES:
            raise ValueError(f"`beta_schedule` must be one of {_SCHEDULE_NAMES}, got {self.beta_schedule=}")
        if not 0.0 <= self.ema_max_decay < 1.0 or self.ema_power <= 0:
            raise ValueError(
                f"EMA needs 0 <= ema_max_decay < 1 and ema_power > 0, got {self.ema_max_decay=}, {self.ema_power=}"
            )
        if not self.optimizer_grad_clip_norm >= 0:  # also refuses NaN
            raise ValueError(
                f"`optimizer_grad_clip_norm` must be >= 0 (0 disables clipping), got {self.optimizer_grad_clip_norm=}"
            )
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = max(self.horizon - self.n_action_steps - self.n_obs_steps + 1, 0)
        self._check_depth_fields()

    # ---- the depth step ------------------------------------------------------------------------------

    def depth_settings_values(self) -> dict[str, Any]:
        """The depth step's settings from the `depth_<name>` fields, under the step's names
        (:data:`lerobot_pocketdp3.depth.SAVED_SETTINGS`; the camera and the depth scale travel on their own)."""
        from .depth import SAVED_SETTINGS

        return {name: getattr(self, f"depth_{name}") for name in SAVED_SETTINGS}

    def _check_depth_fields(self) -> None:
        if self.depth_key is None:
            return
        from .camera import CameraCalibration
        from .depth import PointCloudSettings

        if self.depth_box is not None:  # None: taken from a converted dataset, else refused by validate_features
            self.depth_box = tuple(float(v) for v in self.depth_box)
        try:
            PointCloudSettings.from_values(self.depth_settings_values(), depth_scale=self.depth_scale)
        except ValueError as err:  # the settings name the step's fields: name the config's, depth_<name>
            name, _, rest = str(err).partition(" ")
            name = name if name.startswith("depth_") else f"depth_{name}"
            raise ValueError(f"`{name}` {rest}" if hasattr(self, name) else str(err)) from err
        if self.depth_camera is None and self.depth_camera_file:
            self.depth_camera = CameraCalibration.load(self.depth_camera_file).to_dict()
        if self.depth_camera is not None:
            CameraCalibration.from_dict(self.depth_camera, source="--policy.depth_camera").pose()
        self._check_frame_calibration_fields()

    @property
    def depth_per_frame(self) -> bool:
        """Whether depth frames carry their own calibration (`depth_intrinsics_key` / `depth_extrinsics_key`)."""
        return bool(self.depth_intrinsics_key or self.depth_extrinsics_key)

    def _check_frame_calibration_fields(self) -> None:
        if self.depth_per_frame:
            if not (self.depth_intrinsics_key and self.depth_extrinsics_key):
                raise ValueError(
                    f"per-frame calibration needs both keys, got {self.depth_intrinsics_key=}, "
                    f"{self.depth_extrinsics_key=}"
                )
            if self.depth_camera is not None:
                raise ValueError(
                    f"give a camera file or per-frame calibration keys, not both; got "
                    f"{self.depth_camera_file=} and {self.depth_intrinsics_key=}"
                )
        if self.depth_scale is not None and self.depth_camera is not None:
            raise ValueError(
                f"`depth_scale` is for per-frame calibration; the camera file has its own, got {self.depth_scale=}"
            )

    def set_dataset_feature_metadata(self, features: dict[str, dict]) -> None:
        """Called by LeRobot's make_policy with the dataset's features: takes the depth camera's calibration."""
        if self.depth_key is None:
            return
        from .camera import CameraCalibration, read_dataset_calibration
        from .depth import BAKED_SETTINGS

        if self.depth_key in features:  # depth frames: the step converts them while training
            if self.depth_camera is None:
                self._take_frame_calibration(features)
            if self.depth_camera is None and not self.depth_per_frame:
                calib = read_dataset_calibration(features, self.depth_key)
                if calib is not None:
                    calib.pose()  # a calibration without an extrinsic pose cannot make points in the base frame
                    self.depth_camera = calib.to_dict()
            return
        # Points baked by `lerobot-pocketdp3-convert`: take the settings they were made with, so that the
        # saved depth step converts live depth the same way, and keep the depth key as the policy's input.
        source = ((features.get(OBS_POINTCLOUD) or {}).get("info") or {}).get("pocketdp3_depth_source")
        if source is None or source.get("depth_key") != self.depth_key:
            raise ValueError(
                f"`depth_key={self.depth_key!r}` is not a feature of the dataset, and its point clouds (if any) "
                f"were not converted from it; the dataset's features are {sorted(features)}"
            )
        baked = {name: source[name] for name in BAKED_SETTINGS}
        baked["box"] = tuple(float(v) for v in baked["box"])
        if self.depth_box is not None and tuple(self.depth_box) != baked["box"]:
            raise ValueError(
                f"the dataset's points were made with depth_box={list(baked['box'])}, not "
                f"{list(self.depth_box)}: drop --policy.depth_box or convert again"
            )
        for name, value in baked.items():
            setattr(self, f"depth_{name}", value)
        if "camera" not in source:  # made with per-frame calibration: the live depth step uses it too
            self.depth_intrinsics_key, self.depth_extrinsics_key = source["intrinsics_key"], source["extrinsics_key"]
            self.depth_scale = source.get("depth_scale")
            self._check_frame_calibration_fields()
        elif self.depth_camera is None:
            self.depth_camera = CameraCalibration.from_dict(source["camera"]).to_dict()
        h, w, c = source["depth_shape"]
        inputs = dict(self.input_features or {})
        inputs[self.depth_key] = PolicyFeature(type=FeatureType.VISUAL, shape=(c, h, w))
        self.input_features = inputs

    def _take_frame_calibration(self, features: dict[str, dict]) -> None:
        """Per-frame calibration keys for `depth_key` from the dataset's features (LeRobot's convention), checked."""
        from .camera import dataset_frame_calibration_keys

        explicit = (self.depth_intrinsics_key, self.depth_extrinsics_key) if self.depth_per_frame else None
        keys = dataset_frame_calibration_keys(features, self.depth_key, explicit)
        if keys is not None:
            self.depth_intrinsics_key, self.depth_extrinsics_key = keys
            self._check_frame_calibration_fields()

    def _add_depth_pointcloud_feature(self) -> None:
        """With a depth step, the policy reads the point cloud it makes: (depth_n_points, 3), typed STATE."""
        if self.depth_box is None:
            raise ValueError(
                f"`depth_key={self.depth_key!r}` needs a workspace crop box in the robot base frame: "
                "--policy.depth_box='[x_min, y_min, z_min, x_max, y_max, z_max]' (metres)"
            )
        if self.depth_camera is None and not self.depth_per_frame:
            raise ValueError(
                f"`depth_key={self.depth_key!r}` needs the depth camera's calibration: pass "
                "--policy.depth_camera_file=camera.json (the `camera_file` the intelrealsense_calibrated camera "
                "writes), write it into the dataset with `python -m lerobot_pocketdp3.calibrate`, or record "
                "per-frame observation.intrinsics.<cam> and observation.extrinsics.<cam> with the depth"
            )
        inputs = dict(self.input_features or {})
        if self.depth_key not in inputs:
            raise ValueError(f"`depth_key={self.depth_key!r}` is not an input feature; the inputs are {sorted(inputs)}")
        inputs[OBS_POINTCLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(self.depth_n_points, 3))
        self.input_features = inputs

    def _check_unet(self) -> None:
        dims = self.unet_down_dims
        if len(dims) < 1 or any(int(d) <= 0 or int(d) % self.unet_n_groups for d in dims):
            raise ValueError(
                f"`unet_down_dims` must be positive widths divisible by `unet_n_groups`="
                f"{self.unet_n_groups}, got {self.unet_down_dims=}"
            )
        factor = 2 ** (len(dims) - 1)
        if self.horizon % factor:
            raise ValueError(
                f"the U-Net halves the horizon {len(dims) - 1} time(s): `horizon` must be divisible by "
                f"{factor}, got {self.horizon=}"
            )
        if self.unet_kernel_size % 2 == 0 or self.unet_timestep_embed_dim % 2:
            raise ValueError(
                f"`unet_kernel_size` must be odd and `unet_timestep_embed_dim` even, got "
                f"{self.unet_kernel_size=}, {self.unet_timestep_embed_dim=}"
            )

    def _save_pretrained(self, save_directory) -> None:
        """Saves `use_amp` as it was asked for: an automatic choice (None) is made again where the checkpoint loads."""
        if self._use_amp_requested is not None:
            return super()._save_pretrained(save_directory)
        resolved, self.use_amp = self.use_amp, None
        try:
            super()._save_pretrained(save_directory)
        finally:
            self.use_amp = resolved

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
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
        if self.depth_key is not None:
            self._add_depth_pointcloud_feature()
        pc = self.pointcloud_feature
        if pc is None:
            raise ValueError(
                f"PocketDP3 needs a point-cloud input feature `{OBS_POINTCLOUD}` of shape (N, 3), got input "
                f"features {sorted(self.input_features or {})}; record a dataset with point clouds "
                "(lerobot-pocketdp3-collect for MetaWorld) or add them to yours from depth images with "
                "lerobot_pocketdp3.pointcloud (depth_to_world_points, crop_to_box, sample_fixed_size), stored as "
                f"a float32 (N, 3) feature `{OBS_POINTCLOUD}`"
            )
        if len(pc.shape) != 2 or pc.shape[-1] < 3:
            raise ValueError(
                f"`{OBS_POINTCLOUD}` must have shape (N, C) with C >= 3 (xyz first), got {tuple(pc.shape)}"
            )
        if self.use_pc_color and pc.shape[-1] == 3:
            raise ValueError(
                f"`use_pc_color=True` needs extra channels after xyz in `{OBS_POINTCLOUD}`, got shape {tuple(pc.shape)}"
            )
        if pc.type is not FeatureType.STATE:
            raise ValueError(f"`{OBS_POINTCLOUD}` must be typed STATE so that it is normalised per axis, got {pc.type}")
        if self.action_feature is None:
            raise ValueError(
                f"PocketDP3 needs an `{ACTION}` output feature, got output features "
                f"{sorted(self.output_features or {})}"
            )
        if len(self.action_feature.shape) != 1:
            raise ValueError(f"`{ACTION}` must be a vector (A,), got shape {tuple(self.action_feature.shape)}")
        state = (self.input_features or {}).get(OBS_STATE)
        if state is not None and len(state.shape) != 1:
            raise ValueError(f"`{OBS_STATE}` must be a vector (S,), got shape {tuple(state.shape)}")

    @property
    def observation_delta_indices(self) -> list:
        """The observation window of a training sample. LeRobot reads it to build a training dataset
        (``lerobot-train``'s dataset factory, right before the dataset), which is where PocketDP3's numeric reader is
        switched on for the process (:mod:`lerobot_pocketdp3.fast_loading`)."""
        fast_loading.enable()
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None
