"""The benchmark's reference network (benchmarks/reference_pocketdp3.py) computes our function.

For the same weights (loaded through the key map), the reference and lerobot_pocketdp3 give the same
observation condition, the same denoiser output and the same sampled action chunk for the same noise.
"""

import pytest
import torch

from benchmarks.reference_pocketdp3 import (  # noqa: E402
    ReferencePocketDP3,
    convert_state_dict,
    reference_from_policy,
    spec_from_config,
)
from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy  # noqa: E402
from lerobot_pocketdp3.processor_pocketdp3 import make_pocketdp3_pre_post_processors  # noqa: E402

TOL = {"atol": 1e-6, "rtol": 1e-5}
N_POINTS = 128


def _randomise(module: torch.nn.Module, seed: int) -> None:
    """Moves every parameter away from its init (LayerNorm gains and biases too) so a wrong map shows."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in module.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if name.endswith("weight") and p.ndim == 1:  # LayerNorm gain
                p.copy_(1.0 + 0.2 * noise)
            else:
                p.copy_(0.3 * noise / max(1.0, p.shape[-1] ** 0.5) if p.ndim == 2 else 0.1 * noise)


def _policy(variant: str, steps: int = 2) -> PocketDP3Policy:
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(n_points=N_POINTS, variant=variant, num_inference_steps=steps))
    _randomise(policy.model, seed=1)
    _randomise(policy.ema, seed=2)  # the EMA copy differs from the live weights; inference uses it
    return policy.eval()


@pytest.mark.parametrize("variant", ["tiny", "base"])
def test_key_map_covers_every_parameter(variant):
    policy = _policy(variant)
    ref = ReferencePocketDP3(spec_from_config(policy.config))
    converted = convert_state_dict(policy.model.state_dict(), policy.config.num_blocks)
    expected = {k for k in ref.state_dict() if not k.startswith("normalizer.")}
    assert set(converted) == expected
    assert sum(p.numel() for p in ref.parameters()) == sum(p.numel() for p in policy.model.parameters())


@pytest.mark.parametrize("variant", ["tiny", "base"])
def test_same_condition_and_same_denoiser_output(variant):
    policy = _policy(variant)
    ref = reference_from_policy(policy)
    batch = make_batch(policy.config, batch_size=3, seed=3, with_action=False)
    with torch.no_grad():
        cond = policy.ema.encode(batch)
        ref_cond = ref.global_condition(
            {"point_cloud": batch["observation.pointcloud"], "agent_pos": batch["observation.state"]}
        )
        torch.testing.assert_close(ref_cond, cond, **TOL)
        g = torch.Generator().manual_seed(4)
        sample = torch.randn(3, policy.config.horizon, 4, generator=g)
        timesteps = torch.tensor([0, 37, 99])
        torch.testing.assert_close(
            ref.model(sample, timesteps, global_cond=cond), policy.ema.denoiser(sample, timesteps, cond), **TOL
        )


@pytest.mark.parametrize("variant,steps", [("tiny", 1), ("tiny", 2), ("tiny", 10), ("base", 2)])
def test_same_sampled_actions_for_the_same_noise(variant, steps):
    policy = _policy(variant, steps)
    ref = reference_from_policy(policy)
    batch = make_batch(policy.config, batch_size=2, seed=5, with_action=False)
    noise = torch.randn(2, policy.config.horizon, 4, generator=torch.Generator().manual_seed(6))
    ours = policy.predict_action_chunk(batch, noise=noise)
    cond = ref.global_condition(
        {"point_cloud": batch["observation.pointcloud"], "agent_pos": batch["observation.state"]}
    )
    start = policy.config.n_obs_steps - 1
    theirs = ref.conditional_sample(cond, noise=noise)[:, start : start + policy.config.n_action_steps]
    torch.testing.assert_close(theirs, ours, **TOL)


def test_same_unnormalised_actions_end_to_end():
    """Our pre/post processors + policy against the reference's own min-max normaliser, raw inputs."""
    policy = _policy("tiny")
    stats = {
        "observation.pointcloud": {"min": torch.tensor([-0.5, 0.2, 0.0]), "max": torch.tensor([0.5, 0.9, 0.6])},
        "observation.state": {"min": -torch.ones(9) * 0.7, "max": torch.ones(9) * 0.8},
        "action": {"min": -torch.ones(4) * 2.0, "max": torch.ones(4) * 3.0},
    }
    pre, post = make_pocketdp3_pre_post_processors(policy.config, dataset_stats=stats)
    ref = reference_from_policy(policy, dataset_stats=stats)
    raw = make_batch(policy.config, batch_size=2, seed=7, with_action=False)
    noise = torch.randn(2, policy.config.horizon, 4, generator=torch.Generator().manual_seed(8))
    ours = post(policy.predict_action_chunk(pre(dict(raw)), noise=noise))
    theirs = ref.predict_action(
        {"point_cloud": raw["observation.pointcloud"], "agent_pos": raw["observation.state"]}, noise=noise
    )["action"]
    torch.testing.assert_close(theirs, ours, atol=1e-5, rtol=1e-5)
