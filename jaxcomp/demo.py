"""Deprecated (removed in 0.3): moved to :mod:`jaxcomp.apps.demo`."""

import sys
import warnings

from jaxcomp.apps import demo as _moved

warnings.warn("jaxcomp.demo is deprecated: use jaxcomp.apps.demo", DeprecationWarning,
              stacklevel=2)
sys.modules[__name__] = _moved
