"""The speed paths compute the function of the code before them: each against that code's saved outputs.

``fixtures/speed_today.npz`` (written by ``fixtures/speed_today.py``) holds what the policy and point-cloud code
before the speed-ups computed, for weights rebuilt here from the state dict's key names. Training: the point
encoder's winners-only backward gives that loss and those gradients, and the dense path agrees. Inference: the lean
DDIM step is diffusers' step, and the batched-modulation sampler gives the saved actions. Point clouds: the fused
back-projection + crop gives the saved points.
"""

import copy

import numpy as np
import pytest
import torch

from fixtures.configs import make_batch, make_config
from fixtures.speed_today import (
    FIXTURE,
    SAMPLE_CASES,
    depth_scene,
    fixture_name,
    loss_and_grads,
    policy_with_recipe_weights,
    sketch,
    sketch_positions,
)
from fixtures.winners import pool_through_winners
from lerobot_pocketdp3.depth import PointCloudPipeline
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network import encoder as encoder_module
from lerobot_pocketdp3.network.encoder import PointCloudEncoder, _WinnerPool
from lerobot_pocketdp3.network.sampler import ddim_steps, make_noise_scheduler

SAVED = dict(np.load(FIXTURE))


def _policy(**kwargs) -> PocketDP3Policy:
    return policy_with_recipe_weights(PocketDP3Policy, make_config(**kwargs))


def _saved_batch(case: str) -> dict[str, torch.Tensor]:
    prefix = f"{case}/batch/"
    return {k[len(prefix) :]: torch.from_numpy(v) for k, v in SAVED.items() if k.startswith(prefix)}


def _saved_grads(case: str, precision: str) -> dict[str, np.ndarray]:
    prefix = f"{case}/{precision}/grad/"
    return {k[len(prefix) :]: v for k, v in SAVED.items() if k.startswith(prefix)}


def _assert_grads_match(grads: dict[str, torch.Tensor], saved: dict[str, np.ndarray]) -> None:
    """Each gradient's norm and sketched entries are the saved ones to float rounding (fp32): relative 1e-5 of the
    entry or of the tensor's root-mean-square entry, since summation order moves an entry by the size of its terms."""
    assert grads.keys() == saved.keys()
    for name, g in grads.items():
        got, want = sketch(name, g), saved[name]
        np.testing.assert_allclose(got[0], want[0], rtol=1e-5, err_msg=name)
        rms = want[0] / g.numel() ** 0.5
        np.testing.assert_allclose(got[1:], want[1:], rtol=1e-5, atol=1e-5 * rms + 1e-9, err_msg=name)


@pytest.mark.parametrize("variant", ["tiny", "base"])
def test_state_dict_keys_and_shapes_are_todays(variant):
    state = PocketDP3Policy(make_config(variant=variant)).state_dict()
    assert [fixture_name(k) for k in state] == SAVED[f"keys/{variant}"].tolist()
    assert [",".join(map(str, v.shape)) for v in state.values()] == SAVED[f"shapes/{variant}"].tolist()


# 8 samples x 2 steps x 512 points: more than CPU_CHUNK_POINTS, so the no-grad pass runs in chunks.
@pytest.mark.parametrize("n_points,batch_size", [(64, 4), (512, 8)])
def test_no_grad_pass_gives_the_dense_max_pool(n_points, batch_size):
    new = _policy(n_points=n_points)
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


