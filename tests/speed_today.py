"""The saved outputs of the code before the speed-ups, which tests/test_speed.py checks the speed paths against.

``tests/fixtures/speed_today.npz`` holds what the policy and point-cloud code of the revision before the speed-ups
computed (loss, gradients, sampled actions, cropped points) on inputs that are stored beside them, for weights that
:func:`recipe_state_dict` rebuilds from the state dict's key names and shapes alone (so the fixture holds no
weights and does not depend on any module's initialisation order). Gradients are stored as a sketch: per tensor,
its norm and its entries at up to :data:`SKETCH_ENTRIES` fixed positions.

Regenerate (needs the git history; the revision's ``src`` runs in a subprocess, by default the parent of the
speed-up commit, whose code the fixture was first written from)::

    python tests/speed_today.py [--rev REV]
"""

from __future__ import annotations

import argparse
import sys
import zlib
from pathlib import Path

import numpy as np
import torch

FIXTURE = Path(__file__).resolve().parent / "fixtures" / "speed_today.npz"
SKETCH_ENTRIES = 64

TRAIN_CASES = ((64, 4), (512, 8))  # (n_points, batch_size)
SAMPLE_CASES = (("tiny", 1), ("tiny", 2), ("tiny", 10), ("base", 1), ("base", 2), ("base", 10))
POINT_SEEDS = (0, 1, 2)
LOSS_SEED = 5  # the generator of the training loss's noise and timesteps
NOISE_SEED = 1  # the initial noise of the sampled actions


def _generator(name: str) -> torch.Generator:
    return torch.Generator().manual_seed(zlib.crc32(name.encode()))


def _module_name(key: str) -> str:
    """The parameter's name without the copy it belongs to, so that the EMA copy gets the model's weights."""
    for prefix in ("model.", "ema."):
        if key.startswith(prefix):
            return key[len(prefix) :]
    return key


