"""jaxcomp: delay-compensated video feeds for field-robot teleoperation, in JAX.

The top-level names are imported lazily so that ``import jaxcomp`` (and ``jaxcomp --help``)
does not pay for importing jax. Importing it changes nothing in the process: the host
allocator tuning of :mod:`jaxcomp._malloc` is applied by the entry points that want it (the
``jaxcomp`` console script, a :class:`~jaxcomp.runtime.core.Runtime` on the wall clock, the
benchmark scripts), and ``JAXCOMP_MALLOC=system`` opts out there too.
"""

import importlib

__version__ = "0.1.0"

_LAZY = {
    "reproject": "jaxcomp.pipeline",
    "compensate": "jaxcomp.pipeline",
    "PipelineConfig": "jaxcomp.pipeline",
    "PoseTarget": "jaxcomp.pipeline",
    "KinematicPlan": "jaxcomp.pipeline",
    "default_params": "jaxcomp.pipeline",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name):
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'jaxcomp' has no attribute {name!r}")