@pytest.mark.parametrize("case", ["ties", "nan", "inf"])
@pytest.mark.parametrize(
    "search,dtype",
    [
        ("eager", None),
        ("eager", torch.bfloat16),
        ("fused", None),  # float32 only
        pytest.param("compile", None, marks=pytest.mark.slow),
        pytest.param("compile", torch.bfloat16, marks=pytest.mark.slow),
    ],
)
def test_winners_are_torch_max_arg_max_with_ties_nan_and_inf(case, dtype, search):
    """The CPU winner search, eager (amax per block of points, torch.max over the blocks), fused (the C++ operator:
    a running maximum per channel over each cloud's points) or compiled (amax and the first point equal to it),
    picks torch.max's arg-max point for every positive channel, each winner once and in order, also with exactly
    tied points (duplicated points, the first kept), a NaN feature (taken by torch.max's arg-max, as the dense path)
    and an inf one (equal to its maximum)."""
    enc = _policy(n_points=512, pointnet_winner_search=search).model.obs_encoder.pointcloud
    enc.CPU_CHUNK_POINTS = 1024  # two clouds per chunk: the chunks' offsets are part of the check
    config = make_config(n_points=512)
    points = make_batch(config, 6)["observation.pointcloud"].flatten(0, 1)[..., : config.point_channels].clone()
    points[:, 300:340] = points[:, 10:50]  # exact ties: the same features at two points of each cloud
    points[:, 500] = points[:, 5]
    if case == "nan":
        points[3, 7, 0] = float("nan")  # every channel of that cloud becomes NaN
    if case == "inf":
        points[4, 9, 1] = float("inf")
    with torch.no_grad(), torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None):
        expected = torch.max(enc.point_mlp(points), dim=-2)
        found = enc._winners_no_grad(points)
        positive, winners, slots = found.positive, found.winners, found.slots
    assert torch.equal(positive, ~(expected.values <= 0))
    n = points.shape[1]
    want = expected.indices + n * torch.arange(points.shape[0]).unsqueeze(1)
    assert torch.equal(winners[slots][positive], want[positive])
    assert torch.equal(winners, torch.unique(want[positive]))  # each winner once, sorted, no others
    tied = ((expected.indices >= 10) & (expected.indices < 50)) | (expected.indices == 5)
    assert tied[positive].any()  # some channel's maximum is at a tied point: the tie rule is exercised


