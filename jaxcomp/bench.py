"""Deprecated (removed in 0.3): moved to :mod:`jaxcomp.apps.bench`."""

import sys
import warnings

from jaxcomp.apps import bench as _moved

warnings.warn("jaxcomp.bench is deprecated: use jaxcomp.apps.bench", DeprecationWarning,
              stacklevel=2)
sys.modules[__name__] = _moved
