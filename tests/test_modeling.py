"""PocketDP3 network, loss, sampler, EMA and input checks."""

import copy

import pytest
import torch

from fixtures.configs import METAWORLD_SHAPES, make_batch, make_config, overfit_losses
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy, count_parameters
from lerobot_pocketdp3.network.layers import sinusoidal_embedding

# The official network's parameter counts with MetaWorld shapes (paper: 0.53M / 1.73M; NOTES.md).
PINNED_PARAMS = {"tiny": 523_972, "base": 1_728_900}


def make_policy(seed: int = 0, **kwargs) -> PocketDP3Policy:
    torch.manual_seed(seed)
    return PocketDP3Policy(make_config(**kwargs))


@pytest.mark.parametrize("variant", ["tiny", "base"])
def test_parameter_counts_match_the_official_network(variant):
    policy = PocketDP3Policy(
        make_config(
            n_points=METAWORLD_SHAPES["points"],
            state_dim=METAWORLD_SHAPES["state"],
            action_dim=METAWORLD_SHAPES["action"],
            variant=variant,
        )
    )
    assert count_parameters(policy) == PINNED_PARAMS[variant]
    # The EMA copy is not trainable.
    assert sum(p.numel() for p in policy.parameters() if p.requires_grad) == PINNED_PARAMS[variant]


def test_parameter_count_does_not_depend_on_number_of_points():
    assert count_parameters(make_policy(n_points=16)) == count_parameters(make_policy(n_points=512))


@pytest.mark.parametrize("batch_size", [1, 3])
@pytest.mark.parametrize("n_obs_steps,horizon,n_action_steps", [(2, 16, 8), (3, 8, 6), (1, 4, 4)])
def test_shapes(batch_size, n_obs_steps, horizon, n_action_steps):
    policy = make_policy(n_obs_steps=n_obs_steps, horizon=horizon, n_action_steps=n_action_steps)
    batch = make_batch(policy.config, batch_size)
    loss, info = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    policy.eval()
    chunk = policy.predict_action_chunk(batch)
    assert chunk.shape == (batch_size, n_action_steps, 4)


def test_sample_is_clipped_to_normalised_range():
    policy = make_policy().eval()
    chunk = policy.predict_action_chunk(make_batch(policy.config), noise=10 * torch.ones(4, 16, 4))
    assert chunk.abs().max() <= 1.0


def test_policy_without_state_feature():
    policy = make_policy(state_dim=None)
    batch = make_batch(make_config())
    del batch["observation.state"]
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_loss_falls_when_overfitting_a_tiny_batch():
    policy = make_policy(use_ema=False)
    first, last = overfit_losses(policy, steps=120)
    assert last < 0.25 * first, (first, last)  # measured 0.07 at 120 steps (0.23 at 100)


def test_loss_ignores_padded_actions():
    policy = make_policy()
    batch = make_batch(policy.config)
    batch["action_is_pad"][:, 10:] = True
    changed = copy.deepcopy(batch)
    changed["action"][:, 10:] = 100.0  # garbage where padded
    l1, _ = policy.forward(batch, generator=torch.Generator().manual_seed(1))
    l2, _ = policy.forward(changed, generator=torch.Generator().manual_seed(1))
    # The noisy input differs, so losses differ slightly, but the garbage targets must not enter.
    assert l2 < 10 * l1
    policy.config.mask_loss_for_padding = False
    l3, _ = policy.forward(changed, generator=torch.Generator().manual_seed(1))
    assert l3 > 100 * l1


def test_same_seed_same_actions_and_different_seed_different_actions():
    a = make_policy(seed=3).eval()
    b = make_policy(seed=3).eval()
    batch = make_batch(a.config)
    out_a = a.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7))
    out_b = b.predict_action_chunk(batch, generator=torch.Generator().manual_seed(7))
    torch.testing.assert_close(out_a, out_b, rtol=0, atol=0)
    out_c = a.predict_action_chunk(batch, generator=torch.Generator().manual_seed(8))
    assert not torch.allclose(out_a, out_c)
    noise = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(a.predict_action_chunk(batch, noise=noise), b.predict_action_chunk(batch, noise=noise))


def test_batch_is_not_mutated():
    policy = make_policy()
    batch = make_batch(policy.config)
    before = {k: v.clone() for k, v in batch.items()}
    policy.forward(batch)
    policy.eval()
    policy.predict_action_chunk(batch)
    single = {k: v[:, -1] for k, v in batch.items() if k.startswith("observation.")}
    single_before = {k: v.clone() for k, v in single.items()}
    policy.select_action(single)
    assert set(batch) == set(before)
    for k in before:
        torch.testing.assert_close(batch[k], before[k], rtol=0, atol=0)
    for k in single_before:
        torch.testing.assert_close(single[k], single_before[k], rtol=0, atol=0)


