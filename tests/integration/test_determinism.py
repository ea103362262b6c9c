"""The same checkpoint, seed and observation give the same actions (the training-side half, the same loss curve
from two runs with the same seed, is in test_reliability_train.py)."""

from __future__ import annotations

import torch
from lerobot.policies.factory import make_pre_post_processors

from fixtures.configs import make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors


def _stats():
    return {
        "observation.pointcloud": {"min": torch.tensor([-0.5, 0.2, 0.0]), "max": torch.tensor([0.5, 0.9, 0.6])},
        "observation.state": {"min": -torch.ones(9), "max": torch.ones(9)},
        "action": {"min": -torch.ones(4), "max": torch.ones(4)},
    }


def _checkpoint(tmp_path):
    torch.manual_seed(3)
    policy = PocketDP3Policy(make_config())
    with torch.no_grad():  # an EMA that differs from the raw weights, as after training
        for p in policy.ema.parameters():
            p.add_(0.05 * torch.randn_like(p))
    pre, post = make_pocketdp3_pre_post_processors(policy.config, _stats())
    for part in (policy, pre, post):
        part.save_pretrained(tmp_path)
    return tmp_path


def _actions(ckpt, obs: list[dict], seed: int) -> torch.Tensor:
    """A fresh process's view: load the checkpoint, seed, act on a sequence of observations (two chunks)."""
    policy = PocketDP3Policy.from_pretrained(ckpt).eval()
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    torch.manual_seed(seed)
    policy.reset()
    return torch.stack([post(policy.select_action(pre({k: v.clone() for k, v in o.items()}))) for o in obs])


def test_same_checkpoint_seed_and_observation_give_the_same_actions(tmp_path):
    ckpt = _checkpoint(tmp_path)
    g = torch.Generator().manual_seed(0)
    obs = [
        {
            "observation.pointcloud": torch.rand(64, 3, generator=g) * torch.tensor([1.0, 0.7, 0.6])
            + torch.tensor([-0.5, 0.2, 0.0]),
            "observation.state": torch.rand(9, generator=g) * 2 - 1,
        }
        for _ in range(10)
    ]
    a = _actions(ckpt, obs, seed=11)
    b = _actions(ckpt, obs, seed=11)
    assert a.shape == (10, 1, 4)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    # The seed matters (the comparison can fail), and so does the observation.
    assert not torch.equal(a, _actions(ckpt, obs, seed=12))
    assert not torch.equal(a, _actions(ckpt, obs[::-1], seed=11))
