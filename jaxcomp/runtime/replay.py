"""Deprecated (removed in 0.3): moved to :mod:`jaxcomp.apps.replay`."""

import sys
import warnings

from jaxcomp.apps import replay as _moved

warnings.warn("jaxcomp.runtime.replay is deprecated: use jaxcomp.apps.replay",
              DeprecationWarning, stacklevel=2)
sys.modules[__name__] = _moved
