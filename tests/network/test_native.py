"""The fused winner search (`pointnet_winner_search="fused"`, the default's float32 path on a CPU): the C++ operator
of `lerobot_pocketdp3.network.native` finds the eager search's winners and keeps what the backward needs at them; the
library's build is cached, leaves nothing behind when it fails, and a machine where it cannot be built gets one
warning (the default) or one error naming the eager search (asked for by name). The library's farthest point sampling
is tested with the point pipeline (tests/test_pointcloud.py)."""

import logging

import pytest
import torch
from torch import nn

from fixtures.configs import make_batch, make_config
from fixtures.winners import pool_through_winners
from lerobot_pocketdp3.modeling_pocketdp3 import PocketDP3Policy
from lerobot_pocketdp3.network import native
from lerobot_pocketdp3.network.encoder import PointCloudEncoder

FIELDS_EXACT = ("positive", "winners", "slots")
FIELDS_CLOSE = ("maxima", "last_normalized", "last_rstd")


def _encoder(hidden_dims, search, seed=0) -> PointCloudEncoder:
    torch.manual_seed(seed)
    enc = PointCloudEncoder(3, hidden_dims, 16, winner_search=search)
    with torch.no_grad():  # LayerNorms away from their initial identity, so that their weights matter
        for module in enc.point_mlp:
            if isinstance(module, nn.LayerNorm):
                module.weight.uniform_(-1.5, 1.5)
                module.bias.uniform_(-0.5, 0.5)
    return enc


def _searches(enc, points, **kwargs):
    enc.winner_search = "fused"
    fused = enc._winners_no_grad(points, **kwargs)
    enc.winner_search = "eager"
    eager = enc._winners_no_grad(points, **kwargs)
    return fused, eager


