"""Baseline JPEGs put side by side without re-encoding, one MCU row at a time.

The three-panel image repeats its first panel (the whole object) for every part of a
view. Encoded with a restart marker after each panel-wide run of MCUs, every such run is
entropy-coded on its own (the DC predictions restart there), so the first panel's runs
can be encoded once per view and spliced between the part's own runs. The result is the
file an encoder would write for the whole canvas with the same restart interval, byte for
byte, provided every panel is a whole number of MCUs wide and high (16 px at 4:2:0), the
quality is the same and the Huffman tables are the standard ones (no optimisation): what
libjpeg does by default (tests/test_panels.py checks the bytes).
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass

import cv2
import numpy as np

MCU = 16  # pixels per MCU side at 4:2:0, OpenCV's default sampling
_RESTART = re.compile(rb"\xff[\xd0-\xd7]")  # RST0..7; a data byte 0xFF is always followed by 0x00
_EOI = b"\xff\xd9"
_RST = [bytes((0xFF, 0xD0 + i)) for i in range(8)]


@dataclass(frozen=True)
class JpegRows:
    """A JPEG cut into its header (through the start-of-scan segment) and its restart runs."""

    header: bytes
    width_at: int  # offset of the frame header's 16-bit width
    runs: list[bytes]


def encode_rows(bgr: np.ndarray, run_width: int, quality: int) -> JpegRows:
    """Encode with a restart marker every `run_width` pixels of an MCU row."""
    h, w = bgr.shape[:2]
    if run_width % MCU or w % run_width or h % MCU:
        raise ValueError(f"{w}x{h} with {run_width} px runs is not whole MCUs")
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, quality,
                                          cv2.IMWRITE_JPEG_RST_INTERVAL, run_width // MCU])
    if not ok:
        raise ValueError("panel encoding failed")
    return split_rows(buf.tobytes())


def split_rows(data: bytes) -> JpegRows:
    pos, width_at = 2, -1  # after SOI
    while True:
        marker, length = data[pos + 1], struct.unpack(">H", data[pos + 2:pos + 4])[0]
        if marker == 0xC0:  # baseline frame: precision (1 byte), height, width
            width_at = pos + 7
        elif marker in (0xC1, 0xC2, 0xC3):
            raise ValueError("only baseline JPEGs can be spliced")
        pos += 2 + length
        if marker == 0xDA:  # start of scan: the entropy-coded data follows
            break
    if width_at < 0 or not data.endswith(_EOI):
        raise ValueError("not a baseline JPEG with one scan")
    return JpegRows(header=data[:pos], width_at=width_at, runs=_RESTART.split(data[pos:-2]))


def splice(columns: list[JpegRows], runs_per_row: list[int]) -> bytes:
    """One JPEG of the column images side by side (all the same height, encoded with the
    same run width and quality); `runs_per_row[i]`: restart runs per MCU row of column i."""
    head = columns[0].header
    if any(_without_width(c) != _without_width(columns[0]) for c in columns[1:]):
        raise ValueError("the images differ in height, quality, sampling or restart interval")
    rows = len(columns[0].runs) // runs_per_row[0]
    width = sum(struct.unpack(">H", c.header[c.width_at:c.width_at + 2])[0] for c in columns)
    out = [head[:columns[0].width_at], struct.pack(">H", width), head[columns[0].width_at + 2:]]
    runs = [run for r in range(rows) for column, n in zip(columns, runs_per_row) for run in column.runs[r * n:(r + 1) * n]]
    out.append(runs[0])
    for k in range(1, len(runs)):  # restart markers numbered anew: RST0..7 in turn
        out += (_RST[(k - 1) % 8], runs[k])
    out.append(_EOI)
    return b"".join(out)


def _without_width(rows: JpegRows) -> bytes:
    return rows.header[:rows.width_at] + rows.header[rows.width_at + 2:]
