"""Checkpoints saved by earlier code load through `PocketDP3Policy.from_pretrained` and give the same actions.

tests/fixtures/checkpoints/<denoiser>/ holds a small policy saved with `save_pretrained` by the code before the
network moved into `lerobot_pocketdp3.network` (its state dict names the denoiser `mixer`, whatever it is), with a
fixed observation batch, fixed initial noise and the actions that code computed for them
(tools/make_checkpoint_fixture.py wrote them). The actions are compared to atol 1e-6 rather than exactly: they were
computed with this machine's CPU kernels, and another CPU's matrix kernels may round differently in the last bits;
a lost or misplaced weight changes them by orders of magnitude more.
"""

from pathlib import Path

import numpy as np
import pytest
import safetensors.torch
import torch

from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network.model import PocketDP3Model

FIXTURES = Path(__file__).parent / "fixtures" / "checkpoints"
DENOISERS = ("mixer", "mlp", "unet")
TOL = {"rtol": 0.0, "atol": 1e-6}


def load(denoiser: str) -> tuple[PocketDP3Policy, dict[str, torch.Tensor]]:
    policy = PocketDP3Policy.from_pretrained(FIXTURES / denoiser)
    data = np.load(FIXTURES / denoiser / "inputs_outputs.npz")
    return policy.eval(), {k: torch.from_numpy(data[k]) for k in data.files}


@pytest.mark.parametrize("denoiser", DENOISERS)
def test_saved_checkpoint_gives_the_saved_chunk(denoiser):
    policy, data = load(denoiser)
    assert policy.config.denoiser == denoiser
    batch = {"observation.pointcloud": data["pointcloud"], "observation.state": data["state"]}
    chunk = policy.predict_action_chunk(batch, noise=data["noise"])
    torch.testing.assert_close(chunk, data["chunk"], **TOL)


@pytest.mark.parametrize("denoiser", DENOISERS)
def test_saved_checkpoint_gives_the_saved_episode_actions(denoiser):
    policy, data = load(denoiser)
    policy.reset()
    actions = torch.stack(
        [
            policy.select_action({"observation.pointcloud": pc, "observation.state": s}, noise=data["noise"])
            for pc, s in zip(data["episode_pointcloud"], data["episode_state"], strict=True)
        ]
    )
    torch.testing.assert_close(actions, data["episode_actions"], **TOL)


@pytest.mark.parametrize("denoiser", DENOISERS)
def test_state_dict_keys_round_trip(denoiser, tmp_path):
    saved = safetensors.torch.load_file(FIXTURES / denoiser / "model.safetensors")
    assert any(".mixer." in k for k in saved), "the fixture holds the old names"
    policy, _ = load(denoiser)
    state = policy.state_dict()
    # Every old name maps to exactly one new one, with the saved tensor.
    renamed = {k.replace(".mixer.", ".denoiser."): v for k, v in saved.items()}
    assert set(renamed) == set(state)
    for key, value in renamed.items():
        assert torch.equal(state[key], value), key
    # The new code saves the new names, and loads them back to the same tensors.
    policy.save_pretrained(tmp_path)
    resaved = safetensors.torch.load_file(tmp_path / "model.safetensors")
    assert set(resaved) == set(state) and not any(".mixer." in k for k in resaved)
    reloaded = PocketDP3Policy.from_pretrained(tmp_path).state_dict()
    assert all(torch.equal(reloaded[k], v) for k, v in state.items())


def test_model_alone_loads_old_names():
    """The rename is the model's own load hook: a bare `PocketDP3Model` takes an old state dict too."""
    policy, _ = load("mixer")
    saved = safetensors.torch.load_file(FIXTURES / "mixer" / "model.safetensors")
    old = {k.removeprefix("model."): v for k, v in saved.items() if k.startswith("model.")}
    model = PocketDP3Model(policy.config)
    model.load_state_dict(old)  # strict
    assert torch.equal(model.denoiser.output_proj.weight, policy.model.denoiser.output_proj.weight)


def test_a_checkpoint_with_old_and_new_names_is_refused():
    """Both names of one tensor in one checkpoint are ambiguous: refused with one error naming the key."""
    policy, _ = load("mixer")
    state = policy.state_dict()
    state["model.mixer.output_proj.bias"] = state["model.denoiser.output_proj.bias"].clone()
    with pytest.raises(ValueError, match="both"):
        policy.load_state_dict(state)
