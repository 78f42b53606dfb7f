"""The tiny depth and inpainting set-ups of the training tests, shared with other modules.

``TINY`` is a depth network small enough to compile in seconds; every depth training step of
tests/tasks/test_training.py, through ``fit`` or the command line, is the one of
train/configs/depth_synth_tiny.json (lr 3e-4, head lr x1) over a 2-step schedule
(:func:`depth_tx`) at ``TINY`` with batch 2, so that it is compiled once. The two-device
subprocesses of that module import these too (the repository root on ``PYTHONPATH``).
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from jaxcomp.models.depth import DepthConfig
from jaxcomp.tasks.depth import make_depth_optimizer

__all__ = ["TINY", "STEPS", "LR", "HEAD_LR_MULT", "depth_tx", "depth_batch",
           "write_depth_sequence", "BN_TX_LR", "inpaint_batch", "inpaint_loss"]

TINY = DepthConfig(
    embed_dim=32, depth=1, num_heads=2, mlp_dim=64, pos_grid=2, intermediate_layers=(0, 0, 0, 0),
    features=8, out_channels=(4, 8, 8, 8), head_hidden=4, input_size=28, max_depth=20.0,
)  # fmt: skip
STEPS, LR, HEAD_LR_MULT = 2, 3e-4, 1.0


def depth_tx():
    """The depth optimizer of train/configs/depth_synth_tiny.json over ``STEPS`` steps."""
    return make_depth_optimizer(STEPS, lr=LR, head_lr_mult=HEAD_LR_MULT)


def depth_batch(n=2, seed=0):
    """n random 28x28 frames with a depth that follows their red channel (top rows unknown)."""
    r = np.random.RandomState(seed)
    rgb = r.rand(n, 28, 28, 3).astype(np.float32)
    depth = (1.0 + 8.0 * rgb[..., 0]).astype(np.float32)
    depth[:, :3] = 0.0  # unknown
    return {"rgb": rgb, "depth": depth}


def write_depth_sequence(path, n=3, seed=0):
    """A 28x28 jaxcomp-sequence/1 of the frames of :func:`depth_batch`, for ``train depth``."""
    from jaxcomp.data.sequence import SequenceMeta, SequenceWriter

    K = np.array([[20.0, 0, 13.5], [0, 20.0, 13.5], [0, 0, 1]])
    meta = SequenceMeta(name=path.name, stage="early", rate_hz=10.0, width=28, height=28, K=K,
                        depth_scale=1000.0, depth_range=(0.2, 20.0),
                        T_base_camera=np.eye(4))  # fmt: skip
    b = depth_batch(n, seed)
    with SequenceWriter(path, meta) as w:
        for i in range(n):
            rgb = (b["rgb"][i] * 255).astype(np.uint8)
            w.add_frame(0.1 * i, rgb, b["depth"][i], np.eye(4), 0.5, 0.0)


# ----------------------------------------------------- model state (BatchNorm statistics)

BN_TX_LR = 3e-3


def inpaint_batch(n=2, seed=0):
    """n random 16x16 frames, their render shifted by 2 px with a block of holes."""
    r = np.random.default_rng(seed)
    frame = r.uniform(size=(n, 16, 16, 3)).astype(np.float32)
    holes = np.zeros((n, 16, 16), bool)
    holes[:, 4:10, 5:12] = True
    render = np.where(holes[..., None], 0.0, np.roll(frame, 2, axis=2)).astype(np.float32)
    return {"frame": frame, "render": render, "holes": holes, "target": frame}


def inpaint_loss(params, model_state, batch, rng):
    """L1 of the tiny inpainter in train mode: BatchNorm updates its statistics."""
    from jaxcomp.models.inpaint import apply_inpaint, variant_config

    variables = {"params": params, **model_state}
    out, aux = apply_inpaint(variables, variant_config("tiny"), batch["frame"], batch["render"],
                             batch["holes"], train=True)  # fmt: skip
    loss = jnp.mean(jnp.abs(out - batch["target"]))
    return loss, ({"l1": loss}, {"batch_stats": aux["batch_stats"]})
