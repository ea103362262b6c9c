"""The Diffusion Mixer at inference as PocketDP3's C++ operators (``torch.ops.lerobot_pocketdp3.mixer_modulations``
and ``mixer_step``): the PyTorch modulations and step to float rounding for any shape, one error for every bad input,
Meta kernels for compiled programs, and the compiled backend's choice of them (a CPU, float32, no autocast, where they
build)."""

import logging

import pytest
import torch
from torch import nn

from fixtures.configs import make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network import native
from lerobot_pocketdp3.network.mixer import DiffusionMixer


@pytest.fixture(autouse=True, scope="module")
def library():
    """The operators' library, built or found in the cache (DiffusionMixer.denoise's caller loads it)."""
    native.load()


def _mixer(horizon: int, hidden_size: int, num_blocks: int, action_dim: int = 4, seed: int = 0) -> DiffusionMixer:
    config = make_config(
        action_dim=action_dim, horizon=horizon, n_action_steps=2, hidden_size=hidden_size, num_blocks=num_blocks
    )
    torch.manual_seed(seed)
    mixer = DiffusionMixer(config, action_dim, cond_dim=32).eval()
    with torch.no_grad():  # LayerNorms away from their initial identity, so that their weights matter
        for module in mixer.modules():
            if isinstance(module, nn.LayerNorm):
                module.weight.uniform_(-1.5, 1.5)
                module.bias.uniform_(-0.5, 0.5)
    return mixer


def _inputs(mixer: DiffusionMixer, batch: int, horizon: int, seed: int = 1):
    """A sample (B, H, A) and one step's modulation (K, B, 3D)."""
    g = torch.Generator().manual_seed(seed)
    sample = torch.randn(batch, horizon, mixer.input_proj.in_features, generator=g)
    modulation = torch.randn(len(mixer.blocks), batch, 3 * mixer.input_proj.out_features, generator=g)
    return sample, modulation


@pytest.mark.parametrize(
    "horizon,hidden_size,num_blocks",
    [(16, 64, 4), (16, 128, 1), (12, 24, 2), (4, 16, 3), (9, 20, 1)],
    ids=["tiny", "base-width", "column-tails", "under-a-vector", "odd"],
)
@pytest.mark.parametrize("batch", [1, 3])
def test_the_operator_is_the_eager_step(horizon, hidden_size, num_blocks, batch):
    """The same prediction as the PyTorch step to float rounding: PocketDP3's shapes, widths that are no multiple of
    the 16 or 8 columns the products take at once, a horizon under one vector, several chunks."""
    mixer = _mixer(horizon, hidden_size, num_blocks)
    sample, modulation = _inputs(mixer, batch, horizon)
    with torch.inference_mode():
        want = mixer.denoise(sample, modulation)
        got = mixer.denoise(sample, modulation, native=True)
        other = mixer.denoise(sample.flip(1), modulation, native=True)
    assert got.shape == want.shape == (batch, horizon, 4)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(other, want, atol=1e-3)  # the comparison can fail: the chunk's order matters


def test_silu_far_from_zero_is_the_eager_silu():
    """Hidden units driven to +-100 and beyond (where the operator's exp is clamped): SiLU is still x or 0, as in
    PyTorch."""
    mixer = _mixer(16, 32, 2)
    with torch.no_grad():
        for block in mixer.blocks:
            for mlp in (block.temporal_mlp, block.channel_mlp):
                mlp[0].bias.copy_(torch.linspace(-300, 300, mlp[0].bias.numel()))
    sample, modulation = _inputs(mixer, 2, 16)
    with torch.inference_mode():
        want = mixer.denoise(sample, modulation)
        got = mixer.denoise(sample, modulation, native=True)
    # activations in the hundreds, where one float32 ulp is about 3e-5, feed every later sum: 1e-4 absolute
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-4)


def test_bad_input_is_one_error():
    op = native.mixer_step_op()
    mixer = _mixer(16, 32, 2)
    weights, eps = mixer.step_weights()
    weights = [w.detach() for w in weights]
    sample, modulation = _inputs(mixer, 2, 16)
    with pytest.raises(RuntimeError, match="mixer_step needs float32, got Double"):
        op(sample.double(), modulation, weights, eps)
    with pytest.raises(RuntimeError, match=r"modulation must be \(blocks, B, 3 D\) = \(2, 2, 96\)"):
        op(sample, modulation[:1], weights, eps)
    with pytest.raises(RuntimeError, match="the input projection's 2, 12 per block and the output projection's 2"):
        op(sample, modulation, weights[:-1], eps)
    with pytest.raises(RuntimeError, match="eps must hold 2 per block"):
        op(sample, modulation, weights, eps[:1])
    with pytest.raises(RuntimeError, match="block 0's MLP weights do not fit a chunk of horizon 12"):
        op(sample[:, :12], modulation, weights, eps)
    with pytest.raises(RuntimeError, match="block 1's LayerNorms must have 32 weights and biases"):
        op(sample, modulation, [*weights[:15], weights[15][:-1], *weights[16:]], eps)
    with pytest.raises(RuntimeError, match="a block's MLP Linear must be a Linear of 16 inputs"):
        op(sample, modulation, [*weights[:5], weights[5][:-1], *weights[6:]], eps)
    with pytest.raises(RuntimeError, match="output_proj must be a Linear of 32 inputs"):
        op(sample, modulation, [*weights[:-1], weights[-1][:-1]], eps)


