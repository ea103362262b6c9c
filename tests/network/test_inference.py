"""`inference_backend="compile"`: torch.compile of the observation-to-actions path gives the eager actions."""

import dataclasses

import pytest
import torch

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy


@pytest.fixture(scope="module")
def policies():
    """The same weights twice: eager and compiled (one compile per batch shape, about 20-60 s on a CPU)."""
    torch.manual_seed(0)
    eager = PocketDP3Policy(make_config()).eval()
    compiled = PocketDP3Policy(dataclasses.replace(eager.config, inference_backend="compile")).eval()
    compiled.load_state_dict(eager.state_dict())
    return eager, compiled


@pytest.mark.slow
def test_same_noise_gives_the_eager_actions(policies):
    eager, compiled = policies
    batch = make_batch(eager.config, batch_size=2, with_action=False)
    noise = torch.randn(2, eager.config.horizon, 4, generator=torch.Generator().manual_seed(1))
    want = eager.predict_action_chunk(batch, noise=noise)
    got = compiled.predict_action_chunk(batch, noise=noise)
    assert got.shape == want.shape == (2, eager.config.n_action_steps, 4)
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # the compiled program is reused, and a generator pins the noise as in the eager path
    got = compiled.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    want = eager.predict_action_chunk(batch, generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-5)
    # another observation moves the actions: the comparison above can fail
    other = make_batch(eager.config, batch_size=2, seed=5, with_action=False)
    assert not torch.allclose(compiled.predict_action_chunk(other, noise=noise), want, atol=1e-3)


@pytest.mark.slow
def test_the_legacy_ddim_step_runs_compiled(policies):
    """`ddim_variant="legacy"` set on both policies: the compiled program takes the new steps (recompiled), and
    gives the eager legacy actions, which are not the textbook ones."""
    eager, compiled = policies
    batch = make_batch(eager.config, batch_size=2, with_action=False)
    noise = torch.randn(2, eager.config.horizon, 4, generator=torch.Generator().manual_seed(2))
    textbook = eager.predict_action_chunk(batch, noise=noise)
    try:
        eager.config.ddim_variant = compiled.config.ddim_variant = "legacy"
        want = eager.predict_action_chunk(batch, noise=noise)
        torch.testing.assert_close(compiled.predict_action_chunk(batch, noise=noise), want, atol=1e-5, rtol=1e-5)
        assert not torch.allclose(want, textbook, atol=1e-4)
    finally:
        eager.config.ddim_variant = compiled.config.ddim_variant = "textbook"
    torch.testing.assert_close(compiled.predict_action_chunk(batch, noise=noise), textbook, atol=1e-5, rtol=1e-5)


@pytest.mark.slow
def test_select_action_runs_compiled_and_checks_noise_shape(policies):
    """An episode of select_action calls: the compiled programs (history encoded as it arrives, the first chunk
    from the features alone, the chunk step) give the eager actions; the first chunk compiles every program the
    episode runs, so no later step compiles."""
    eager, compiled = policies
    cfg = eager.config
    g = torch.Generator().manual_seed(4)
    episode = [
        {k: torch.rand(2, *ft.shape, generator=g) * 2 - 1 for k, ft in cfg.input_features.items()}
        for _ in range(2 * cfg.n_action_steps + 1)
    ]
    eager.reset()
    compiled.reset()
    for t, step in enumerate(episode):
        noise = torch.randn(2, cfg.horizon, 4, generator=torch.Generator().manual_seed(t))
        torch.testing.assert_close(
            compiled.select_action(step, noise=noise), eager.select_action(step, noise=noise), atol=1e-5, rtol=1e-5
        )
        if t == 0:  # (the module's earlier tests may have compiled `act` too)
            programs = set(compiled._sampler._compiled)
            assert {"encode_frame", "denoise_from", "act_with_history"} <= {name for _, name in programs}
            graphs = torch._dynamo.utils.counters["stats"]["unique_graphs"]
    assert set(compiled._sampler._compiled) == programs
    assert torch._dynamo.utils.counters["stats"]["unique_graphs"] == graphs
    compiled.reset()
    with pytest.raises(ValueError, match="`noise` must have shape"):
        compiled.predict_action_chunk(
            make_batch(eager.config, batch_size=2, with_action=False), noise=torch.zeros(1, 3, 4)
        )


@pytest.mark.slow
def test_changed_weights_are_seen_by_the_compiled_program(policies):
    """Weights loaded into a compiled policy, or changed in place as an optimizer step does, give the new weights'
    actions: the program reads the weights, they are not constants baked into it."""
    eager, compiled = policies
    compiled.reset()  # empty observation queues: the batch below is what both policies see
    batch = make_batch(eager.config, batch_size=2, with_action=False)
    noise = torch.randn(2, eager.config.horizon, 4, generator=torch.Generator().manual_seed(2))
    before = compiled.predict_action_chunk(batch, noise=noise)
    torch.manual_seed(7)
    other = PocketDP3Policy(eager.config).eval()
    compiled.load_state_dict(other.state_dict())
    got = compiled.predict_action_chunk(batch, noise=noise)
    torch.testing.assert_close(got, other.predict_action_chunk(batch, noise=noise), atol=1e-5, rtol=1e-5)
    assert not torch.allclose(got, before, atol=1e-3)
    with torch.no_grad():  # an in-place update, as an optimizer step does
        next(compiled.inference_model.parameters()).add_(0.5)
        next(other.inference_model.parameters()).add_(0.5)
    torch.testing.assert_close(
        compiled.predict_action_chunk(batch, noise=noise),
        other.predict_action_chunk(batch, noise=noise),
        atol=1e-5,
        rtol=1e-5,
    )
    compiled.load_state_dict(eager.state_dict())


@pytest.mark.parametrize(
    "setting,choices",
    [
        ("inference_backend", "'eager' or 'compile'"),
        ("pointnet_winner_search", "'auto', 'eager', 'compile' or 'fused'"),
    ],
)
def test_unknown_backend_is_one_error(setting, choices):
    with pytest.raises(ValueError, match=f"`{setting}` must be {choices}, got self.{setting}='onnx'"):
        make_config(**{setting: "onnx"})


@pytest.mark.slow
@pytest.mark.parametrize("setting", ["inference_backend", "pointnet_winner_search"])
def test_no_compiler_is_one_clear_error(setting):
    """What a machine without a C++ compiler gets from either compiled path (inference; the training step's winner
    search): one error that names the eager fallback."""
    import torch._inductor.config as inductor_config

    torch._dynamo.reset()
    policy = PocketDP3Policy(make_config(n_points=32, **{setting: "compile"}))
    with inductor_config.patch({"cpp.cxx": ("/nonexistent/bin/g++",), "fx_graph_cache": False}):
        with pytest.raises(RuntimeError, match=f"could not compile for cpu.*--policy.{setting}=eager"):
            if setting == "inference_backend":
                policy.eval().predict_action_chunk(make_batch(policy.config, batch_size=1, with_action=False))
            else:
                policy.train().forward(make_batch(policy.config, batch_size=2))
    torch._dynamo.reset()