def recipe_state_dict(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Weights for a policy whose state dict has these keys and shapes, from the key names alone.

    Matrices get N(0, 1/(3 fan_in)) (the variance of torch's default init), vectors named ``weight`` (norm scales)
    1 + N(0, 0.1^2), other vectors N(0, 0.1^2);
    integer tensors (counters) are kept.
    """
    out = {}
    for key, value in state.items():
        if not value.is_floating_point():
            out[key] = value.clone()
            continue
        name = _module_name(key)
        noise = torch.randn(value.shape, generator=_generator(name), dtype=torch.float32)
        if value.dim() >= 2:
            out[key] = noise * (3 * value[0].numel()) ** -0.5
        elif name.endswith("weight"):
            out[key] = 1 + 0.1 * noise
        else:
            out[key] = 0.1 * noise
    return out


def sketch_positions(name: str, numel: int) -> torch.Tensor:
    """The fixed flat positions of a gradient tensor that the sketch stores (all of them for a small tensor)."""
    if numel <= SKETCH_ENTRIES:
        return torch.arange(numel)
    return torch.randperm(numel, generator=_generator(name))[:SKETCH_ENTRIES].sort().values


def sketch(name: str, grad: torch.Tensor) -> np.ndarray:
    """(norm, entries at the sketch positions) of one gradient tensor, float64."""
    flat = grad.detach().double().flatten()
    return np.concatenate([[flat.norm().item()], flat[sketch_positions(name, flat.numel())].numpy()])


def policy_with_recipe_weights(policy_cls, config):
    policy = policy_cls(config)
    policy.load_state_dict(recipe_state_dict(policy.state_dict()))
    return policy


def loss_and_grads(policy, batch, dtype):
    """The training loss and every model parameter's gradient, in bf16 autocast or (dtype None) fp32."""
    with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
        loss, _ = policy.forward(batch, generator=torch.Generator().manual_seed(LOSS_SEED))
    loss.backward()
    grads = {n: p.grad.clone() for n, p in policy.model.named_parameters()}
    policy.model.zero_grad(set_to_none=True)
    return loss.detach(), grads


def depth_scene(seed: int):
    """(intrinsics, pose, box, depth): a (64, 80) depth frame of a tilted camera over a table, with invalid pixels
    of every kind (nan, 0, inf, negative)."""
    from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose, CropBox

    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics.from_fovy(50.0, width=80, height=64)
    tilt = np.radians(30.0)
    rot = ((1.0, 0.0, 0.0), (0.0, np.cos(tilt), -np.sin(tilt)), (0.0, np.sin(tilt), np.cos(tilt)))
    pose = CameraPose(position=(0.1, 0.2, 1.0), rotation=rot)
    box = CropBox(low=(-0.5, -0.3, 0.005), high=(0.5, 0.9, 0.6))
    depth = (0.9 + 0.3 * rng.random((64, 80))).astype(np.float32)
    depth[rng.random(depth.shape) < 0.05] = np.nan
    depth[rng.random(depth.shape) < 0.02] = 0.0
    depth[rng.random(depth.shape) < 0.02] = np.inf
    depth[rng.random(depth.shape) < 0.02] = -1.0
    return intr, pose, box, depth


def generate(policy_cls, pointcloud) -> dict[str, np.ndarray]:
    """Every array of the fixture, computed by `policy_cls` and the point-cloud module `pointcloud`."""
    from conftest import make_batch, make_config

    out: dict[str, np.ndarray] = {}
    for n_points, batch_size in TRAIN_CASES:
        case = f"train/{n_points}_{batch_size}"
        policy = policy_with_recipe_weights(policy_cls, make_config(n_points=n_points))
        batch = make_batch(policy.config, batch_size)
        out |= {f"{case}/batch/{k}": v.numpy() for k, v in batch.items()}
        for precision, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
            loss, grads = loss_and_grads(policy, batch, dtype)
            out[f"{case}/{precision}/loss"] = np.float64(loss.item())
            out |= {f"{case}/{precision}/grad/{n}": sketch(n, g) for n, g in grads.items()}
    for variant in ("tiny", "base"):
        state = policy_cls(make_config(variant=variant)).state_dict()
        out[f"keys/{variant}"] = np.array(list(state))
        out[f"shapes/{variant}"] = np.array([",".join(map(str, v.shape)) for v in state.values()])
    for variant, steps in SAMPLE_CASES:
        case = f"sample/{variant}_{steps}"
        policy = policy_with_recipe_weights(policy_cls, make_config(variant=variant, num_inference_steps=steps)).eval()
        batch = make_batch(policy.config, 3, with_action=False)
        noise = torch.randn(3, 16, 4, generator=torch.Generator().manual_seed(NOISE_SEED))
        out |= {f"{case}/batch/{k}": v.numpy() for k, v in batch.items()}
        out[f"{case}/noise"] = noise.numpy()
        with torch.no_grad():
            out[f"{case}/actions"] = policy.predict_action_chunk(batch, noise=noise).numpy()
    for seed in POINT_SEEDS:
        intr, pose, box, depth = depth_scene(seed)
        rays = pointcloud.camera_rays(intr)
        out[f"points/{seed}/depth"] = depth
        out[f"points/{seed}/cropped"] = pointcloud.crop_to_box(
            pointcloud.depth_to_world_points(depth, intr, pose, rays), box
        )
    return out


def _generate_here() -> dict[str, list]:
    """`generate` with the package on sys.path (a revision's tree, in the subprocess), as JSON-able lists."""
    from lerobot_pocketdp3 import pointcloud
    from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy

    return {
        k: [v.dtype.str, list(v.shape), v.flatten().tolist()] for k, v in generate(PocketDP3Policy, pointcloud).items()
    }


def main() -> None:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for benchmarks/
    from benchmarks.revision import call_at_revision
    from benchmarks.speed import DEFAULT_BASELINE_REV

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--rev",
        default=DEFAULT_BASELINE_REV,
        help=f"the git revision whose code computes it (default {DEFAULT_BASELINE_REV}, speed.py's baseline)",
    )
    parser.add_argument("--out", type=Path, default=FIXTURE)
    args = parser.parse_args()

    raw = call_at_revision(args.rev, "speed_today:_generate_here", extra_path=[Path(__file__).resolve().parent])
    arrays = {k: np.array(values, dtype=np.dtype(dt)).reshape(shape) for k, (dt, shape, values) in raw.items()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".partial.npz")
    np.savez_compressed(tmp, **arrays)
    tmp.replace(args.out)
    print(f"wrote {args.out} ({len(arrays)} arrays) from revision {args.rev}")


if __name__ == "__main__":
    main()
