"""Metric depth finetuning entry point: the same as ``jaxcomp train depth``.

    python train/train_depth.py --data data/synth-train --init ckpt/dav2_vits --out runs/depth

Multi-host: run this on every host with JAX_COORDINATOR_ADDRESS=<host0>:<port>,
JAX_NUM_PROCESSES=<n> and JAX_PROCESS_ID=<rank> set (or under SLURM / Open MPI); see
``jaxcomp.training``.
"""

from __future__ import annotations

import sys

from jaxcomp.cli import main

if __name__ == "__main__":
    sys.exit(main(["train", "depth", *sys.argv[1:]]))