@pytest.mark.parametrize("n", [512, 48, 300])
@pytest.mark.parametrize("values", ["random", "ties", "bf16-rounded", "infinities"])
def test_first_max_by_blocks_is_torch_max(n, values):
    """The eager search's arg-max (`amax` per block of points, torch.max over the block maxima and then within one
    block) is torch.max over the points: the same maxima and the same first arg-max, with tied points (duplicated,
    or many equal after bf16 rounding), infinities, and a point count that is not a multiple of the block (torch.max
    itself)."""
    g = torch.Generator().manual_seed(n)
    x = torch.randn(3, n, 40, generator=g)
    if values == "ties":
        x[:, n // 2 : n // 2 + 8] = x[:, 1:9]
        x[:, -1] = x[:, 2]
    if values == "bf16-rounded":
        x = x.bfloat16().float()
    if values == "infinities":
        x[0, 5, :10] = float("inf")
        x[1, 7, :10] = float("inf")
        x[1, n - 3, :10] = float("inf")
        x[2, :, 20:] = float("-inf")
    want = torch.max(x, dim=1)
    got = encoder_module._first_max_by_blocks(x)
    assert torch.equal(got[0], want.values) and torch.equal(got[1], want.indices)
    if values != "random":  # the tie rule is exercised: some maxima are held by several points
        assert ((x == want.values.unsqueeze(1)).sum(1) > 1).any()


# Tolerances. fp32: the loss is the same number and the gradients differ only by the summation order of the
# weight gradients (relative 1e-5). bf16 autocast: the weight gradients are bf16 matrix products over other
# rows (the winners, padded to fixed shapes), so they differ from today's bf16 ones by bf16 rounding (measured
# 0.7-3% of a tensor's norm), while today's own bf16 gradients are about 9% from fp32. The check is therefore against
# the exact (today's fp32) gradients: per tensor, over the sketched entries, the new bf16 gradient must be as close
# to them as today's bf16 gradient (saved from an AVX2 CPU), within 25% + 0.01 (measured: at most 9.4% farther;
# over 64 entries the ratio is noisier than over a whole tensor); a wrong gradient is ~100% off.
# (512, 8, 300): the eager search's no-grad chunks of 300 points, smaller than a cloud (the fused search, the fp32
# default, takes whole clouds and has no chunks).
@pytest.mark.parametrize("n_points,batch_size,chunk_points", [(64, 4, None), (512, 8, None), (512, 8, 300)])
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_training_step_matches_today(n_points, batch_size, chunk_points, precision):
    case = f"train/{n_points}_{batch_size}"
    new = _policy(n_points=n_points)
    if chunk_points is not None:
        new.model.obs_encoder.pointcloud.CPU_CHUNK_POINTS = chunk_points
        new.model.obs_encoder.pointcloud.winner_search = "eager"
    loss, grads = loss_and_grads(new, _saved_batch(case), torch.bfloat16 if precision == "bf16" else None)
    if precision == "bf16":
        # bf16 products round as the CPU's kernels round them (oneDNN has AMX, AVX-512 and AVX2 ones), so the saved
        # bf16 loss, from an AVX2 CPU, is matched to bf16 rounding only; bitwise, the loss is the dense path's here.
        new.model.obs_encoder.pointcloud.winners_backward = False
        dense_loss, _ = loss_and_grads(new, _saved_batch(case), torch.bfloat16)
        torch.testing.assert_close(loss, dense_loss, rtol=1e-6, atol=0)
        np.testing.assert_allclose(loss.item(), SAVED[f"{case}/bf16/loss"], rtol=1e-3, atol=0)
    else:
        np.testing.assert_allclose(loss.item(), SAVED[f"{case}/fp32/loss"], rtol=1e-6, atol=0)
    if precision == "fp32":
        _assert_grads_match(grads, _saved_grads(case, "fp32"))
        return
    exact, today_bf16 = _saved_grads(case, "fp32"), _saved_grads(case, "bf16")
    assert grads.keys() == exact.keys()
    gap = 0.0
    for name, g in grads.items():
        want = exact[name][1:]
        scale = max(np.linalg.norm(want), 1e-12)
        dist_new = np.linalg.norm(sketch(name, g)[1:] - want) / scale
        dist_old = np.linalg.norm(today_bf16[name][1:] - want) / scale
        assert dist_new <= 1.25 * dist_old + 0.01, (name, dist_new, dist_old)
        gap = max(gap, dist_old)
    assert gap > 1e-2, gap  # today's bf16 gradients are themselves this far from fp32


@pytest.mark.parametrize("search", ["fused", pytest.param("compile", marks=pytest.mark.slow)])
def test_fused_and_compiled_winner_search_give_todays_training_step_and_read_the_weights(search):
    """`pointnet_winner_search="fused"` or "compile": today's loss and gradients; after an in-place change of the
    weights (as an optimizer step makes) the search finds the eager search's new winners, not the old ones."""
    case = "train/512_8"
    new = _policy(n_points=512, pointnet_winner_search=search)
    loss, grads = loss_and_grads(new, _saved_batch(case), None)
    np.testing.assert_allclose(loss.item(), SAVED[f"{case}/fp32/loss"], rtol=1e-6, atol=0)
    _assert_grads_match(grads, _saved_grads(case, "fp32"))
    enc = new.model.obs_encoder.pointcloud
    points = _saved_batch(case)["observation.pointcloud"].flatten(0, 1)
    before = enc._winners_no_grad(points).winners
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in enc.point_mlp.parameters():
            p.add_(0.5 * torch.randn(p.shape, generator=g))
    got = enc._winners_no_grad(points, keep_pre_norm=True)
    enc.winner_search = "eager"
    want = enc._winners_no_grad(points, keep_pre_norm=True)
    for field in ("positive", "winners", "slots"):
        assert torch.equal(getattr(got, field), getattr(want, field)), field
    kept = ("maxima", "last_normalized", "last_rstd")
    for a, b in zip(
        [*(getattr(got, f) for f in kept), *got.pre_norm],
        [*(getattr(want, f) for f in kept), *want.pre_norm],
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)  # the maxima, what is kept for the backward
    moved = got.winners.shape != before.shape or not torch.equal(got.winners, before)
    assert moved  # the new weights moved the winners


def _winner_pool(enc: PointCloudEncoder, points: torch.Tensor, bucket: int = 1, fused: bool = False) -> torch.Tensor:
    """The encoder's max-pool through `_WinnerPool`, from its own search: (B, N, C) -> (B, C'); `fused`: its
    backward through the C++ operator (float32)."""
    found = enc._winners_no_grad(points, keep_pre_norm=True, bucket=bucket)
    assert found.winners.numel() % bucket == 0
    return pool_through_winners(enc, points, found, fused)


@pytest.mark.parametrize("hidden_dims", [(24,), (16, 24), (16, 32, 24)])
def test_winner_pool_backward_is_the_dense_paths(hidden_dims):
    """The max-pool through the winners, backpropagated from the search's kept activations (`_WinnerPool`), is the
    dense path's max-pool (`torch.max` over the per-point MLP) and its gradients, in float64 to 1e-10: every weight,
    bias, LayerNorm scale and shift, with ReLUs on both sides of zero and channels whose maximum is negative; with
    one layer (no input gradient), two and three."""
    torch.manual_seed(0)
    enc = PointCloudEncoder(3, hidden_dims, 8).double()
    for p in enc.parameters():  # LayerNorm's initial ones and zeros would hide a mix-up of scale and shift
        torch.nn.init.normal_(p)
    with torch.no_grad():
        enc.point_mlp[-2].bias[:4] = -10.0  # four channels negative at every point: no winner, no gradient
    points = torch.randn(5, 40, 3, dtype=torch.float64)
    found = enc._winners_no_grad(points, keep_pre_norm=True, bucket=16)
    assert not found.positive[:, :4].any() and found.positive[:, 4:].any()
    params = list(enc.point_mlp.parameters())
    pooled = _winner_pool(enc, points, bucket=16)
    want_pooled = torch.max(enc.point_mlp(points), dim=1).values  # (B, C'), the last ReLU included
    torch.testing.assert_close(pooled, want_pooled, rtol=1e-12, atol=1e-12)
    upstream = torch.randn_like(pooled)
    got = torch.autograd.grad(pooled, params, upstream)
    want = torch.autograd.grad(want_pooled, params, upstream)
    for (name, _), a, b in zip(enc.point_mlp.named_parameters(), got, want, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=name)
    for z, norm in zip(found.pre_norm, list(enc.point_mlp)[1::3], strict=False):
        hidden = torch.relu(norm(z))
        assert (hidden == 0).any() and (hidden > 0).any()  # the ReLU's backward is exercised both ways


@pytest.mark.parametrize("fused", [False, True])
def test_winner_pool_backward_keeps_float32_accuracy_far_from_zero(fused):
    """In float32, with the last LayerNorm's inputs far from zero (row means 1000 times a row's typical spread), the
    gradients through `_WinnerPool` (eager, or through the C++ operator) are as close to float64's as autograd's dense
    float32 path is (twice its error at most, plus 1e-6 of the norm): the last layer's backward does not lose digits
    to the row means it never forms."""
    torch.manual_seed(0)
    enc = PointCloudEncoder(3, (16, 32, 24), 8)
    for p in enc.parameters():
        torch.nn.init.normal_(p)
    points = torch.randn(5, 40, 3)
    with torch.no_grad():  # the same shift for every channel: LayerNorm's output is unchanged, its row means are not
        linear_outputs = []
        encoder_module._point_features(enc.point_mlp, points, linear_outputs)
        enc.point_mlp[-3].bias.add_(1000.0 * linear_outputs[-1].std(-1).median())
    upstream = torch.randn(5, 24)
    params = list(enc.point_mlp.parameters())
    got = torch.autograd.grad(_winner_pool(enc, points, fused=fused), params, upstream)
    dense32 = torch.autograd.grad(torch.max(enc.point_mlp(points), dim=1).values, params, upstream)
    enc64 = copy.deepcopy(enc).double()
    exact = torch.autograd.grad(
        torch.max(enc64.point_mlp(points.double()), dim=1).values, list(enc64.point_mlp.parameters()), upstream.double()
    )
    for (name, _), a, d, e in zip(enc.point_mlp.named_parameters(), got, dense32, exact, strict=True):
        err, dense_err = (float((t.double() - e).norm()) for t in (a, d))
        assert err <= 2 * dense_err + 1e-6 * float(e.norm()), (name, err, dense_err)


@pytest.mark.parametrize("reuse", [True, False])
@pytest.mark.parametrize("search", ["auto", "eager", pytest.param("compile", marks=pytest.mark.slow)])
def test_backward_from_the_search_activations_is_todays_step(monkeypatch, reuse, search):
    """On a CPU in fp32 the winners' backward runs from the search's own activations (`_WinnerPool`, once per
    step) or, with `reuse_search_activations` off, from a recomputation: today's loss and gradients either way. Under
    bf16 autocast the winners are always recomputed. "auto" (the default) is the fused search in fp32 and the eager
    one under autocast."""
    case = "train/512_8"
    new = _policy(n_points=512, pointnet_winner_search=search)
    if search == "auto":
        enc, points = new.model.obs_encoder.pointcloud, _saved_batch(case)["observation.pointcloud"]
        assert enc._search_kind(points) == "fused"
        with torch.autocast("cpu", dtype=torch.bfloat16):
            assert enc._search_kind(points) == "eager"
    monkeypatch.setattr(new.model.obs_encoder.pointcloud, "reuse_search_activations", reuse)
    calls = []
    real_apply = _WinnerPool.apply
    monkeypatch.setattr(_WinnerPool, "apply", lambda *args: calls.append(1) or real_apply(*args))
    loss, grads = loss_and_grads(new, _saved_batch(case), None)
    assert len(calls) == int(reuse)
    np.testing.assert_allclose(loss.item(), SAVED[f"{case}/fp32/loss"], rtol=1e-6, atol=0)
    _assert_grads_match(grads, _saved_grads(case, "fp32"))
    calls.clear()
    loss_and_grads(new, _saved_batch(case), torch.bfloat16)
    assert calls == []


def test_gradient_sketch_sees_a_wrong_gradient():
    """The sketch the gradient checks compare can fail: a gradient off by 1e-3 of its size in one entry is caught."""
    case = "train/64_4"
    _, grads = loss_and_grads(_policy(n_points=64), _saved_batch(case), None)
    name = "obs_encoder.pointcloud.point_mlp.0.weight"
    flat = grads[name].flatten()
    flat[sketch_positions(name, flat.numel())[0]] += 1e-3 * flat.norm()
    with pytest.raises(AssertionError, match="point_mlp.0.weight"):
        _assert_grads_match(grads, _saved_grads(case, "fp32"))


def test_dense_path_is_still_there_and_agrees():
    new = _policy(n_points=64)
    batch = make_batch(new.config, 4)
    loss_fast, grads_fast = loss_and_grads(new, batch, None)
    new.model.obs_encoder.pointcloud.winners_backward = False
    loss_dense, grads_dense = loss_and_grads(new, batch, None)
    torch.testing.assert_close(loss_fast, loss_dense, rtol=1e-6, atol=0)
    for name, g in grads_dense.items():
        torch.testing.assert_close(grads_fast[name], g, rtol=1e-5, atol=1e-7, msg=name)


@pytest.mark.parametrize("n_points,batch_size", [(64, 4), (512, 8)])
def test_sync_free_per_channel_winners_give_the_dense_gradients(monkeypatch, n_points, batch_size):
    """The GPU path (one recomputed row per channel, no `nonzero`): today's loss and gradients, and no nonzero."""
    case = f"train/{n_points}_{batch_size}"
    new = _policy(n_points=n_points)
    monkeypatch.setattr(new.model.obs_encoder.pointcloud, "per_channel_winners", True)
    calls = []
    real_nonzero = torch.Tensor.nonzero
    monkeypatch.setattr(torch.Tensor, "nonzero", lambda self, *a, **k: calls.append(1) or real_nonzero(self, *a, **k))
    loss, grads = loss_and_grads(new, _saved_batch(case), None)
    assert calls == []  # nothing that needs the device's answer on the host
    np.testing.assert_allclose(loss.item(), SAVED[f"{case}/fp32/loss"], rtol=1e-6, atol=0)
    _assert_grads_match(grads, _saved_grads(case, "fp32"))


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_fused_adamw_gives_the_looped_update(precision):
    """The optimizer lerobot-train builds (its AdamW preset on get_optim_params): the fused kernel by default, and
    its updates are those of torch's looped AdamW (what the code before it used) to float rounding."""
    import copy

    new = _policy()
    looped = copy.deepcopy(new)
    looped.config.optimizer_fused = False
    opts = [p.config.get_optimizer_preset().build(p.get_optim_params()) for p in (new, looped)]
    assert opts[0].param_groups[0]["fused"] is True
    assert not opts[1].param_groups[0]["fused"]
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
@pytest.mark.parametrize("variant,steps", SAMPLE_CASES)
def test_sampled_actions_match_today(variant, steps):
    case = f"sample/{variant}_{steps}"
    new = _policy(variant=variant, num_inference_steps=steps).eval()
    noise = torch.from_numpy(SAVED[f"{case}/noise"])
    with torch.no_grad():
        actions = new.predict_action_chunk(_saved_batch(case), noise=noise)
    want = torch.from_numpy(SAVED[f"{case}/actions"])
    assert want.abs().max() > 0.1  # the saved actions are not a degenerate zero chunk
    torch.testing.assert_close(actions, want, rtol=0, atol=1e-4 if steps == 10 else 1e-5)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fused_back_projection_and_crop_give_todays_points(seed):
    intr, pose, box, depth = depth_scene(seed)
    np.testing.assert_array_equal(depth, SAVED[f"points/{seed}/depth"])  # the scene is the one saved
    pipe = PointCloudPipeline(intr, pose, box, n_points=128)
    expected = SAVED[f"points/{seed}/cropped"]
    fused = pipe.world_points_in_box(depth)
    assert 128 < len(fused) < depth.size
    np.testing.assert_array_equal(fused, expected)
    np.testing.assert_array_equal(pipe(depth), pipe.sample(expected))
