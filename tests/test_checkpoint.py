"""jaxcomp.checkpoint: converted checkpoints, training workdirs, and clear errors."""

from __future__ import annotations

import json
import os
import stat

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.checkpoint import load_checkpoint, save_checkpoint
from jaxcomp.errors import CheckpointError, JaxcompError
from jaxcomp.models.depth import DepthConfig, init_depth_params, load_depth_model

TREE = {"encoder": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)},
        "head": {"b": np.ones(4, np.float32)}}  # fmt: skip


SMALL = DepthConfig(embed_dim=32, depth=4, num_heads=2, mlp_dim=64, features=8,
                    out_channels=(4, 8, 8, 8), head_hidden=4,
                    intermediate_layers=(0, 1, 2, 3))  # fmt: skip


def test_save_load_roundtrip(tmp_path):
    cfg = {"kind": "depth", "model": SMALL.to_dict(), "source": {"file": "x"}}
    save_checkpoint(tmp_path / "ck", TREE, cfg)
    params, got = load_checkpoint(tmp_path / "ck")
    assert got == cfg
    jax.tree.map(np.testing.assert_array_equal, params, TREE)
    # Overwriting replaces atomically and leaves no temp dirs behind.
    save_checkpoint(tmp_path / "ck", jax.tree.map(lambda a: a + 1, TREE), cfg)
    params, _ = load_checkpoint(tmp_path / "ck")
    np.testing.assert_array_equal(params["head"]["b"], 2 * np.ones(4))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    real = init_depth_params(SMALL, 0)
    save_checkpoint(tmp_path / "ck", real, cfg)
    params, config2 = load_depth_model(tmp_path / "ck")
    assert config2 == SMALL and hash(config2) == hash(SMALL)
    jax.tree.map(np.testing.assert_array_equal, params, real)


def test_checkpoints_get_the_usual_permissions_and_fail_whole(tmp_path, monkeypatch):
    old = os.umask(0o022)
    try:
        save_checkpoint(tmp_path / "ck", TREE, {"kind": "depth"})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "ck").stat().st_mode) == 0o755  # not mkdtemp's 0700
    assert stat.S_IMODE((tmp_path / "ck" / "config.json").stat().st_mode) == 0o644
    before = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    # A save that fails part way (here: the config cannot be serialised) leaves the previous
    # checkpoint as it was and no temporary folder.
    with pytest.raises(TypeError):
        save_checkpoint(tmp_path / "ck", TREE, {"kind": "depth", "bad": object()})
    after = {p.relative_to(tmp_path): p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before and sorted(p.name for p in tmp_path.iterdir()) == ["ck"]
    # A folder of other files is never swept away by a checkpoint written over it.
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    with pytest.raises(JaxcompError, match="folder of other files"):
        save_checkpoint(tmp_path / "mine", TREE, {"kind": "depth"})
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep"


def test_workdir_latest_step(tmp_path):
    import orbax.checkpoint as ocp

    (tmp_path / "config.json").write_text(json.dumps({"kind": "depth", "model": {}}))
    mgr = ocp.CheckpointManager(tmp_path / "checkpoints")
    for step in (1, 5):
        state = {"step": jnp.asarray(step), "params": jax.tree.map(lambda a, s=step: a * s, TREE),
                 "opt_state": {"mu": jnp.zeros(2)}}  # fmt: skip
        mgr.save(step, args=ocp.args.Composite(state=ocp.args.StandardSave(state)))
    mgr.wait_until_finished()
    mgr.close()
    params, cfg = load_checkpoint(tmp_path)
    assert cfg["step"] == 5
    np.testing.assert_array_equal(params["encoder"]["w"], 5 * TREE["encoder"]["w"])


def test_errors_name_the_path(tmp_path):
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing")
    (tmp_path / "file.pth").write_bytes(b"x")
    with pytest.raises(CheckpointError, match="is a file"):
        load_checkpoint(tmp_path / "file.pth")
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="config.json: missing"):
        load_checkpoint(tmp_path / "empty")
    (tmp_path / "empty" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="invalid JSON"):
        load_checkpoint(tmp_path / "empty")
    (tmp_path / "empty" / "config.json").write_text('{"kind": "depth"}')
    with pytest.raises(CheckpointError, match="neither params/"):
        load_checkpoint(tmp_path / "empty")
    save_checkpoint(tmp_path / "other", TREE, {"kind": "inpaint"})
    with pytest.raises(CheckpointError, match="not a depth model"):
        load_depth_model(tmp_path / "other")
    # Parameters that are not the model's (names or shapes) are refused with one line.
    cfg = {"kind": "depth", "model": SMALL.to_dict()}
    save_checkpoint(tmp_path / "fake", TREE, cfg)
    with pytest.raises(CheckpointError, match=r"do not match its model config .* e\.g\. "
                                              r"encoder/\S+ missing"):
        load_depth_model(tmp_path / "fake")
    real = init_depth_params(SMALL, 0)
    real["head"]["output_conv1"]["bias"] = np.zeros(3, np.float32)
    save_checkpoint(tmp_path / "shape", real, cfg)
    with pytest.raises(CheckpointError, match=r"head/output_conv1/bias has shape \(3,\), "
                                              r"expected \(4,\)") as e:
        load_depth_model(tmp_path / "shape")
    assert "\n" not in str(e.value)
    (tmp_path / "shape" / "config.json").write_text('{"kind": "depth", "model": {"depth": "x"}}')
    with pytest.raises(CheckpointError, match="invalid depth model config"):
        load_depth_model(tmp_path / "shape")