def test_select_action_uses_queues_like_lerobots_diffusion_policy():
    """n_action_steps actions per chunk, taken from index n_obs_steps - 1 of the sampled horizon."""
    policy = make_policy().eval()
    cfg = policy.config
    batch = make_batch(cfg, batch_size=2, with_action=False)
    obs = {k: v[:, -1] for k, v in batch.items()}
    noise = torch.randn(2, cfg.horizon, 4, generator=torch.Generator().manual_seed(0))
    # The first observation fills the history: equivalent to a batch with it repeated n_obs_steps times.
    repeated = {k: v.unsqueeze(1).repeat(1, cfg.n_obs_steps, *([1] * (v.ndim - 1))) for k, v in obs.items()}
    expected = policy.predict_action_chunk(repeated, noise=noise)  # (2, 8, 4)
    policy.reset()
    actions = [policy.select_action(obs, noise=noise) for _ in range(cfg.n_action_steps)]
    torch.testing.assert_close(torch.stack(actions, dim=1), expected)
    # A new chunk is sampled only once the queue runs empty.
    calls = []
    orig = policy.inference_model.denoise_from
    policy.inference_model.denoise_from = lambda *a, **k: calls.append(1) or orig(*a, **k)
    policy.select_action(obs)
    assert calls == [1]
    for _ in range(cfg.n_action_steps - 1):
        policy.select_action(obs)
    assert calls == [1]


def _episode(cfg, n_steps: int, batch_size: int = 2, seed: int = 0) -> list[dict]:
    """n_steps distinct single-step observations: pointcloud (B, N, 3), state (B, S)."""
    g = torch.Generator().manual_seed(seed)
    return [
        {k: torch.rand(batch_size, *ft.shape, generator=g) * 2 - 1 for k, ft in cfg.input_features.items()}
        for _ in range(n_steps)
    ]


@pytest.mark.parametrize(
    "n_obs_steps,n_action_steps,state_dim", [(2, 8, 9), (3, 5, 9), (2, 1, 9), (1, 8, 9), (2, 8, None)]
)
def test_history_encoded_as_it_arrives_gives_the_whole_history_actions(n_obs_steps, n_action_steps, state_dim):
    """select_action encodes each observation the next chunk uses when it arrives and reuses it: the actions are
    those of the whole history encoded in the chunk step, and each used observation is encoded once."""
    horizon = 16
    cfg = make_config(n_obs_steps=n_obs_steps, n_action_steps=n_action_steps, horizon=horizon, state_dim=state_dim)
    torch.manual_seed(0)
    policy = PocketDP3Policy(cfg).eval()
    reference = PocketDP3Policy(cfg).eval()
    reference.load_state_dict(policy.state_dict())
    obs = _episode(cfg, 3 * n_action_steps + 1)
    noises = [torch.randn(2, horizon, 4, generator=torch.Generator().manual_seed(10 + i)) for i in range(4)]
    clouds = []
    policy.inference_model.obs_encoder.pointcloud.register_forward_hook(lambda m, a, o: clouds.append(len(a[0])))
    policy.reset()
    got, want, chunk = [], [], -1
    for t, o in enumerate(obs):
        if t % n_action_steps == 0:
            chunk += 1
            history = [obs[max(i, 0)] for i in range(t - n_obs_steps + 1, t + 1)]  # the first one repeated
            batch = {k: torch.stack([h[k] for h in history], dim=1) for k in o}
            want.append(reference.predict_action_chunk(batch, noise=noises[chunk]))
        got.append(policy.select_action(o, noise=noises[chunk]))
    want = torch.cat(want, dim=1)[:, : len(obs)]
    torch.testing.assert_close(torch.stack(got, dim=1), want, atol=1e-6, rtol=1e-5)
    # each observation a chunk uses is encoded once (the first one once, though repeated in the history)
    used = {max(i, 0) for c in range(0, len(obs), n_action_steps) for i in range(c - n_obs_steps + 1, c + 1)}
    assert clouds == [2] * len(used)


