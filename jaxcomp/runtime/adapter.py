"""Online adaptation of the slip gains in the runtime: each arriving frame scores the prediction
made from the frame before it (:mod:`jaxcomp.adapt`)."""

from __future__ import annotations

import math
import time
from typing import Any

import jax
import numpy as np

from jaxcomp import adapt, pipeline
from jaxcomp.runtime.buffers import Commands, Odometry, plan_from_odometry, window_need, window_size
from jaxcomp.runtime.frames import CameraModel
from jaxcomp.runtime.receiver import Prepared


# ------------------------------------------------------------------------ online adaptation
class OnlineAdapter:
    """(mu, eta) adapted from each prepared frame, predicted from the one before it
    (:func:`jaxcomp.adapt.adapt_step`; see :mod:`jaxcomp.adapt`).

    Args:
      camera_model: the camera.
      params: the pipeline params (gamma; the dynamics it starts from are ``start``).
      start: (mu, eta) to start from.
      commands: the runtime's command buffer.
      odometry: the runtime's odometry buffer (the rates of the source pose).
      window: static command window (None: grown in steps of 16).
    """

    def __init__(self, camera_model: CameraModel, params: dict, start: tuple[float, float],
                 commands: Commands, odometry: Odometry, window: int | None = None) -> None:
        self.camera = camera_model
        self.config = adapt.AdaptConfig(height=camera_model.height, width=camera_model.width,
                                        gamma=float(pipeline.gamma_of(params)))
        self.start = (float(start[0]), float(start[1]))
        self.state = adapt.init_state(self.config, *self.start)
        self._commands, self._odometry = commands, odometry
        self._window = window
        self.updates: list[dict[str, Any]] = []

    @property
    def dynamics(self) -> dict:
        """The current ``params["dynamics"]``."""
        return self.state.params

    @property
    def gains(self) -> tuple[float, float]:
        return adapt.gains(self.state)

    def inputs(self, prev: Prepared, new: Prepared):
        """(Observation, PredictionInputs) of ``new`` predicted from ``prev``."""
        cmds = self._commands.snapshot()
        need = window_size(window_need(cmds, prev.stamp, new.stamp))
        self._window = max(self._window or 0, need)
        src = self._odometry.at_frame(prev.stamp, prev.T_world_camera, prev.arrival)
        plan = plan_from_odometry(src, new.stamp, cmds, self._window, self.camera.T_base_camera)
        depth = prev.depth if prev.depth is not None else np.asarray(prev.cloud.depth)
        f32 = np.float32
        obs = adapt.Observation(new.rgb, np.asarray(new.T_world_camera, f32))
        inp = adapt.PredictionInputs(prev.rgb, np.asarray(depth, f32),
                                     np.asarray(self.camera.K, f32),
                                     np.asarray(prev.T_world_camera, f32), plan)
        return obs, inp

    def __call__(self, prev: Prepared | None, new: Prepared) -> dict[str, Any]:
        """Updates the gains with ``new`` (nothing for the first frame); returns what the
        receiver records of it."""
        if prev is None:
            return {}
        obs, inp = self.inputs(prev, new)
        t0 = time.perf_counter()
        state = adapt.adapt_step(self.config, self.state, obs, inp)
        jax.block_until_ready(state.params)
        ms = (time.perf_counter() - t0) * 1e3
        self.state = state
        mu, eta = self.gains
        loss = float(state.loss)
        rec = {"adapt_ms": ms, "mu": mu, "eta": eta,
               "adapt_loss": loss if math.isfinite(loss) else None,
               "adapt_verdict": adapt.VERDICTS[int(state.verdict)], "adapt_source": prev.index}
        self.updates.append({"frame": new.index, **rec})
        return rec
