"""Processors built without normalisation statistics refuse to act or train with one error (LeRobot's #4647 sequence:
a config reloaded with `PreTrainedConfig.from_pretrained`, then `make_pre_post_processors(config)` without
`pretrained_path`)."""

import math

import pytest
import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.policies.factory import make_pre_post_processors

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.processor_pocketdp3 import UnsetStatsStep, make_pocketdp3_pre_post_processors

REFUSAL = r"built without normalisation statistics for \[.*\].*Pass pretrained_path="


def _stats() -> dict:
    return {
        "observation.pointcloud": {"min": torch.tensor([-1.0, 0.0, 0.0]), "max": torch.tensor([1.0, 2.0, 0.5])},
        "observation.state": {"min": torch.zeros(9), "max": torch.ones(9)},
        "action": {"min": -torch.ones(4) * 2, "max": torch.ones(4) * 2},
    }


def _observation() -> dict:
    g = torch.Generator().manual_seed(0)
    return {"observation.pointcloud": torch.rand(64, 3, generator=g), "observation.state": torch.rand(9, generator=g)}


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A trained-ish policy saved with its processors, as lerobot-train saves them."""
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config())
    with torch.no_grad():
        for p in policy.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    path = tmp_path_factory.mktemp("ckpt") / "pretrained_model"
    policy.save_pretrained(path)
    pre, post = make_pocketdp3_pre_post_processors(policy.config, _stats())
    pre.save_pretrained(path)
    post.save_pretrained(path)
    return path


def test_config_alone_gives_processors_that_refuse_to_act_and_to_train(checkpoint):
    config = PreTrainedConfig.from_pretrained(checkpoint)
    policy = PocketDP3Policy.from_pretrained(checkpoint, config=config)
    pre, post = make_pre_post_processors(config)  # no pretrained_path: LeRobot's #4647 sequence
    with pytest.raises(ValueError, match=REFUSAL) as acting:
        policy.select_action(pre(_observation()))
    assert "observation.pointcloud" in str(acting.value) and "action" in str(acting.value)
    training_batch = make_batch(config)
    with pytest.raises(ValueError, match=REFUSAL):
        policy.forward(pre(training_batch))
    with pytest.raises(ValueError, match=REFUSAL):  # the postprocessor alone refuses too
        post(torch.zeros(1, 4))


def test_with_pretrained_path_the_same_sequence_acts(checkpoint):
    config = PreTrainedConfig.from_pretrained(checkpoint)
    policy = PocketDP3Policy.from_pretrained(checkpoint, config=config)
    pre, post = make_pre_post_processors(config, pretrained_path=str(checkpoint))
    assert not any(isinstance(step, UnsetStatsStep) for step in [*pre.steps, *post.steps])
    action = post(policy.select_action(pre(_observation())))
    assert action.shape == (1, 4) and torch.isfinite(action).all() and action.abs().max() <= 2.0


@pytest.mark.parametrize(
    "damage,action_hit",
    [
        pytest.param(lambda s: s.pop("observation.state"), False, id="missing-feature"),
        pytest.param(lambda s: s["action"].pop("max"), True, id="missing-max"),
        pytest.param(lambda s: s["observation.pointcloud"]["min"].fill_(math.inf), False, id="infinite-min"),
        pytest.param(lambda s: s["action"]["max"].fill_(-math.inf), True, id="infinite-max"),
    ],
)
def test_statistics_missing_or_infinite_are_refused(damage, action_hit):
    stats = _stats()
    damage(stats)
    pre, post = make_pocketdp3_pre_post_processors(make_config(), stats)
    with pytest.raises(ValueError, match=REFUSAL):
        pre(_observation())
    if action_hit:  # the postprocessor unnormalises actions only: it refuses when their statistics are unset
        with pytest.raises(ValueError, match=REFUSAL):
            post(torch.zeros(1, 4))
    else:
        assert post(torch.zeros(1, 4)).shape == (1, 4)


def test_refusal_is_saved_and_loaded_with_the_processors(tmp_path):
    pre, post = make_pocketdp3_pre_post_processors(make_config(), None)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    pre2, post2 = make_pre_post_processors(make_config(), pretrained_path=str(tmp_path))
    with pytest.raises(ValueError, match=REFUSAL):
        pre2(_observation())
    with pytest.raises(ValueError, match=REFUSAL):
        post2(torch.zeros(1, 4))


def test_complete_statistics_add_no_step():
    """The verdict is taken when the processors are built: with statistics, the pipelines are LeRobot's steps and ours
    exactly as before, so acting costs nothing more."""
    pre, post = make_pocketdp3_pre_post_processors(make_config(), _stats())
    names = [type(step).__name__ for step in [*pre.steps, *post.steps]]
    assert "UnsetStatsStep" not in names and "NormalizerProcessorStep" in names
