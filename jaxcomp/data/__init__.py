"""Robot data: the jaxcomp-sequence/1 format, rosbags, TUM RGB-D directories (``data.tum``),
the synthetic world, network emulation.

The sequence API is re-exported here: ``jaxcomp.data.load_sequence(path)`` and friends.
"""

from jaxcomp.data.discover import resolve_sequences
from jaxcomp.data.sequence import (
    FORMAT,
    Frame,
    Sequence,
    SequenceMeta,
    SequenceWriter,
    load_sequence,
    validate_sequence,
)

__all__ = ["FORMAT", "Frame", "Sequence", "SequenceMeta", "SequenceWriter", "load_sequence",
           "validate_sequence", "resolve_sequences"]
