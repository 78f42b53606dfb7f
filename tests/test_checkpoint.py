"""jaxcomp.checkpoint: converted checkpoints, training workdirs, and clear errors."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxcomp.checkpoint import load_checkpoint, load_depth_model, save_checkpoint
from jaxcomp.errors import CheckpointError
from jaxcomp.models.depth import DepthConfig

TREE = {"encoder": {"w": np.arange(6, dtype=np.float32).reshape(2, 3)},
        "head": {"b": np.ones(4, np.float32)}}  # fmt: skip


def test_save_load_roundtrip(tmp_path):
    config = DepthConfig(embed_dim=32, depth=4, num_heads=2, mlp_dim=64,
                         intermediate_layers=(0, 1, 2, 3))  # fmt: skip
    cfg = {"kind": "depth", "model": config.to_dict(), "source": {"file": "x"}}
    save_checkpoint(tmp_path / "ck", TREE, cfg)
    params, got = load_checkpoint(tmp_path / "ck")
    assert got == cfg
    jax.tree.map(np.testing.assert_array_equal, params, TREE)
    params, config2 = load_depth_model(tmp_path / "ck")
    assert config2 == config and hash(config2) == hash(config)
    # Overwriting replaces atomically and leaves no temp dirs behind.
    save_checkpoint(tmp_path / "ck", jax.tree.map(lambda a: a + 1, TREE), cfg)
    params, _ = load_checkpoint(tmp_path / "ck")
    np.testing.assert_array_equal(params["head"]["b"], 2 * np.ones(4))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ck"]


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
