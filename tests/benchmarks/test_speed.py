"""The speed paths compute today's function: each against the frozen pre-speed-up copy in benchmarks/baseline.

Training: the point encoder's winners-only backward gives the loss and gradients of the dense path. Inference:
the lean DDIM step is diffusers' step, and the batched-modulation sampler gives today's actions. Point clouds:
the fused back-projection + crop gives today's points.
"""

import numpy as np
import pytest
import torch

from benchmarks.baseline import modeling_pocketdp3_today as today  # noqa: E402
from benchmarks.baseline import pointcloud_today  # noqa: E402
from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy  # noqa: E402
from lerobot_pocketdp3.network.sampler import ddim_steps, make_noise_scheduler  # noqa: E402
from lerobot_pocketdp3.pointcloud import CameraIntrinsics, CameraPose, CropBox, PointCloudPipeline  # noqa: E402


def _policies(seed: int = 0, **kwargs) -> tuple[PocketDP3Policy, today.PocketDP3Policy]:
    """Today's and the current policy with the same weights, every weight moved away from its init."""
    torch.manual_seed(seed)
    new = PocketDP3Policy(make_config(**kwargs))
    with torch.no_grad():
        for p in new.model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    new.ema.load_state_dict(new.model.state_dict())
    old = today.PocketDP3Policy(make_config(**kwargs))
    old.load_state_dict(new.state_dict())
    return new, old


def _loss_and_grads(policy, batch, dtype):
    with torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
        loss, _ = policy.forward(batch, generator=torch.Generator().manual_seed(5))
    loss.backward()
    grads = {n: p.grad.clone() for n, p in policy.model.named_parameters()}
    policy.model.zero_grad(set_to_none=True)
    return loss.detach(), grads


def test_state_dict_keys_and_shapes_are_todays():
    new, old = _policies()
    assert {k: v.shape for k, v in new.state_dict().items()} == {k: v.shape for k, v in old.state_dict().items()}


# 8 samples x 2 steps x 512 points: more than CPU_CHUNK_POINTS, so the no-grad pass runs in chunks.
@pytest.mark.parametrize("n_points,batch_size", [(64, 4), (512, 8)])
def test_no_grad_pass_gives_the_dense_max_pool(n_points, batch_size):
    new, _ = _policies(n_points=n_points)
    enc = new.model.obs_encoder.pointcloud
    points = make_batch(new.config, batch_size)["observation.pointcloud"].flatten(0, 1)
    for dtype in (None, torch.bfloat16):
        with torch.no_grad(), torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
            expected = torch.max(enc.point_mlp(points), dim=-2)
            values, indices = enc._max_pool_no_grad(points)
            values_only, _ = enc._max_pool_no_grad(points, with_indices=False)  # inference: amax
        torch.testing.assert_close(values, expected.values, rtol=0, atol=0)
        torch.testing.assert_close(values_only, expected.values, rtol=0, atol=0)
        # Where the maximum is positive the arg-max is the dense one; elsewhere the pooled value is 0 and
        # neither path sends that channel any gradient.
        positive = expected.values > 0
        assert torch.equal(indices[positive], expected.indices[positive])


# Tolerances. fp32: the loss is the same number and the gradients differ only by the summation order of the
# weight gradients (relative 1e-5). bf16 autocast: the weight gradients are bf16 matrix products over other
# rows (the winners, padded to fixed shapes), so they differ from today's bf16 ones by bf16 rounding (measured
# 0.7-3% of a tensor's norm at the integration of 2026-12-15), while today's own bf16 gradients are about 9% from
# fp32. The check is therefore against the exact (fp32) gradients: per tensor, the new bf16 gradient must be as
# close to them as today's bf16 gradient, within 10% (measured: at most 3.3% farther); a wrong gradient is ~100% off.
# (512, 8, 300): no-grad chunks of 300 points, smaller than a cloud.
@pytest.mark.parametrize("n_points,batch_size,chunk_points", [(64, 4, None), (512, 8, None), (512, 8, 300)])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_step_matches_today(n_points, batch_size, chunk_points, precision):
    dtype = torch.bfloat16 if precision == "bf16" else None
    new, old = _policies(n_points=n_points)
    if chunk_points is not None:
        new.model.obs_encoder.pointcloud.CPU_CHUNK_POINTS = chunk_points
    batch = make_batch(new.config, batch_size)
    loss_new, grads_new = _loss_and_grads(new, batch, dtype)
    loss_old, grads_old = _loss_and_grads(old, batch, dtype)
    torch.testing.assert_close(loss_new, loss_old, rtol=1e-6, atol=0)
    assert grads_new.keys() == grads_old.keys()
    if precision == "fp32":
        for name, g_old in grads_old.items():
            torch.testing.assert_close(grads_new[name], g_old, rtol=1e-5, atol=1e-7, msg=name)
        return
    _, grads_fp32 = _loss_and_grads(old, batch, None)
    for name, exact in grads_fp32.items():
        scale = exact.norm().clamp_min(1e-12)
        dist_new = ((grads_new[name] - exact).norm() / scale).item()
        dist_old = ((grads_old[name] - exact).norm() / scale).item()
        assert dist_new <= 1.1 * dist_old + 1e-6, (name, dist_new, dist_old)
    gap = max(((grads_old[n] - g).norm() / g.norm()).item() for n, g in grads_fp32.items())
    assert gap > 1e-2, gap  # today's bf16 gradients are themselves this far from fp32