@pytest.mark.parametrize("hidden_dims", [(32,), (16, 32), (16, 24, 40)])
@pytest.mark.parametrize("batch,n_points", [(1, 50), (3, 300), (10, 64)])
@pytest.mark.parametrize("keep_pre_norm,bucket", [(True, 1), (True, 7), (False, 16)])
def test_fused_search_is_the_eager_search(hidden_dims, batch, n_points, keep_pre_norm, bucket):
    """The same winners, slots and positive channels as the eager search (exactly), and the same maxima, normalized
    inputs, 1 / std and kept Linear outputs to float rounding: 1 to 3 layers, fewer clouds than threads, points not
    a multiple of anything, the winners padded to a bucket (copies of the first) or not."""
    enc = _encoder(hidden_dims, "fused")
    points = torch.randn(batch, n_points, 3) * 2
    points[:, n_points // 2] = points[:, 1]  # a tie at every cloud: the first of the two wins
    fused, eager = _searches(enc, points, keep_pre_norm=keep_pre_norm, bucket=bucket)
    for field in FIELDS_EXACT:
        assert torch.equal(getattr(fused, field), getattr(eager, field)), field
    assert fused.winners.numel() % bucket == 0
    for field in FIELDS_CLOSE:
        torch.testing.assert_close(getattr(fused, field), getattr(eager, field), rtol=1e-5, atol=1e-5, msg=field)
    assert len(fused.pre_norm) == len(eager.pre_norm) == (len(hidden_dims) - 1 if keep_pre_norm else 0)
    for got, want in zip(fused.pre_norm, eager.pre_norm, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    assert fused.positive.any() and not fused.positive.all()  # both kinds of channel were checked


def test_fused_search_with_no_positive_channel_has_no_winners():
    """Every channel <= 0 (a LayerNorm shift far below its scale): no winners and no kept rows, as in the eager
    search, and the pool is zero."""
    enc = _encoder((16, 32), "fused")
    with torch.no_grad():
        enc.point_mlp[-2].weight.fill_(0.1)
        enc.point_mlp[-2].bias.fill_(-10.0)
    fused, eager = _searches(enc, torch.randn(4, 40, 3), keep_pre_norm=True, bucket=8)
    assert fused.winners.numel() == eager.winners.numel() == 0
    assert not fused.positive.any() and all(t.shape[0] == 0 for t in fused.pre_norm)


def test_fused_search_bad_input_is_one_error():
    op = native.winner_search_op()
    enc = _encoder((16, 32), "fused")
    params = [p.detach() for p in enc.point_mlp.parameters()]
    with pytest.raises(RuntimeError, match="takes float32 CPU points"):
        op(torch.randn(2, 8, 3, dtype=torch.float64), params, [1e-5, 1e-5], True, 1)
    with pytest.raises(RuntimeError, match="4 parameters and one eps per layer"):
        op(torch.randn(2, 8, 3), params[:3], [1e-5], True, 1)
    with pytest.raises(RuntimeError, match=r"layer 1: a float32 CPU weight \(C_l, 16\) expected"):
        op(torch.randn(2, 8, 3), [*params[:4], params[4][:, :8], *params[5:]], [1e-5, 1e-5], True, 1)


def test_auto_is_fused_in_float32_and_eager_otherwise():
    """The default resolves to the fused search in plain float32 and to the eager one under autocast, in another
    dtype; "fused" asked for by name under autocast is one error that names the settings that work there."""
    enc = _encoder((16, 32), "auto")
    points = torch.randn(2, 8, 3)
    assert enc._search_kind(points) == "fused"
    assert enc._search_kind(points.double()) == "eager"
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert enc._search_kind(points) == "eager"
        enc.winner_search = "fused"
        with pytest.raises(ValueError, match="'fused' runs the search in float32 without autocast.*=auto or eager"):
            enc._search_kind(points)
    assert PocketDP3Policy(make_config()).model.obs_encoder.pointcloud.winner_search == "auto"


def test_a_failed_build_leaves_nothing_behind(tmp_path, monkeypatch):
    """A compiler that fails: one NativeBuildError with its exit status, and no library or temporary file in the
    cache (the lock file aside; a killed build's temporary file is removed too). No compiler at all: one error that
    says so."""
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    (tmp_path / "lerobot_pocketdp3").mkdir()
    (tmp_path / "lerobot_pocketdp3" / "killed.so.tmp").write_bytes(b"half")  # what a killed build leaves
    (tmp_path / "lerobot_pocketdp3" / "killed.build").mkdir()
    (tmp_path / "lerobot_pocketdp3" / "killed.build" / "winner_search.o").write_bytes(b"half")
    with pytest.raises(native.NativeBuildError, match="failed to build winner_search.cpp"):
        native.build("false")  # /usr/bin/false: exits 1
    assert sorted(p.name for p in (tmp_path / "lerobot_pocketdp3").iterdir()) == [".lock"]
    monkeypatch.setenv("CXX", "no-such-compiler")
    with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler found"):
        native.build()


def test_the_build_is_cached_under_the_source_and_torch(tmp_path, monkeypatch):
    """The library's name follows the sources and torch: the same inputs name the same file, another version of
    either source another one (so an upgrade builds anew)."""
    cxx = native.compiler()
    first = native._library_path(cxx)
    assert first == native._library_path(cxx) and first.parent == native.cache_dir()
    assert torch.backends.cpu.get_cpu_capability().lower() in first.name
    for i, source in enumerate(native.SOURCES):
        changed = tmp_path / source.name
        changed.write_text(source.read_text() + "\n// changed\n")
        sources = list(native.SOURCES)
        sources[i] = changed
        monkeypatch.setattr(native, "SOURCES", tuple(sources))
        assert native._library_path(cxx) != first
        monkeypatch.undo()


@pytest.fixture
def unbuildable(monkeypatch):
    """This process as on a machine without a C++ compiler (the operator fails as a failed build makes it fail)."""

    def fail():
        raise native.NativeBuildError("no C++ compiler found (test)")

    monkeypatch.setattr(native, "winner_search_op", fail)
    native.winner_search_available.cache_clear()
    yield
    native.winner_search_available.cache_clear()


def test_without_a_compiler_the_default_trains_eager_with_one_warning(unbuildable, caplog):
    policy = PocketDP3Policy(make_config(n_points=32)).train()
    with caplog.at_level(logging.WARNING, logger="lerobot_pocketdp3.network.native"):
        for seed in range(2):
            loss, _ = policy.forward(make_batch(policy.config, batch_size=2, seed=seed))
            loss.backward()
    warnings = [r for r in caplog.records if "could not build its C++ winner search" in r.getMessage()]
    assert len(warnings) == 1 and "pointnet_winner_search=eager" in warnings[0].getMessage()
    assert torch.isfinite(loss)


def test_without_a_compiler_fused_by_name_is_one_error(unbuildable):
    policy = PocketDP3Policy(make_config(n_points=32, pointnet_winner_search="fused")).train()
    with pytest.raises(RuntimeError, match="'fused' could not build its C\\+\\+ operator.*=eager"):
        policy.forward(make_batch(policy.config, batch_size=2))


@pytest.mark.parametrize("hidden_dims", [(24,), (16, 24), (16, 32, 24)])
@pytest.mark.parametrize("tile_rows", [512, 7])
def test_fused_backward_is_the_eager_backward(hidden_dims, tile_rows, monkeypatch):
    """The winners' backward through the C++ operator gives the eager backward's gradients (float32, to 1e-5): one
    layer (no input gradient), two and three; tiles of 512 rows (one here) and of 7 (many, the last one short, their
    sums added up over threads); channels with no winner."""
    from lerobot_pocketdp3.network import encoder as encoder_module

    monkeypatch.setattr(encoder_module, "FUSED_BACKWARD_TILE_ROWS", tile_rows)
    enc = _encoder(hidden_dims, "fused")
    with torch.no_grad():
        enc.point_mlp[-2].bias[:3] = -10.0  # three channels negative at every point: no winner, no gradient
    points = torch.randn(6, 40, 3)
    found = enc._winners_no_grad(points, keep_pre_norm=True, bucket=16)
    assert not found.positive[:, :3].any() and found.positive[:, 3:].any()
    params = list(enc.point_mlp.parameters())
    upstream = torch.randn(found.maxima.shape)
    grads = {
        fused: torch.autograd.grad(pool_through_winners(enc, points, found, fused), params, upstream)
        for fused in (False, True)
    }
    for (name, _), got, want in zip(enc.point_mlp.named_parameters(), grads[True], grads[False], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5 * float(want.norm()), msg=name)
