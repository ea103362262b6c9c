"""Action chunks at inference: the running episode's observation history, the initial noise, and the model calls,
eager or compiled (``inference_backend``)."""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from lerobot.utils.constants import OBS_STATE
from torch import Tensor

from ..configuration_pocketdp3 import OBS_POINTCLOUD, PocketDP3Config
from .compiled import call_compiled, compile_static
from .mixer import DiffusionMixer
from .model import PocketDP3Model
from .sampler import ddim_steps, initial_noise


class Frame:
    """One observation step of the running episode's history: pointcloud (B, N, C), state (B, S) or None, and
    once computed its feature (B, D), the step's part of the condition."""

    __slots__ = ("pointcloud", "state", "feature")

    def __init__(self, pointcloud: Tensor, state: Tensor | None):
        self.pointcloud, self.state = pointcloud, state
        self.feature: Tensor | None = None


class ChunkSampler:
    """Samples action chunks from observations, for one policy.

    Observations come either as a batch of T steps (:meth:`chunk` with an empty history) or one step at a time
    (:meth:`observe`, which keeps the last T, the first repeated at the start of an episode). A step kept in the
    history is encoded once, as it arrives (:meth:`encode_newest`) or at the next chunk, and its feature is reused by
    every chunk it conditions, so a chunk step encodes only its own point cloud.

    Every model call goes through :meth:`call`: the model's method itself (``inference_backend="eager"``) or that
    method compiled (``"compile"``). The initial noise is drawn in float32 (:func:`~.sampler.initial_noise`) for
    both, so the same noise or generator gives the same actions to float rounding.
    """

    def __init__(self, config: PocketDP3Config, scheduler: DDIMScheduler):
        self.config = config
        self.scheduler = scheduler
        self.frames: deque[Frame] = deque(maxlen=config.n_obs_steps)
        # inference_backend="compile": per (model, method name), the method compiled
        self._compiled: dict[tuple[int, str], Callable] = {}

    def reset(self) -> None:
        """Forgets the episode's observations."""
        self.frames = deque(maxlen=self.config.n_obs_steps)

    def observe(self, pointcloud: Tensor, state: Tensor | None) -> None:
        """Adds one observation step, pointcloud (B, N, C), state (B, S), to the history (the episode's first fills
        it)."""
        frame = Frame(pointcloud, state)
        if not self.frames:
            self.frames.extend([frame] * self.config.n_obs_steps)
        else:
            self.frames.append(frame)

    def encode_newest(self, model: PocketDP3Model) -> None:
        """Encodes the newest observation now, for the chunks whose history it is part of."""
        self._encode(model, [self.frames[-1]])

    def chunk(
        self,
        model: PocketDP3Model,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """The `n_action_steps` normalised actions (B, n_action_steps, A) from the current step on, float32.

        Conditioned on the history if :meth:`observe` filled it, otherwise on the batch's pointcloud (B, T, N, C)
        and state (B, T, S). `noise` (B, horizon, A) pins the initial sample, else it is drawn from `generator`.
        """
        steps = ddim_steps(self.scheduler, self.config.num_inference_steps, self.config.ddim_variant)
        if not self.frames:
            pointcloud = batch[OBS_POINTCLOUD]
            x = self._initial_noise(pointcloud, noise, generator)
            native = self.native_mixer(model, x)
            actions = self.call(model, "act", pointcloud, batch.get(OBS_STATE), x, steps, native)
        else:
            frames = list(self.frames)
            newest, earlier = frames[-1], frames[:-1]
            # At an episode's first chunk the earlier frames are the newest one repeated, so it is encoded here and
            # its feature reused: the chunk is denoised from the features alone (a program of its own, compiled).
            self._encode(model, earlier)
            x = self._initial_noise(newest.pointcloud, noise, generator)
            native = self.native_mixer(model, x)
            if newest.feature is not None:
                if earlier and self.config.inference_backend == "compile":
                    self._compile_chunk_step(model, earlier, newest, x, steps, native)
                cond = torch.cat([f.feature for f in frames], dim=-1)  # (B, T * D)
                actions = self.call(model, "denoise_from", cond, x, steps, native)
            elif earlier:
                history = torch.cat([f.feature for f in earlier], dim=-1)  # (B, (T-1) * D)
                actions, newest.feature = self.call(
                    model, "act_with_history", history, newest.pointcloud, newest.state, x, steps, native
                )
            else:  # n_obs_steps == 1
                state = newest.state.unsqueeze(1) if newest.state is not None else None
                actions = self.call(model, "act", newest.pointcloud.unsqueeze(1), state, x, steps, native)
        start = self.config.n_obs_steps - 1
        # float32 out even under autocast (lerobot-eval with use_amp): envs take numpy float actions.
        return actions[:, start : start + self.config.n_action_steps].float()

    def _compile_chunk_step(
        self, model: PocketDP3Model, earlier: list[Frame], newest: Frame, x: Tensor, steps, native: bool
    ) -> None:
        """Compiled: the chunk step's program (`act_with_history`) compiled at the episode's first chunk, with that
        chunk's inputs and its result unused, so that no later chunk waits on a compilation (seconds to a minute);
        once per model."""
        if (id(model), "act_with_history") not in self._compiled:
            history = torch.cat([f.feature for f in earlier], dim=-1)  # (B, (T-1) * D)
            self.call(model, "act_with_history", history, newest.pointcloud, newest.state, x, steps, native)

    def native_mixer(self, model: PocketDP3Model, x: Tensor) -> bool:
        """Whether the chunk's Diffusion Mixer modulations and steps run as PocketDP3's C++ operators
        (``mixer_modulations``, ``mixer_step``): with the compiled backend, on a CPU, in float32 (the weights and the
        sample, no autocast), where the operators build (else one warning, and they are Inductor code). Each is one
        call instead of a dozen or more matrix products and kernels, each short at batch 1; the ablation denoisers
        have none."""
        if self.config.inference_backend != "compile" or x.device.type != "cpu":
            return False
        if not isinstance(model.denoiser, DiffusionMixer) or torch.is_autocast_enabled("cpu"):
            return False
        if model.denoiser.input_proj.weight.dtype != torch.float32:
            return False
        from . import native

        return native.diffusion_mixer_available()

    def _encode(self, model: PocketDP3Model, frames: list[Frame]) -> None:
        """Computes the features of the frames that have none yet (a frame repeated in the history, once)."""
        for frame in frames:
            if frame.feature is None:
                frame.feature = self.call(model, "encode_frame", frame.pointcloud, frame.state)

    def _initial_noise(self, pointcloud: Tensor, noise: Tensor | None, generator: torch.Generator | None) -> Tensor:
        shape = (pointcloud.shape[0], self.config.horizon, self.config.action_feature.shape[0])
        return initial_noise(shape, pointcloud.device, noise, generator)

    def call(self, model: PocketDP3Model, name: str, *args):
        """`model.<name>(*args)` (`act`, `act_with_history`, `encode_frame`, `denoise_from`), eager or compiled.
        `native_mixer`, the last argument of all but `encode_frame`, is :meth:`native_mixer`'s answer.

        Compiled: through torch.compile (Inductor), compiled on its first call for each input shape, dtype and
        device, then one fused program per call; the same inputs give the eager values to float rounding
        (tests/network/test_inference.py). Inductor's C++ wrapper (``cpp_wrapper``) launches the program's kernels and
        matrix calls from C++ instead of a generated Python function, which costs less per call at the same compile
        time. The weights are inputs of the program, not constants, so an optimizer step or `load_state_dict` is
        seen by the next call (Inductor's weight freezing, which would make them constants, is not used).
        """
        if self.config.inference_backend != "compile":
            return getattr(model, name)(*args)
        compiled = self._compiled.get((id(model), name))
        if compiled is None:
            compiled = self._compiled[(id(model), name)] = compile_static(getattr(model, name), cpp_wrapper=True)
        return call_compiled(compiled, "inference_backend", *args)