def test_dense_path_is_still_there_and_agrees():
    new, _ = _policies(n_points=64)
    batch = make_batch(new.config, 4)
    loss_fast, grads_fast = _loss_and_grads(new, batch, None)
    new.model.obs_encoder.pointcloud.winners_backward = False
    loss_dense, grads_dense = _loss_and_grads(new, batch, None)
    torch.testing.assert_close(loss_fast, loss_dense, rtol=1e-6, atol=0)
    for name, g in grads_dense.items():
        torch.testing.assert_close(grads_fast[name], g, rtol=1e-5, atol=1e-7, msg=name)


@pytest.mark.parametrize("n_points,batch_size", [(64, 4), (512, 8)])
def test_sync_free_per_channel_winners_give_the_dense_gradients(monkeypatch, n_points, batch_size):
    """The GPU path (one recomputed row per channel, no `nonzero`): today's loss and gradients, and no nonzero."""
    new, old = _policies(n_points=n_points)
    enc = new.model.obs_encoder.pointcloud
    monkeypatch.setattr(enc, "per_channel_winners", True)
    batch = make_batch(new.config, batch_size)
    calls = []
    real_nonzero = torch.Tensor.nonzero
    monkeypatch.setattr(torch.Tensor, "nonzero", lambda self, *a, **k: calls.append(1) or real_nonzero(self, *a, **k))
    loss_new, grads_new = _loss_and_grads(new, batch, None)
    assert calls == []  # nothing that needs the device's answer on the host
    monkeypatch.setattr(torch.Tensor, "nonzero", real_nonzero)
    loss_old, grads_old = _loss_and_grads(old, batch, None)
    torch.testing.assert_close(loss_new, loss_old, rtol=1e-6, atol=0)
    for name, g in grads_old.items():
        torch.testing.assert_close(grads_new[name], g, rtol=1e-5, atol=1e-7, msg=name)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_fused_adamw_gives_the_looped_update(precision):
    """The optimizer lerobot-train builds (its AdamW preset on get_optim_params): the fused kernel by default, and
    its updates are those of torch's looped AdamW (what today's plain parameters get) to float rounding."""
    import copy

    new, old = _policies()
    looped = copy.deepcopy(new)
    looped.config.optimizer_fused = False
    opts = [p.config.get_optimizer_preset().build(p.get_optim_params()) for p in (new, looped, old)]
    assert opts[0].param_groups[0]["fused"] is True
    assert not opts[1].param_groups[0]["fused"] and not opts[2].param_groups[0]["fused"]
    start = [p.detach().clone() for p in new.model.parameters()]
    batch = make_batch(new.config, batch_size=8)
    for step in range(3):
        for policy, opt in zip((new, looped), opts[:2], strict=True):
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16"):
                loss, _ = policy.forward(batch, generator=torch.Generator().manual_seed(step))
            loss.backward()
            opt.step()
            opt.zero_grad(set_to_none=True)
    for a, b in zip(new.model.parameters(), looped.model.parameters(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=1e-5)
    moved = sum(int(not torch.equal(a, s0)) for a, s0 in zip(new.model.parameters(), start, strict=True))
    assert moved == len(start)  # every tensor was updated: the comparison above can fail


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
@pytest.mark.parametrize("clip_sample", [True, False])
@pytest.mark.parametrize("steps", [1, 2, 10])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_ddim_step_is_diffusers_step(prediction_type, clip_sample, steps, dtype):
    cfg = make_config(prediction_type=prediction_type, clip_sample=clip_sample, num_inference_steps=steps)
    scheduler = make_noise_scheduler(cfg)
    g = torch.Generator().manual_seed(steps)
    x = torch.randn(3, 16, 4, generator=g).to(dtype)
    for step in ddim_steps(scheduler, steps):
        pred = (2 * torch.randn(3, 16, 4, generator=g)).to(dtype)
        expected = scheduler.step(pred, torch.tensor(step.timestep), x).prev_sample
        got = step(pred, x)
        assert got.dtype == expected.dtype
        torch.testing.assert_close(got, expected, rtol=0, atol=0)
        x = got


# Same actions for the same noise: the modulations of all steps come from one batched matrix product
# instead of one per step, which moves the last bits; 10 steps carry them further (measured:
# up to 2e-6 at 1 and 2 and 3e-5 at 10, on actions in [-1, 1]).
@pytest.mark.parametrize("variant", ["tiny", "base"])
@pytest.mark.parametrize("steps,atol", [(1, 1e-5), (2, 1e-5), (10, 1e-4)])
def test_sampled_actions_match_today(variant, steps, atol):
    new, old = _policies(variant=variant, num_inference_steps=steps)
    new.eval()
    old.eval()
    batch = make_batch(new.config, 3, with_action=False)
    noise = torch.randn(3, 16, 4, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(
        new.predict_action_chunk(batch, noise=noise), old.predict_action_chunk(batch, noise=noise), rtol=0, atol=atol
    )


def _scene(seed: int):
    """A (64, 80) depth frame of a tilted camera over a table with boxes, with invalid pixels of every kind."""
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
    return PointCloudPipeline(intr, pose, box, n_points=128), depth


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_back_projection_and_crop_give_todays_points(seed):
    pipe, depth = _scene(seed)
    expected = pointcloud_today.crop_to_box(
        pointcloud_today.depth_to_world_points(depth, pipe.intrinsics, pipe.pose, pipe.rays), pipe.box
    )
    fused = pipe.world_points_in_box(depth)
    assert 128 < len(fused) < depth.size
    np.testing.assert_array_equal(fused, expected)
    np.testing.assert_array_equal(pipe(depth), pipe.sample(expected))
