"""`ddim_variant="legacy"`: diffusers 0.11.1's DDIM step (the one DP3 and the official PocketDP3 code pin).

The reference below is a transcription of that release's ``DDIMScheduler.set_timesteps`` and ``DDIMScheduler.step``
(eta = 0, no ``use_clipped_model_output``), written here from reading it; the installed diffusers is newer and
is not the reference. Its schedule (``alphas_cumprod``, ``final_alpha_cumprod``) is the same in both releases
for the schedules this package uses, so it is read from the policy's scheduler.
"""

import numpy as np
import pytest
import torch

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network.sampler import DDIMStep, ddim_steps, make_noise_scheduler


def timesteps_0_11_1(num_train_timesteps: int, num_inference_steps: int, steps_offset: int) -> list[int]:
    """``set_timesteps``: multiples of the step ratio, last first, plus the offset."""
    ratio = num_train_timesteps // num_inference_steps
    return ((np.arange(0, num_inference_steps) * ratio).round()[::-1].astype(np.int64) + steps_offset).tolist()


def step_0_11_1(scheduler, num_inference_steps: int, model_output, timestep: int, sample):
    """``step`` with eta = 0: formula (12) of the DDIM paper with the release's choice of direction."""
    cfg = scheduler.config
    prev_timestep = timestep - cfg.num_train_timesteps // num_inference_steps
    alpha_prod_t = scheduler.alphas_cumprod[timestep]
    alpha_prod_t_prev = scheduler.alphas_cumprod[prev_timestep] if prev_timestep >= 0 else scheduler.final_alpha_cumprod
    beta_prod_t = 1 - alpha_prod_t
    if cfg.prediction_type == "epsilon":
        pred_original_sample = (sample - beta_prod_t ** (0.5) * model_output) / alpha_prod_t ** (0.5)
    elif cfg.prediction_type == "sample":
        pred_original_sample = model_output  # and model_output stays the direction below
    else:
        raise NotImplementedError(cfg.prediction_type)
    if cfg.clip_sample:
        pred_original_sample = torch.clamp(pred_original_sample, -1, 1)
    std_dev_t = 0.0 * scheduler.alphas_cumprod[timestep] ** 0.5  # eta * variance ** 0.5 with eta = 0
    pred_sample_direction = (1 - alpha_prod_t_prev - std_dev_t**2) ** (0.5) * model_output
    return alpha_prod_t_prev ** (0.5) * pred_original_sample + pred_sample_direction


@pytest.mark.parametrize("prediction_type", ["sample", "epsilon"])
@pytest.mark.parametrize("clip_sample", [True, False])
@pytest.mark.parametrize("steps", [1, 2, 5, 10])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_legacy_step_is_diffusers_0_11_1(prediction_type, clip_sample, steps, dtype):
    cfg = make_config(prediction_type=prediction_type, clip_sample=clip_sample, num_inference_steps=steps)
    scheduler = make_noise_scheduler(cfg)
    legacy = ddim_steps(scheduler, steps, "legacy")
    assert [s.timestep for s in legacy] == timesteps_0_11_1(cfg.num_train_timesteps, steps, cfg.steps_offset)
    g = torch.Generator().manual_seed(steps)
    x = torch.randn(3, 16, 4, generator=g).to(dtype)
    for step in legacy:
        pred = (2 * torch.randn(3, 16, 4, generator=g)).to(dtype)  # some of it outside [-1, 1]: clipped
        want = step_0_11_1(scheduler, steps, pred, step.timestep, x)
        got = step(pred, x)
        assert got.dtype == want.dtype == dtype
        torch.testing.assert_close(got, want, rtol=0, atol=0)
        x = got


@pytest.mark.parametrize("steps", [1, 2, 10])
def test_the_variants_differ_for_sample_prediction_only(steps):
    g = torch.Generator().manual_seed(0)
    x, pred = torch.randn(2, 16, 4, generator=g), torch.randn(2, 16, 4, generator=g)
    for prediction_type, differ in (("sample", True), ("epsilon", False)):
        scheduler = make_noise_scheduler(make_config(prediction_type=prediction_type, num_inference_steps=steps))
        for textbook, legacy in zip(ddim_steps(scheduler, steps), ddim_steps(scheduler, steps, "legacy"), strict=True):
            final = textbook.sqrt_beta_prev == 0  # the last step with set_alpha_to_one: both return x0
            assert torch.equal(textbook(pred, x), legacy(pred, x)) is (not differ or bool(final))


def test_the_policy_samples_with_the_configured_variant():
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(num_inference_steps=5)).eval()
    batch = make_batch(policy.config, 2, with_action=False)
    noise = torch.randn(2, policy.config.horizon, 4, generator=torch.Generator().manual_seed(1))
    textbook = policy.predict_action_chunk(batch, noise=noise)
    policy.config.ddim_variant = "legacy"  # can be changed on a trained policy
    legacy = policy.predict_action_chunk(batch, noise=noise)
    # The legacy loop by hand: the model's prediction, then the transcribed step.
    model = policy.inference_model
    cond = model.encode(batch)
    x = noise
    scheduler = policy.noise_scheduler
    for t in timesteps_0_11_1(100, 5, 0):
        pred = model.denoiser(x, torch.full((2,), t), cond)
        x = step_0_11_1(scheduler, 5, pred, t, x)
    start = policy.config.n_obs_steps - 1
    torch.testing.assert_close(legacy, x[:, start : start + policy.config.n_action_steps], atol=1e-5, rtol=1e-5)
    assert not torch.allclose(legacy, textbook, atol=1e-4)


def test_bad_variants_are_one_error():
    with pytest.raises(ValueError, match="`ddim_variant` must be 'textbook' or 'legacy', got self.ddim_variant='ddpm'"):
        make_config(ddim_variant="ddpm")
    with pytest.raises(ValueError, match="clips to \\[-1, 1\\] only, got self.clip_sample_range=2.0"):
        make_config(ddim_variant="legacy", clip_sample_range=2.0)
    scheduler = make_noise_scheduler(make_config())
    with pytest.raises(ValueError, match="DDIM variant must be one of \\('textbook', 'legacy'\\), got 'x'"):
        DDIMStep(scheduler, 50, 2, "x")
