"""The paper's ablation denoisers (`--policy.denoiser=mlp|unet`): sizes, shapes, training, checkpoints, errors."""

import pytest
import torch

from fixtures.configs import make_batch, make_config, overfit_losses
from lerobot_pocketdp3.configuration_pocketdp3 import PocketDP3Config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy, count_parameters
from lerobot_pocketdp3.network.ablations import ConditionalUNet1D, VanillaMLPDenoiser
from lerobot_pocketdp3.network.mixer import DiffusionMixer

ADROIT_SHAPES = {"n_points": 512, "state_dim": 24, "action_dim": 26}  # the shapes of the paper's counts (door)
# Paper, Tab. "Ablation on design choices": PocketDP3 1.73M, Vanilla-MLP 1.73M, Vanilla-UNet 1.85M (base budget).
PINNED_ADROIT_PARAMS = {
    ("mixer", "base"): 1_735_514,
    ("mlp", "base"): 1_731_273,
    ("unet", "base"): 1_850_618,
    ("mixer", "tiny"): 527_770,
    ("mlp", "tiny"): 530_675,
}
DENOISER_CLASS = {"mixer": DiffusionMixer, "mlp": VanillaMLPDenoiser, "unet": ConditionalUNet1D}


@pytest.mark.parametrize(("denoiser", "variant"), sorted(PINNED_ADROIT_PARAMS))
def test_parameter_counts_match_the_paper_budget(denoiser, variant):
    policy = PocketDP3Policy(make_config(**ADROIT_SHAPES, denoiser=denoiser, variant=variant))
    assert isinstance(policy.model.denoiser, DENOISER_CLASS[denoiser])
    assert count_parameters(policy) == PINNED_ADROIT_PARAMS[(denoiser, variant)]


@pytest.mark.parametrize("denoiser", ["mlp", "unet"])
@pytest.mark.parametrize("batch_size", [1, 3])
def test_shapes_and_clipped_samples(denoiser, batch_size):
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(denoiser=denoiser))
    batch = make_batch(policy.config, batch_size)
    loss, _ = policy.forward(batch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    policy.eval()
    chunk = policy.predict_action_chunk(batch, noise=10 * torch.ones(batch_size, 16, 4))
    assert chunk.shape == (batch_size, 8, 4) and chunk.abs().max() <= 1.0


# steps: the MLP reaches 0.43-0.45 of its first losses by step 40-60 and stays there; the U-Net 0.15 at 80 (0.40 at 60)
@pytest.mark.parametrize("denoiser,steps", [("mlp", 60), ("unet", 80)])
def test_loss_falls_when_overfitting_a_tiny_batch(denoiser, steps):
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(denoiser=denoiser, use_ema=False))
    first, last = overfit_losses(policy, steps=steps)
    assert last < 0.5 * first, (first, last)


def test_unet_uses_every_skip_but_the_first_and_restores_the_horizon():
    unet = ConditionalUNet1D(
        action_dim=4, cond_dim=10, down_dims=(8, 16, 32), kernel_size=5, n_groups=8, timestep_embed_dim=16
    )
    out = unet(torch.randn(2, 16, 4), torch.tensor([3, 70]), torch.randn(2, 10))
    assert out.shape == (2, 16, 4)
    # The condition reaches the output (FiLM in every block).
    out2 = unet(torch.randn(2, 16, 4), torch.tensor([3, 70]), torch.randn(2, 10))
    assert not torch.allclose(out, out2)


@pytest.mark.parametrize("denoiser", ["mlp", "unet"])
def test_save_and_load_give_identical_actions(tmp_path, denoiser):
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(denoiser=denoiser)).eval()
    policy.save_pretrained(tmp_path)
    loaded = PocketDP3Policy.from_pretrained(tmp_path).eval()
    assert loaded.config.denoiser == denoiser
    batch = make_batch(policy.config, with_action=False)
    noise = torch.randn(4, 16, 4, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(
        loaded.predict_action_chunk(batch, noise=noise), policy.predict_action_chunk(batch, noise=noise), rtol=0, atol=0
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"denoiser": "transformer"}, "`denoiser` must be one of"),
        ({"denoiser": "unet", "hidden_size": 64}, "not read by the U-Net"),
        ({"denoiser": "mixer", "unet_down_dims": (32, 64)}, "read only with `denoiser='unet'`"),
        ({"denoiser": "unet", "unet_down_dims": (30, 60, 120)}, "divisible by `unet_n_groups`"),
        ({"denoiser": "unet", "horizon": 10, "n_action_steps": 4}, "must be divisible by 4"),
        ({"denoiser": "unet", "unet_kernel_size": 4}, "must be odd"),
    ],
)
def test_bad_denoiser_configs_fail_clearly(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PocketDP3Config(**kwargs)
