"""No host syncs in the training step: the NaN/inf checks run on the first batches only (or behind a switch).

A device-to-host sync is what `.item()`, `bool(tensor)` or `if tensor:` do on a GPU; every one of them goes
through ATen's `_local_scalar_dense`. A dispatch mode records the ATen calls of a real training step on the CPU,
so the test sees the syncs a GPU would make without needing one. The step covered is the policy's part of
lerobot-train's `update_policy`: forward, backward and the EMA update (`policy.update()`); lerobot-train itself
reads `loss.item()` and `grad_norm.item()` after every step, which no policy can avoid.
"""

from __future__ import annotations

import pytest
import torch
from torch.utils._python_dispatch import TorchDispatchMode

from fixtures.configs import make_batch, make_config
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network.checks import FINITE_CHECK_TRAINING_BATCHES

SYNC = "aten._local_scalar_dense"


class _Calls(TorchDispatchMode):
    def __init__(self):
        super().__init__()
        self.names: list[str] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.names.append(str(func.overloadpacket._qualified_op_name).replace("::", "."))
        return func(*args, **(kwargs or {}))


def _syncs_per_step(policy: PocketDP3Policy, steps: int) -> list[int]:
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=1e-4)
    out = []
    for i in range(steps):
        batch = make_batch(policy.config, seed=i)
        with _Calls() as calls:
            loss, _ = policy.forward(batch)
            loss.backward()
        # torch's AdamW keeps its step counters on the host unless `capturable`: not a device sync, not ours.
        opt.step()
        opt.zero_grad()
        with _Calls() as update_calls:
            policy.update()  # the EMA, after every optimizer step
        out.append(calls.names.count(SYNC) + update_calls.names.count(SYNC))
    return out


def test_training_step_has_no_host_sync_after_the_first_batches():
    torch.manual_seed(0)
    syncs = _syncs_per_step(PocketDP3Policy(make_config()), FINITE_CHECK_TRAINING_BATCHES + 3)
    assert all(n > 0 for n in syncs[:FINITE_CHECK_TRAINING_BATCHES]), syncs  # the checks ran (and do sync)
    assert syncs[FINITE_CHECK_TRAINING_BATCHES:] == [0, 0, 0], syncs


def test_the_switch_checks_every_step():
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config(check_finite_every_step=True))
    assert all(n > 0 for n in _syncs_per_step(policy, FINITE_CHECK_TRAINING_BATCHES + 2))
    bad = make_batch(policy.config, seed=9)
    bad["observation.state"][1, 0, 2] = float("nan")
    with pytest.raises(ValueError, match="`observation.state` contains 1 NaN or inf"):
        policy.forward(bad)  # a late bad batch is still caught with the switch on


def test_without_the_switch_a_late_nan_batch_is_not_checked_but_inference_always_is():
    torch.manual_seed(0)
    policy = PocketDP3Policy(make_config())
    for i in range(FINITE_CHECK_TRAINING_BATCHES):
        policy.forward(make_batch(policy.config, seed=i))
    late = make_batch(policy.config, seed=5)
    late["observation.pointcloud"][0, 0, 0, 0] = float("nan")
    loss, _ = policy.forward(late)  # unchecked: the loss shows it (lerobot-train logs loss:nan)
    assert torch.isnan(loss)
    policy.eval()
    with pytest.raises(ValueError, match="`observation.pointcloud` contains 1 NaN or inf"):
        policy.select_action(
            {
                "observation.pointcloud": late["observation.pointcloud"][:, 0],
                "observation.state": late["observation.state"][:, 0],
            }
        )


def test_a_fresh_policy_object_checks_its_first_batches_again():
    """After a resume (a new policy object) the first batches are checked again."""
    policy = PocketDP3Policy(make_config())
    bad = make_batch(policy.config)
    bad["action"][0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="`action` contains 1 NaN"):
        policy.forward(bad)


def test_ema_step_host_copy_follows_loaded_state():
    """update() counts EMA steps on the host; loading a state dict (a resume) re-reads the buffer once."""
    torch.manual_seed(0)
    a = PocketDP3Policy(make_config())
    for _ in range(3):
        a.update()
    b = PocketDP3Policy(make_config())
    b.update()  # b's own count: 1
    b.load_state_dict(a.state_dict())
    b.update()
    assert int(b.ema_step) == 4 and b._ema_step_host == 4
    a.update()
    for pa, pb in zip(a.ema.parameters(), b.ema.parameters(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=0, atol=0)  # the same decay at the same step
