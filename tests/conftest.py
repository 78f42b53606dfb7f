"""Shared fixtures: small jaxcomp-sequence/1 directories written through SequenceWriter.

The code behind them is in :mod:`tests.helpers.sequences`; tests that need it outside a fixture
import it from there.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.helpers.sequences import small_meta, write_sequence


@pytest.fixture
def tiny_sequence(tmp_path) -> Path:
    """A valid 4-frame 32x24 sequence with depth and commands.csv."""
    return write_sequence(tmp_path / "seq")[0]


@pytest.fixture
def make_sequence():
    """The ``write_sequence`` factory, for tests that need variants."""
    return write_sequence


@pytest.fixture
def make_meta():
    """The ``small_meta`` factory."""
    return small_meta
