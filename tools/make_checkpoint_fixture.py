"""Writes the checkpoint-compatibility fixture of tests/test_checkpoint_compat.py.

For each denoiser (the Diffusion Mixer, the Vanilla-MLP and the Vanilla-UNet ablations) a deliberately small
PocketDP3 policy is trained for two optimizer steps (so that its EMA weights differ from the trained ones), saved
with the policy's own ``save_pretrained`` to ``tests/fixtures/checkpoints/<denoiser>/``, and run on a fixed
observation batch with fixed initial noise. ``inputs_outputs.npz`` beside the checkpoint holds:

* ``pointcloud`` (B, T, N, C), ``state`` (B, T, S): the observation batch of ``predict_action_chunk``;
* ``noise`` (B, horizon, A): the initial sample of every chunk;
* ``chunk`` (B, n_action_steps, A): ``predict_action_chunk(batch, noise=noise)``;
* ``episode_pointcloud`` (E, B, N, C), ``episode_state`` (E, B, S): E single-step observations of one episode;
* ``episode_actions`` (E, B, A): ``select_action`` on them in turn (``noise`` for every chunk it samples).

The fixture is what today's code saves and computes; re-running this script after a change of the network
would overwrite it with the changed code's outputs, so it is run only to make a fixture for a new format.

Usage: ``python tools/make_checkpoint_fixture.py [--out tests/fixtures/checkpoints]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

N_POINTS, STATE_DIM, ACTION_DIM = 32, 5, 3
BATCH, EPISODE_STEPS = 2, 7

SMALL = {
    "n_obs_steps": 2,
    "horizon": 8,
    "n_action_steps": 4,
    "pointnet_hidden_dims": (16, 16, 32),
    "encoder_output_dim": 16,
    "state_mlp_dims": (8, 8),
    "timestep_embed_dim": 16,
    "num_inference_steps": 4,
}
DENOISERS = {
    "mixer": {"hidden_size": 16, "num_blocks": 2, "mlp_ratio": 2},
    "mlp": {"hidden_size": 16, "num_blocks": 2, "mlp_ratio": 2},
    "unet": {"unet_down_dims": (8, 16), "unet_kernel_size": 3, "unet_n_groups": 4, "unet_timestep_embed_dim": 16},
}


def make_config(denoiser: str) -> PocketDP3Config:
    inputs = {
        "observation.pointcloud": PolicyFeature(FeatureType.STATE, (N_POINTS, 3)),
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
    }
    outputs = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return PocketDP3Config(
        input_features=inputs,
        output_features=outputs,
        device="cpu",
        use_amp=False,
        denoiser=denoiser,
        **SMALL,
        **DENOISERS[denoiser],
    )


def write(out: Path, denoiser: str) -> None:
    torch.manual_seed(0)
    config = make_config(denoiser)
    policy = PocketDP3Policy(config)
    g = torch.Generator().manual_seed(1)
    t, h = config.n_obs_steps, config.horizon
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-3)
    for _ in range(2):
        batch = {
            "observation.pointcloud": torch.rand(4, t, N_POINTS, 3, generator=g) * 2 - 1,
            "observation.state": torch.rand(4, t, STATE_DIM, generator=g) * 2 - 1,
            "action": torch.rand(4, h, ACTION_DIM, generator=g) * 2 - 1,
            "action_is_pad": torch.zeros(4, h, dtype=torch.bool),
        }
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
    policy.eval()
    target = out / denoiser
    policy.save_pretrained(target)

    pointcloud = torch.rand(BATCH, t, N_POINTS, 3, generator=g) * 2 - 1
    state = torch.rand(BATCH, t, STATE_DIM, generator=g) * 2 - 1
    noise = torch.randn(BATCH, h, ACTION_DIM, generator=g)
    chunk = policy.predict_action_chunk({"observation.pointcloud": pointcloud, "observation.state": state}, noise=noise)
    episode_pointcloud = torch.rand(EPISODE_STEPS, BATCH, N_POINTS, 3, generator=g) * 2 - 1
    episode_state = torch.rand(EPISODE_STEPS, BATCH, STATE_DIM, generator=g) * 2 - 1
    policy.reset()
    episode_actions = torch.stack(
        [
            policy.select_action({"observation.pointcloud": pc, "observation.state": s}, noise=noise)
            for pc, s in zip(episode_pointcloud, episode_state, strict=True)
        ]
    )
    arrays = {
        "pointcloud": pointcloud,
        "state": state,
        "noise": noise,
        "chunk": chunk,
        "episode_pointcloud": episode_pointcloud,
        "episode_state": episode_state,
        "episode_actions": episode_actions,
    }
    np.savez(target / "inputs_outputs.npz", **{k: v.numpy() for k, v in arrays.items()})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(__file__).parents[1] / "tests/fixtures/checkpoints")
    args = parser.parse_args()
    for denoiser in DENOISERS:
        write(args.out, denoiser)


if __name__ == "__main__":
    main()