def test_inference_steps_can_change_without_retraining():
    policy = make_policy().eval()
    batch = make_batch(policy.config)
    noise = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(0))
    seen = []
    orig = policy.noise_scheduler.set_timesteps
    policy.noise_scheduler.set_timesteps = lambda n, **k: seen.append(n) or orig(n, **k)
    two = policy.predict_action_chunk(batch, noise=noise)
    policy.config.num_inference_steps = 10
    ten = policy.predict_action_chunk(batch, noise=noise)
    assert seen == [2, 10]
    assert list(policy.noise_scheduler.timesteps) == list(range(90, -1, -10))
    assert not torch.allclose(two, ten)


def test_two_ddim_steps_run_at_timesteps_50_and_0():
    policy = make_policy().eval()
    policy.predict_action_chunk(make_batch(policy.config))
    assert policy.noise_scheduler.timesteps.tolist() == [50, 0]


def test_ema_decay_schedule_and_update():
    policy = make_policy()
    assert policy.ema_decay(0) == 0.0 and policy.ema_decay(1) == 0.0
    assert policy.ema_decay(2) == pytest.approx(1 - 2**-0.75)
    assert policy.ema_decay(10**9) == 0.9999
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(1.0)
    policy.update()  # first update copies the weights
    for p, e in zip(policy.model.parameters(), policy.ema.parameters(), strict=True):
        torch.testing.assert_close(p, e)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(1.0)
    policy.update()  # second update: decay(1) = 0 again, copies
    policy.update()  # third: decay(2) = 1 - 2^-0.75
    d = policy.ema_decay(2)
    p0 = next(policy.model.parameters())
    e0 = next(policy.ema.parameters())
    torch.testing.assert_close(e0, p0)  # model unchanged between updates 2 and 3: EMA equals it
    assert int(policy.ema_step) == 3 and 0 < d < 1


def test_inference_uses_ema_weights_and_can_be_switched_off():
    policy = make_policy().eval()
    batch = make_batch(policy.config)
    noise = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(0))
    before = policy.predict_action_chunk(batch, noise=noise)
    with torch.no_grad():
        for p in policy.model.parameters():
            p.mul_(0.5)
    torch.testing.assert_close(policy.predict_action_chunk(batch, noise=noise), before)  # EMA untouched
    no_ema = make_policy(use_ema=False).eval()
    assert no_ema.ema is None and no_ema.inference_model is no_ema.model
    no_ema.update()  # a no-op, not an error


def test_sinusoidal_embedding():
    emb = sinusoidal_embedding(torch.tensor([0, 50]), 64)
    assert emb.shape == (2, 64)
    torch.testing.assert_close(emb[0], torch.cat([torch.zeros(32), torch.ones(32)]))


def _bad(key, fn):
    return pytest.param(key, fn, id=key)


@pytest.mark.parametrize(
    "message,mutate",
    [
        _bad("needs `observation.pointcloud`", lambda b: b.pop("observation.pointcloud")),
        _bad(
            "observation.pointcloud` must have shape",
            lambda b: b.update({"observation.pointcloud": b["observation.pointcloud"][..., :2]}),
        ),
        _bad("observation steps", lambda b: b.update({"observation.pointcloud": b["observation.pointcloud"][:, :1]})),
        _bad(
            "`observation.pointcloud` contains 1 NaN",
            lambda b: b["observation.pointcloud"].__setitem__((0, 0, 0, 0), float("nan")),
        ),
        _bad(
            "`observation.state` contains 1 NaN or inf",
            lambda b: b["observation.state"].__setitem__((0, 0, 0), float("inf")),
        ),
        _bad(
            "observation.state` must end in dimension 9",
            lambda b: b.update({"observation.state": b["observation.state"][..., :7]}),
        ),
        _bad(
            "`action` must have shape \\(B, horizon=16, A=4\\), got \\(4, 16, 6\\)",
            lambda b: b.update({"action": torch.zeros(4, 16, 6)}),
        ),
        _bad("needs `action`", lambda b: b.pop("action")),
    ],
)
def test_bad_input_gets_one_clear_error(message, mutate):
    policy = make_policy()
    batch = make_batch(policy.config)
    mutate(batch)
    with pytest.raises(ValueError, match=message):
        policy.forward(batch)


def test_bad_single_observation_in_select_action():
    policy = make_policy().eval()
    obs = {"observation.pointcloud": torch.zeros(1, 64, 4), "observation.state": torch.zeros(1, 9)}
    with pytest.raises(ValueError, match="\\(B, N, C\\) with C=3.*got \\(1, 64, 4\\)"):
        policy.select_action(obs)


def test_noise_of_wrong_shape_is_rejected():
    policy = make_policy().eval()
    with pytest.raises(ValueError, match="noise"):
        policy.predict_action_chunk(make_batch(policy.config), noise=torch.zeros(4, 8, 4))
