"""Deprecated (removed in 0.3): the slip-gain fit's losses are :mod:`jaxcomp.losses`, the
``dynamics.json`` format is :mod:`jaxcomp.data.gains`, and the graph's params are assembled by
:func:`jaxcomp.graph.build`. Importing this module warns; its old names keep working.
"""

from __future__ import annotations

import warnings

from jaxcomp import graph, pipeline
from jaxcomp.data import gains as _gains
from jaxcomp.losses import (  # noqa: F401 (the old names)
    CHARBONNIER_EPS,
    FrameSample,
    future_frame_loss,
    level_weights,
    photometric_loss,
    pose_loss,
    select_group,
)

warnings.warn("jaxcomp.dynamics is deprecated: use jaxcomp.losses (the losses), "
              "jaxcomp.data.gains (dynamics.json) and jaxcomp.graph (the params)",
              DeprecationWarning, stacklevel=2)


def params_for(dynamics: _gains.Dynamics | None, meta, gamma: float | None = None,
               depth_params=None, mu: float = 1.0, eta: float = 1.0,
               gamma_from: str | None = None) -> tuple[dict, dict]:
    """Deprecated (removed in 0.3): :func:`jaxcomp.graph.resolve_gains` and
    :func:`jaxcomp.graph.build` assemble the params.

    Returns:
      (params, used): ``used`` is {"group", "mu", "eta", "gamma", "gamma_from"}.
    """

    warnings.warn("jaxcomp.dynamics.params_for is deprecated: use jaxcomp.graph.build",
                  DeprecationWarning, stacklevel=2)
    spec = graph.GraphSpec(mu=mu, eta=eta) if dynamics is None else graph.GraphSpec()
    used = graph.resolve_gains(spec.replace(gamma=gamma), dynamics, meta)
    if gamma is not None:
        used["gamma_from"] = gamma_from or "given"
    used.pop("file", None)
    return pipeline.default_params(used["gamma"], depth_params, used["mu"], used["eta"]), used


# --------------------------------------------------------------------------------- the losses


_MOVED = set(_gains.__all__)


def __getattr__(name):
    if name in _MOVED:
        warnings.warn(f"jaxcomp.dynamics.{name} is deprecated: use jaxcomp.data.gains.{name}",
                      DeprecationWarning, stacklevel=2)
        return getattr(_gains, name)
    raise AttributeError(f"module 'jaxcomp.dynamics' has no attribute {name!r}")
