"""CDR bytes of the viewer messages, written directly, for ``publisher.publish(bytes)``.

Why: rclpy builds a 13-marker MarkerArray as Python objects and then converts every nested field to C on
publish; measured here, 216 µs + 148 µs per decision, 30× the decision itself (11 µs on the fused kernel).
Writing the bytes takes a small fraction of that. Only what the viewers use is written (no points,
colours, textures, UVs or meshes), and tests/ros/test_viewers.py holds the bytes equal to
``rclpy.serialization.serialize_message`` of the same messages built the ordinary way
(``viewer_msgs.image_message`` / ``marker_array``).

Layout: XCDR1 little endian (the 4-byte encapsulation header 00 01 00 00), every primitive aligned to its
size counted from after that header, strings as uint32 length (with the NUL) + bytes + NUL, sequences as
uint32 count + elements; field order as in the .msg files of Jazzy.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence

import numpy as np

from agrl_ros.viewers import TEXT_HEIGHT, Box, Label

ENCAPSULATION = b"\x00\x01\x00\x00"  # CDR, little endian
CUBE, TEXT_VIEW_FACING, ADD, DELETEALL = 1, 9, 0, 3  # visualization_msgs/Marker constants

_POSE_SCALE_COLOUR_LIFETIME = struct.Struct("<10d4fiI")  # position, orientation, scale, colour, lifetime
# After `lifetime` (which ends 8-aligned): frame_locked false, 3 pad, points [] and colors [], texture_resource
# "", 3 pad, the texture (CompressedImage: stamp 0 0, frame_id "", 3 pad, format "", 3 pad, data []) and
# uv_coordinates []; the text starts 4-aligned after it.
_AFTER_LIFETIME = (
    b"\x00"
    + b"\x00" * 3
    + struct.pack("<II", 0, 0)
    + struct.pack("<I", 1)
    + b"\x00"
    + b"\x00" * 3
    + struct.pack("<iI", 0, 0)
    + struct.pack("<I", 1)
    + b"\x00"
    + b"\x00" * 3
    + struct.pack("<I", 1)
    + b"\x00"
    + b"\x00" * 3
    + struct.pack("<II", 0, 0)
)

_DEFAULT_VALUES = (0.0,) * 6 + (1.0,) + (0.0,) * 7  # a default Marker: identity orientation (w = 1), all else 0


class _Writer:
    def __init__(self) -> None:
        self.buf = bytearray(ENCAPSULATION)

    def align(self, n: int) -> None:
        self.buf += b"\x00" * (-(len(self.buf) - len(ENCAPSULATION)) % n)

    def string(self, text: str | bytes) -> None:
        data = text.encode() if isinstance(text, str) else text
        self.align(4)
        self.buf += struct.pack("<I", len(data) + 1) + data + b"\x00"

    def header(self, stamp: tuple[int, int], frame: str) -> None:
        self.align(4)
        self.buf += struct.pack("<iI", *stamp)
        self.string(frame)

    def marker(
        self,
        stamp: tuple[int, int],
        frame: str,
        ns: str,
        kind: int,
        action: int,
        values: Sequence[float] = _DEFAULT_VALUES,
        text: str = "",
    ) -> None:
        """``values``: position (3), orientation (4), scale (3), colour (4)."""
        self.header(stamp, frame)
        self.string(ns)
        self.align(4)
        self.buf += struct.pack("<iii", 0, kind, action)
        self.align(8)
        self.buf += _POSE_SCALE_COLOUR_LIFETIME.pack(*values, 0, 0)
        self.buf += _AFTER_LIFETIME
        self.string(text)
        self.string(b"")  # mesh_resource
        self.string(b"")  # mesh_file.filename
        self.align(4)
        self.buf += b"\x00\x00\x00\x00\x00"  # mesh_file.data [], mesh_use_embedded_materials false


def image_cdr(pixels: np.ndarray, stamp: tuple[int, int], frame: str) -> bytes:
    """A ``sensor_msgs/Image``, rgb8, of ``[H, W, 3]`` uint8 pixels."""
    height, width, _ = pixels.shape
    out = _Writer()
    out.header(stamp, frame)
    out.align(4)
    out.buf += struct.pack("<II", height, width)
    out.string("rgb8")
    out.buf += b"\x00"  # is_bigendian
    out.align(4)
    out.buf += struct.pack("<II", 3 * width, pixels.size)  # step, then the data's length
    out.buf += np.ascontiguousarray(pixels, dtype=np.uint8).tobytes()
    return bytes(out.buf)


def marker_array_cdr(boxes: Sequence[Box], labels: Sequence[Label], stamp: tuple[int, int], frame: str) -> bytes:
    """``viewer_msgs.marker_array``'s MarkerArray (DELETEALL, a CUBE per box, a TEXT_VIEW_FACING per label)."""
    out = _Writer()
    out.buf += struct.pack("<I", 1 + len(boxes) + len(labels))
    out.marker(stamp, frame, "", 0, DELETEALL)
    for b in boxes:
        out.marker(stamp, frame, b.name, CUBE, ADD, (b.x, b.y, b.z, 0.0, 0.0, 0.0, 1.0, *b.size, *b.rgba))
    for lb in labels:
        values = (lb.x, lb.y, lb.z, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, TEXT_HEIGHT, *lb.rgba)
        out.marker(stamp, frame, lb.name, TEXT_VIEW_FACING, ADD, values, lb.text)
    return bytes(out.buf)
