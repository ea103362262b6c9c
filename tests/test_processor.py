"""Processors (per-axis point-cloud normalisation, unbatched observations) and checkpoint round trips."""

import json

import numpy as np
import pytest
import torch
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors


def stats():
    return {
        "observation.pointcloud": {"min": torch.tensor([-1.0, 0.0, 0.0]), "max": torch.tensor([1.0, 2.0, 0.5])},
        "observation.state": {"min": torch.zeros(9), "max": torch.ones(9)},
        "action": {"min": -torch.ones(4) * 2, "max": torch.ones(4) * 2},
    }


def test_lerobot_resolves_policy_and_processors_by_name():
    assert get_policy_class("pocketdp3") is PocketDP3Policy
    pre, post = make_pre_post_processors(make_config(), dataset_stats=stats())
    assert any(type(s).__name__ == "PointCloudBatchStep" for s in pre.steps)


def test_pointcloud_is_normalised_per_axis_to_minus_one_one():
    pre, _ = make_pocketdp3_pre_post_processors(make_config(), stats())
    pc = torch.tensor([[-1.0, 0.0, 0.0], [1.0, 2.0, 0.5], [0.0, 1.0, 0.25]]).expand(2, 2, 3, 3)
    out = pre({"observation.pointcloud": pc.clone(), "observation.state": torch.full((2, 2, 9), 0.5)})
    expected = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(out["observation.pointcloud"][1, 1], expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(out["observation.state"], torch.zeros(2, 2, 9), atol=1e-6, rtol=0)


@pytest.mark.parametrize("as_numpy", [False, True])
def test_single_unbatched_observation_gives_one_action(as_numpy):
    """A real robot loop: one observation (N, 3) + (S,), no batch dimension."""
    cfg = make_config()
    policy = PocketDP3Policy(cfg).eval()
    pre, post = make_pocketdp3_pre_post_processors(cfg, stats())
    rng = np.random.default_rng(0)
    pc = rng.uniform(-1, 1, (64, 3)).astype(np.float32)
    state = rng.uniform(0, 1, 9).astype(np.float32)
    obs = {
        "observation.pointcloud": pc if as_numpy else torch.from_numpy(pc),
        "observation.state": torch.from_numpy(state),
    }
    batch = pre(obs)
    assert batch["observation.pointcloud"].shape == (1, 64, 3)
    assert batch["observation.state"].shape == (1, 9)
    action = post(policy.select_action(batch))
    assert action.shape == (1, 4) and action.abs().max() <= 2.0


def _trained_like_policy(**kwargs) -> PocketDP3Policy:
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(**kwargs))
    with torch.no_grad():  # make the EMA differ from the online weights, as after training
        for p in policy.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    policy.update()
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return policy.eval()


@pytest.mark.parametrize("variant", ["tiny", "base"])
def test_save_and_load_give_identical_actions(tmp_path, variant):
    policy = _trained_like_policy(variant=variant)
    batch = make_batch(policy.config, with_action=False)
    noise = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(0))
    expected = policy.predict_action_chunk(batch, noise=noise)
    policy.save_pretrained(tmp_path / "ckpt")
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["type"] == "pocketdp3"
    loaded = PocketDP3Policy.from_pretrained(tmp_path / "ckpt")
    assert int(loaded.ema_step) == 1
    torch.testing.assert_close(loaded.predict_action_chunk(batch, noise=noise), expected, rtol=0, atol=0)
    for (k, a), b in zip(policy.state_dict().items(), loaded.state_dict().values(), strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0, msg=k)


def test_processors_round_trip(tmp_path):
    cfg = make_config()
    pre, post = make_pocketdp3_pre_post_processors(cfg, stats())
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(cfg, pretrained_path=str(tmp_path))
    obs = {"observation.pointcloud": torch.rand(64, 3), "observation.state": torch.rand(9)}
    a = pre({k: v.clone() for k, v in obs.items()})
    b = pre2({k: v.clone() for k, v in obs.items()})
    for k in a:
        if isinstance(a[k], torch.Tensor):
            torch.testing.assert_close(a[k], b[k])


@pytest.mark.parametrize(
    "change,message",
    [
        ({"variant": "base"}, "with other shapes"),
        ({"use_ema": False}, "unexpected"),
        ({"num_blocks": 5}, "missing"),
    ],
)
def test_checkpoint_that_does_not_fit_the_config_fails_clearly(tmp_path, change, message):
    _trained_like_policy().save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ValueError, match=f"does not fit this PocketDP3 config.*{message}"):
        PocketDP3Policy.from_pretrained(tmp_path / "ckpt", config=make_config(**change))


def test_loading_overrides_no_private_lerobot_method():
    """Checkpoint errors come from the public `from_pretrained` and a load_state_dict hook, not from an override of
    LeRobot's private `_load_as_safetensor`."""
    assert "_load_as_safetensor" not in vars(PocketDP3Policy) and "from_pretrained" in vars(PocketDP3Policy)


@pytest.mark.parametrize("change,key", [({"use_ema": False}, "unexpected"), ({"num_blocks": 5}, "missing")])
def test_strict_false_loads_the_weights_that_fit(tmp_path, caplog, change, key):
    saved = _trained_like_policy()
    saved.save_pretrained(tmp_path / "ckpt")
    with caplog.at_level("WARNING"):
        loaded = PocketDP3Policy.from_pretrained(tmp_path / "ckpt", config=make_config(**change), strict=False)
    assert any("does not fit this PocketDP3 config" in r.getMessage() and key in r.getMessage() for r in caplog.records)
    name = "model.denoiser.output_proj.weight"
    torch.testing.assert_close(loaded.state_dict()[name], saved.state_dict()[name], rtol=0, atol=0)


def test_weights_of_another_shape_are_refused_even_when_not_strict(tmp_path):
    _trained_like_policy().save_pretrained(tmp_path / "ckpt")
    with pytest.raises(ValueError, match="does not fit this PocketDP3 config.*with other shapes"):
        PocketDP3Policy.from_pretrained(tmp_path / "ckpt", config=make_config(variant="base"), strict=False)
