"""Random training batches of (rgb, depth) frames from jaxcomp-sequence/1 directories."""

from __future__ import annotations

import os
from collections.abc import Sequence as SequenceT

import cv2
import numpy as np

from jaxcomp.data import load_sequence, resolve_sequences
from jaxcomp.errors import JaxcompError

__all__ = ["FrameSampler"]


class FrameSampler:
    """Random (rgb, depth) training batches from sequences, a pure function of (seed, step).

    Every frame of every sequence is equally likely; each drawn frame is flipped left-right with
    probability 0.5 (``flip``). Frames of sequences whose image size differs from the first
    sequence's are resized to it (rgb: area, depth: nearest, so no depth is invented at edges).
    Decoded frames are cached in memory up to ``cache_bytes``.

    Attributes:
      seqs: the loaded sequences, in :func:`jaxcomp.data.resolve_sequences` order.
      size: (H, W) of every batch image.
    """

    def __init__(self, paths: SequenceT[str | os.PathLike], batch: int, seed: int = 0,
                 flip: bool = True, cache_bytes: int = 2 << 30):  # fmt: skip
        """Loads the sequences.

        Args:
          paths: sequence directories or folders of them.
          batch: frames per batch.
          seed: non-negative base seed; the batch of step ``s`` depends only on (seed, s).
          flip: random horizontal flips.
          cache_bytes: memory budget of the decoded-frame cache.

        Raises:
          JaxcompError: a path holds no sequence, a sequence lacks depth, or there is no frame.
        """

        self.seqs = [load_sequence(p) for p in resolve_sequences(paths)]
        self.frames = []
        for s in self.seqs:
            if not s.has_depth:
                raise JaxcompError(f"{s.path}: training needs depth for every frame")
            self.frames += [(s, i) for i in range(len(s))]
        if not self.frames:
            raise JaxcompError("no frames in the --data sequences")
        self.size = (self.seqs[0].meta.height, self.seqs[0].meta.width)
        self.batch, self.seed, self.flip = batch, seed, flip
        self._cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._cache_left = cache_bytes

    def frame(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Frame ``k`` of the concatenated sequences, at :attr:`size`.

        Returns:
          (rgb float32 (H, W, 3) in [0, 1], depth float32 (H, W) metres, 0 = unknown).
        """

        if k in self._cache:
            return self._cache[k]
        seq, i = self.frames[k]
        rgb, depth = seq.rgb(i), seq.depth(i)
        h, w = self.size
        if rgb.shape[:2] != (h, w):
            rgb = cv2.resize(rgb, (w, h), interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, (w, h), interpolation=cv2.INTER_NEAREST)
        item = (rgb.astype(np.float32) / 255.0, depth.astype(np.float32))
        nbytes = item[0].nbytes + item[1].nbytes
        if nbytes <= self._cache_left:
            self._cache[k] = item
            self._cache_left -= nbytes
        return item

    def __call__(self, step: int) -> dict[str, np.ndarray]:
        """The batch of ``step``.

        Returns:
          {"rgb": float32 (B, H, W, 3) in [0, 1], "depth": float32 (B, H, W) metres}.
        """
        rng = np.random.default_rng([self.seed, step])
        ks = rng.integers(0, len(self.frames), self.batch)
        flips = rng.random(self.batch) < 0.5
        rgbs, depths = [], []
        for k, f in zip(ks, flips, strict=True):
            rgb, depth = self.frame(int(k))
            if self.flip and f:
                rgb, depth = rgb[:, ::-1], depth[:, ::-1]
            rgbs.append(rgb)
            depths.append(depth)
        return {"rgb": np.stack(rgbs), "depth": np.stack(depths)}
