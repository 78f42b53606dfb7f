"""Deprecated (removed in 0.3): moved to :mod:`jaxcomp.apps.ros`."""

import sys
import warnings

from jaxcomp.apps import ros as _moved

warnings.warn("jaxcomp.runtime.ros is deprecated: use jaxcomp.apps.ros", DeprecationWarning,
              stacklevel=2)
sys.modules[__name__] = _moved
