"""The ``jaxcomp-sequence/1`` on-disk format: metadata, a lazy reader, a validator and a writer.

Layout of a sequence directory::

    <seq>/sequence.json      metadata (see SequenceMeta)
    <seq>/frames.csv         index,timestamp,rgb,depth,tx,ty,tz,qx,qy,qz,qw,v,omega
    <seq>/rgb/000000.png     8-bit RGB, PNG or JPEG
    <seq>/depth/000000.png   16-bit single channel; metres = value / depth_scale; 0 = unknown
    <seq>/commands.csv       optional: timestamp,v,omega for every operator command

* ``timestamp`` is seconds (float64), absolute or relative; readers must not assume either.
  Timestamps are authoritative, ``rate_hz`` is nominal. Frame timestamps strictly increase.
* ``rgb``/``depth`` are paths relative to the sequence directory; ``depth`` may be empty.
* (tx, ty, tz, qx, qy, qz, qw) is the camera-to-world pose T_world_camera, camera axes OpenCV
  (x right, y down, z forward). Floats are written with ``repr`` so they round-trip exactly.
* ``v`` [m/s], ``omega`` [rad/s] are the velocity command in effect at the frame's timestamp.
* Images are rectified pinhole images (no distortion). ``K`` maps camera to pixel coordinates
  with pixel centres at integer coordinates.

* :mod:`~jaxcomp.data.sequence.schema`: ``sequence.json`` (``SequenceMeta``), the CSV headers and
  the checks on the metadata;
* :mod:`~jaxcomp.data.sequence.parse`: frames.csv, commands.csv and sequence.json read into
  arrays, one error line per problem;
* :mod:`~jaxcomp.data.sequence.validate`: ``validate_sequence``, every problem of a directory;
* :mod:`~jaxcomp.data.sequence.reader`: ``load_sequence``, the lazy ``Sequence`` and ``Frame``;
* :mod:`~jaxcomp.data.sequence.writer`: ``SequenceWriter``, atomic writing.
"""

from jaxcomp.data.sequence.reader import Frame, Sequence, load_sequence
from jaxcomp.data.sequence.schema import (
    COMMANDS_HEADER,
    FORMAT,
    FRAMES_HEADER,
    STAGES,
    RobotGeometry,
    SequenceMeta,
)
from jaxcomp.data.sequence.validate import validate_sequence
from jaxcomp.data.sequence.writer import SequenceWriter

__all__ = [
    "FORMAT",
    "STAGES",
    "FRAMES_HEADER",
    "COMMANDS_HEADER",
    "SequenceMeta",
    "RobotGeometry",
    "Frame",
    "Sequence",
    "load_sequence",
    "validate_sequence",
    "SequenceWriter",
]
