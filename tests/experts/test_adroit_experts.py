"""The shipped DAPG experts: pickle-free files, the loader's arithmetic, missing-file errors."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from lerobot_pocketdp3.envs.adroit_tasks import TASKS
from lerobot_pocketdp3.experts import ADROIT_EXPERT_DIR, DapgExpert, MissingExpertError, load_dapg_expert


@pytest.mark.parametrize("task", sorted(TASKS))
def test_expert_files_load_without_pickle(task):
    path = ADROIT_EXPERT_DIR / TASKS[task].expert_file
    # Every member is a plain array: np.load refuses object arrays when allow_pickle=False, and an .npy member
    # holding pickled objects would carry the object dtype in its header.
    with zipfile.ZipFile(path) as z:
        for name in z.namelist():
            header = z.open(name).read(128)
            assert b"'O'" not in header and b"|O" not in header, name
    expert = load_dapg_expert(path)
    assert expert.obs_dim == TASKS[task].expert_obs_dim and expert.action_dim == TASKS[task].action_dim
    rng = np.random.default_rng(0)
    action = expert.get_action(rng.normal(size=expert.obs_dim))
    assert action.shape == (expert.action_dim,) and action.dtype == np.float32
    assert np.all(np.abs(action) <= 1.0)
    with pytest.raises(ValueError, match=rf"observation of shape \({expert.obs_dim},\)"):
        expert.get_action(np.zeros(3))


def test_license_and_notice_are_shipped():
    assert "Apache License" in (ADROIT_EXPERT_DIR / "LICENSE").read_text()
    assert "aravindr93/hand_dapg" in (ADROIT_EXPERT_DIR / "NOTICE").read_text()


def test_forward_pass_is_mjrls_tanh_mlp():
    # A 2-layer network small enough to check by hand: a = clip(s * (W1 tanh(W0 x' + b0) + b1) + t).
    expert = DapgExpert(
        in_shift=np.array([1.0, 0.0]),
        in_scale=np.array([2.0, 1.0]),
        out_shift=np.array([0.1]),
        out_scale=np.array([0.5]),
        weights=(np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([[1.0, -1.0]])),
        biases=(np.zeros(2), np.array([0.2])),
    )
    x = np.array([3.0, 0.5])
    hidden = np.tanh(np.array([(3.0 - 1.0) / (2.0 + 1e-8), 0.5]))
    want = 0.5 * (hidden[0] - hidden[1] + 0.2) + 0.1
    np.testing.assert_allclose(expert.get_action(x), [want], rtol=1e-6)
    big = DapgExpert(**{**expert.__dict__, "out_shift": np.array([5.0])})
    assert big.get_action(x)[0] == 1.0  # clipped to the action space


def test_missing_expert_file_is_a_clear_error(tmp_path):
    with pytest.raises(MissingExpertError, match=r"expert file .*door\.npz not found.*convert_dapg_experts"):
        load_dapg_expert(tmp_path / "door.npz")


def test_missing_expert_surfaces_from_the_env(monkeypatch, tmp_path):
    import lerobot_pocketdp3.experts as experts
    from lerobot_pocketdp3.envs import AdroitPointCloudEnv

    monkeypatch.setattr(experts, "ADROIT_EXPERT_DIR", tmp_path)  # a package install without its data files
    with pytest.raises(MissingExpertError, match="hammer.npz not found"):
        AdroitPointCloudEnv("hammer").make_expert()
