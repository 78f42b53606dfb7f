"""synth on a full disk leaves nothing under a final name; a corrupt PNG adds no libpng line."""

from __future__ import annotations

import errno
import os

import cv2
import numpy as np

from jaxcomp.cli import main
from jaxcomp.data.sequence.reader import decode_image


def test_corrupt_png_prints_nothing_of_libpng(capfd):
    ok, buf = cv2.imencode(".png", (np.arange(32 * 48 * 3) % 251).astype(np.uint8)
                           .reshape(32, 48, 3))
    b = buf.tobytes()
    bad = b[:60] + b"\0" * 10 + b[70:]  # IDAT's zlib stream broken: libpng complains itself
    assert decode_image(bad) is None
    assert "libpng" not in capfd.readouterr().err
    assert decode_image(b) is not None
    assert decode_image(b[:-12]) is None  # cut short: no IEND
    assert "libpng" not in capfd.readouterr().err


def test_png_check_reads_every_chunk():
    from jaxcomp.data.sequence.reader import png_intact

    ok, buf = cv2.imencode(".png", np.zeros((8, 8), np.uint16))
    b = buf.tobytes()
    assert png_intact(b) and png_intact(np.frombuffer(b, np.uint8))
    for i in (20, len(b) // 2, len(b) - 6):  # IHDR, the image data, IEND's CRC
        bad = bytearray(b)
        bad[i] ^= 1
        assert not png_intact(bytes(bad)), i


def test_synth_full_disk_is_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch):
    import jaxcomp.data.sequence.writer as writer

    real, n = writer.cv2.imwrite, []

    def imwrite(path, *a, **k):
        n.append(path)
        if len(n) == 3:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
        return real(path, *a, **k)

    monkeypatch.setattr(writer.cv2, "imwrite", imwrite)
    rc = main(["synth", "--stage", "early", "--frames", "4", "--size", "32x18",
               "--out", str(tmp_path / "s"), "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 1 and "Traceback" not in err
    (line,) = err.strip().splitlines()
    assert line.startswith("jaxcomp: error: ") and "No space left on device" in line
    assert list(tmp_path.iterdir()) == []  # neither the sequence nor its partial folder


def test_ros2_bag_on_a_full_disk_is_one_line_and_leaves_nothing(tmp_path, capsys, monkeypatch,
                                                               tiny_sequence):
    import sqlite3

    from rosbags.rosbag2 import Writer

    def full(self, *a, **k):
        raise sqlite3.OperationalError("database or disk is full")

    monkeypatch.setattr(Writer, "write", full)
    out = tmp_path / "b"
    assert main(["bag", str(tiny_sequence), "--out", str(out), "--ros2"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"jaxcomp: error: {out}: cannot write the bag (database or disk is full)"]
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".partial" in p.name]