@pytest.mark.parametrize("timesteps", [(99,), (99, 49), (80, 40, 3)])
@pytest.mark.parametrize("hidden_size,num_blocks,cond_dim", [(64, 4, 256), (20, 1, 13), (24, 3, 32)])
@pytest.mark.parametrize("batch", [1, 3, 10])
def test_the_modulations_operator_is_the_eager_modulations(timesteps, hidden_size, num_blocks, cond_dim, batch):
    """The same (K, S, B, 3D) modulations as PyTorch's to float rounding: 1 to 3 timesteps, PocketDP3-tiny's shapes,
    widths and condition sizes that are no multiple of the 8 floats a dot product takes at once, rows in pairs and
    not, and a batch of enough rows to spread the blocks over threads."""
    config = make_config(hidden_size=hidden_size, num_blocks=num_blocks)
    torch.manual_seed(0)
    mixer = DiffusionMixer(config, 4, cond_dim).eval()
    cond = torch.randn(batch, cond_dim, generator=torch.Generator().manual_seed(2))
    with torch.inference_mode():
        want = mixer.modulations(timesteps, cond)
        got = mixer.modulations(timesteps, cond, native=True)
        other = mixer.modulations(timesteps, cond.flip(0) + 1, native=True)
    assert got.shape == want.shape == (num_blocks, len(timesteps), batch, 3 * hidden_size)
    torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(other, want, atol=1e-3)


def test_bad_modulations_input_is_one_error():
    op = native.mixer_modulations_op()
    mixer = DiffusionMixer(make_config(hidden_size=32, num_blocks=2), 4, 16)
    weights = [w.detach() for w in mixer.modulation_weights()]
    cond, embeddings = torch.randn(2, 16), torch.randn(2, mixer.timestep_embed_dim)
    with pytest.raises(RuntimeError, match="mixer_modulations needs float32, got Double"):
        op(cond.double(), embeddings, weights)
    with pytest.raises(RuntimeError, match="cond_proj must be a Linear of 15 inputs"):
        op(cond[:, :15], embeddings, weights)
    with pytest.raises(RuntimeError, match="the timestep MLP's 4, the timestep and condition projections' 4 and 4 per"):
        op(cond, embeddings, weights[:-1])
    with pytest.raises(RuntimeError, match="needs float32 CPU weights, got Half"):
        op(cond, embeddings, [weights[0].half(), *weights[1:]])


def test_the_meta_kernels_give_the_shapes():
    """A compiled program traces the operators through their Meta kernels: shapes and dtype, no data."""
    mixer = _mixer(16, 32, 2)
    weights, eps = mixer.step_weights()
    meta = [w.detach().to("meta") for w in weights]
    out = native.mixer_step_op()(torch.empty(3, 16, 4, device="meta"), torch.empty(2, 3, 96, device="meta"), meta, eps)
    assert out.device.type == "meta" and out.shape == (3, 16, 4) and out.dtype == torch.float32
    meta = [w.detach().to("meta") for w in mixer.modulation_weights()]
    cond, embeddings = torch.empty(3, 32, device="meta"), torch.empty(2, mixer.timestep_embed_dim, device="meta")
    out = native.mixer_modulations_op()(cond, embeddings, meta)
    assert out.device.type == "meta" and out.shape == (2, 2, 3, 96) and out.dtype == torch.float32


def test_the_compiled_backend_chooses_it_on_a_cpu_in_float32(monkeypatch, caplog):
    """Compiled, on a CPU, in float32: the operator; eager, under autocast, in bfloat16 weights or with an ablation
    denoiser: the PyTorch steps. Where it cannot be built: one warning, and the Inductor steps."""
    compiled = PocketDP3Policy(make_config(inference_backend="compile"))
    sampler, model = compiled._sampler, compiled.inference_model
    x = torch.zeros(1, compiled.config.horizon, 4)
    assert sampler.native_mixer(model, x)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not sampler.native_mixer(model, x)
    assert not sampler.native_mixer(model.to(torch.bfloat16), x)
    eager = PocketDP3Policy(make_config())
    assert not eager._sampler.native_mixer(eager.inference_model, x)
    unet = PocketDP3Policy(make_config(inference_backend="compile", denoiser="unet"))
    assert not unet._sampler.native_mixer(unet.inference_model, x)

    def fail():
        raise native.NativeBuildError("no C++ compiler found (test)")

    monkeypatch.setattr(native, "mixer_step_op", fail)
    native.diffusion_mixer_available.cache_clear()
    try:
        model = model.float()
        with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.network.native"):
            assert not sampler.native_mixer(model, x) and not sampler.native_mixer(model, x)
        warnings = [r for r in caplog.records if "Diffusion Mixer's steps as Inductor code" in r.getMessage()]
        assert len(warnings) == 1
    finally:
        native.diffusion_mixer_available.cache_clear()
