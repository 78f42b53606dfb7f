"""An open bag: ``rosbags``' AnyReader, with its errors turned into one-line BagErrors naming the
bag."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Reader1Error
from rosbags.rosbag2 import ReaderError as Reader2Error
from rosbags.serde import SerdeError
from ruamel.yaml import YAML
from ruamel.yaml.error import MarkedYAMLError, YAMLError

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.errors import BagError


def _reader_errors() -> tuple[type[BaseException], ...]:
    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, struct.error, EOFError,
            ValueError, KeyError, IndexError, AssertionError, OSError)  # fmt: skip


_ROS1_MAGIC = b"#ROSBAG V2.0\n"


def check_bag_input(path: Path) -> None:
    """Refuses, with one line and before any work, a path that is not a bag.

    A ROS 1 bag is a file that starts with the rosbag 2.0 header; a ROS 2 bag is a folder
    whose ``metadata.yaml`` is a YAML mapping with ``rosbag2_bagfile_information``. (Whether
    the rest is intact shows only when it is read.)

    Raises:
      BagError: the path is missing, or is neither of the two.
    """
    if not path.exists():
        raise BagError(f"{path}: no such bag")
    if not path.is_dir():
        try:
            with open(path, "rb") as f:
                head = f.read(len(_ROS1_MAGIC))
        except OSError as e:
            raise BagError(f"{path}: cannot read bag: {e.strerror or e}") from None
        if head != _ROS1_MAGIC:
            raise BagError(f"{path}: not a ROS 1 bag or ROS 2 bag folder (cannot read its "
                           "header)")  # fmt: skip
        return
    meta = path / "metadata.yaml"
    if not meta.is_file():
        raise BagError(f"{path}: not a ROS 2 bag folder (no metadata.yaml) nor a ROS 1 bag file")

    try:
        doc = YAML(typ="safe", pure=True).load(meta.read_text())
    except OSError as e:
        raise BagError(f"{meta}: cannot read: {e.strerror or e}") from None
    except UnicodeDecodeError:
        raise BagError(f"{meta}: not ROS 2 bag metadata (not UTF-8 text)") from None
    except MarkedYAMLError as e:
        line = f" at line {e.problem_mark.line + 1}" if e.problem_mark is not None else ""
        raise BagError(f"{meta}: not ROS 2 bag metadata (invalid YAML{line}: "
                       f"{_short(e.problem or e.context or 'parse error')})") from None
    except YAMLError as e:
        raise BagError(f"{meta}: not ROS 2 bag metadata (invalid YAML: {_msg(e)})") from None
    if not (isinstance(doc, dict) and isinstance(doc.get("rosbag2_bagfile_information"), dict)):
        raise BagError(f"{meta}: not ROS 2 bag metadata (expected a rosbag2_bagfile_information "
                       "mapping)")  # fmt: skip


class Bag:
    """An open bag: a ``rosbags`` AnyReader whose errors become one-line BagErrors naming it.

    Args:
      path: a ROS 1 ``.bag`` file or a ROS 2 bag folder (checked first by
        :func:`check_bag_input`).

    Attributes:
      path: the bag's path.
      reader: the open ``rosbags.highlevel.AnyReader``.
      errors: the reader's exception types that are turned into BagError.
      is2: True for a ROS 2 bag.

    Raises:
      BagError: not a bag, or one that cannot be opened (corrupt or truncated).
    """

    def __init__(self, path: Path):
        self.path = path
        self.errors = _reader_errors()
        check_bag_input(path)
        try:
            self.reader = AnyReader([path], default_typestore=rm.typestore(path.is_dir()))
            self.reader.open()
        except self.errors as e:
            raise BagError(f"{path}: cannot open bag (corrupt or truncated?): {_msg(e)}") from None
        self.is2 = self.reader.is2

    def close(self) -> None:
        """Closes the reader; a bag that failed mid-read and refuses to close is let be."""
        try:
            self.reader.close()
        except self.errors:
            pass  # a bag that failed mid-read may refuse to close; nothing is left to release

    def topic_types(self) -> dict[str, str]:
        """Each topic's message type (e.g. ``sensor_msgs/msg/Image``), by topic name."""
        return {c.topic: c.msgtype for c in self.reader.connections}

    def topic_list(self) -> str:
        """The topics and their types as one line for error messages ("none" when empty)."""
        tt = self.topic_types()
        return ", ".join(f"{t} ({ty})" for t, ty in sorted(tt.items())) or "none"

    def messages(self, topics: list[str]) -> Iterator[tuple[str, str, int, Any]]:
        """The messages of ``topics``, in bag order.

        Args:
          topics: topic names; names the bag lacks are ignored.

        Yields:
          (topic, msgtype, receive time [ns] int, deserialised message).

        Raises:
          BagError: a message cannot be read or deserialised (naming the topic and time).
        """
        conns = [c for c in self.reader.connections if c.topic in topics]
        if not conns:
            return
        it = self.reader.messages(connections=conns)
        while True:
            try:
                conn, t, raw = next(it)
            except StopIteration:
                return
            except self.errors as e:
                raise BagError(f"{self.path}: cannot read bag (corrupt or truncated?): "
                               f"{_msg(e)}") from None  # fmt: skip
            try:
                msg = self.reader.deserialize(raw, conn.msgtype)
            except self.errors as e:
                raise BagError(f"{self.path}: topic {conn.topic}: cannot deserialise "
                               f"{conn.msgtype} at receive time {rm.fmt_stamp(t)}: "
                               f"{_msg(e)}") from None  # fmt: skip
            yield conn.topic, conn.msgtype, int(t), msg


def _short(text: str, limit: int = 100) -> str:
    """One line of at most ``limit`` characters: the first line, whitespace collapsed."""
    line = " ".join(str(text).strip().splitlines()[0].split()) if str(text).strip() else ""
    return line if len(line) <= limit else line[: limit - 3] + "..."


def _msg(e: BaseException) -> str:
    """A reader error as one short line. Decoding errors carry the undecodable bytes in their
    arguments, and YAML errors a multi-line excerpt of the file: neither belongs in it."""
    if isinstance(e, UnicodeDecodeError):
        return f"undecodable bytes ({e.reason} at byte {e.start})"
    return _short(str(e)) or type(e).__name__
