"""An open bag: ``rosbags``' AnyReader, with its errors turned into BagError naming the bag."""

from __future__ import annotations

import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from jaxcomp.data import rosbag_msgs as rm
from jaxcomp.errors import BagError


def _reader_errors() -> tuple[type[BaseException], ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as Reader1Error
    from rosbags.rosbag2 import ReaderError as Reader2Error
    from rosbags.serde import SerdeError

    return (AnyReaderError, Reader1Error, Reader2Error, SerdeError, struct.error, EOFError,
            ValueError, KeyError, IndexError, AssertionError, OSError)  # fmt: skip


class _Bag:
    """An open AnyReader with errors turned into BagError naming the bag."""

    def __init__(self, path: Path):
        from rosbags.highlevel import AnyReader

        self.path = path
        self.errors = _reader_errors()
        if not path.exists():
            raise BagError(f"{path}: no such bag")
        try:
            self.reader = AnyReader([path], default_typestore=rm.typestore(path.suffix != ".bag"))
            self.reader.open()
        except self.errors as e:
            raise BagError(f"{path}: cannot open bag (corrupt or truncated?): {_msg(e)}") from None
        self.is2 = self.reader.is2

    def close(self) -> None:
        try:
            self.reader.close()
        except self.errors:
            pass  # a bag that failed mid-read may refuse to close; nothing is left to release

    def topic_types(self) -> dict[str, str]:
        return {c.topic: c.msgtype for c in self.reader.connections}

    def topic_list(self) -> str:
        tt = self.topic_types()
        return ", ".join(f"{t} ({ty})" for t, ty in sorted(tt.items())) or "none"

    def messages(self, topics: list[str]) -> Iterator[tuple[str, str, int, Any]]:
        """(topic, msgtype, receive time ns, deserialised message) in bag order."""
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


def _msg(e: BaseException) -> str:
    return " ".join(str(a) for a in e.args) or type(e).__name__
