"""Deprecated (removed in 0.3): the hole filler's rule moved to :mod:`jaxcomp.graph`.

Importing this module warns; its names keep their old signatures for one release:
``resolve_inpainter``, ``shipped_inpainter_path``, ``SHIPPED_INPAINTER`` and ``describe`` are
:mod:`jaxcomp.graph`'s; ``filler_gamma``, ``with_filler``, ``check_size`` and ``filler_source``
are thin wrappers of :func:`jaxcomp.graph.resolve_gamma`, :func:`jaxcomp.graph.with_filler`
and :func:`jaxcomp.graph.check_filler_size`.
"""

from __future__ import annotations

import warnings

from jaxcomp import graph
from jaxcomp.graph import SHIPPED_INPAINTER, resolve_inpainter, shipped_inpainter_path

warnings.warn("jaxcomp.fillers is deprecated: use jaxcomp.graph (GraphSpec, build)",
              DeprecationWarning, stacklevel=2)

__all__ = ["SHIPPED_INPAINTER", "shipped_inpainter_path", "resolve_inpainter", "filler_source",
           "filler_gamma", "with_filler", "check_size", "describe"]

describe = graph.describe_filler
check_size = graph.check_filler_size


def filler_source(spec, inpainter) -> str:
    """Where the filler came from: "push-pull", "shipped" or the path given."""
    return graph.describe_filler(spec, inpainter)["source"]


def filler_gamma(explicit, inpainter):
    """(gamma, source) before a dynamics file is read; (None, None) when neither the explicit
    value nor the inpainter gives one."""
    gamma, source = graph.resolve_gamma(explicit, inpainter)
    return (None, None) if source == "default" else (gamma, source)


def with_filler(config, params, inpainter, size=None, warn=None):
    """:func:`jaxcomp.graph.with_filler`, warning when ``size`` is far from the training size."""
    if size is not None and config.hole_fill != "none":
        graph.check_filler_size(inpainter, size, warn)
    return graph.with_filler(config, params, inpainter)
