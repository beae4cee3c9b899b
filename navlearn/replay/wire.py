"""The protobuf wire format as the column readers scan it with NumPy: varints of many
messages at once, and the field numbers of the docs/recording.md sensor schemas.

:mod:`navlearn.replay.columns` and :mod:`navlearn.replay.indexed` both decode sensor
messages without the protobuf runtime; what they share is here. A leaf: NumPy only.
"""

from __future__ import annotations

import numpy as np

PAD = 16  # zero bytes after a batch, so varint reads never run off its end
# protobuf field numbers of the docs/recording.md schemas (a test holds them to the descriptors)
LASERSCAN_RANGES = 6  # foxglove.LaserScan.ranges, packed doubles
FRAME_TRANSLATION, FRAME_ROTATION = 4, 5  # foxglove.FrameTransform
VECTOR_X, VECTOR_Y = 1, 2  # foxglove.Vector3
QUATERNION_Z, QUATERNION_W = 3, 4  # foxglove.Quaternion
CAMERA_VISIBLE, CAMERA_G_X, CAMERA_G_H, CAMERA_SIDE = 3, 4, 5, 6  # navlearn.Camera


class Unsupported(Exception):
    """Something a column reader does not decode: the message-by-message reader takes over."""


def varint(b: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Protobuf varints at ``pos``: (values as uint64, their byte counts)."""
    first = b[pos]
    val = (first & 0x7F).astype(np.uint64)
    n = np.ones(len(pos), np.int64)
    idx = np.flatnonzero(first >= 0x80)  # the varints that go on, fewer at each byte
    for k in range(1, 10):
        if not idx.size:
            return val, n
        byte = b[pos[idx] + k]
        val[idx] |= (byte & 0x7F).astype(np.uint64) << np.uint64(7 * k)
        n[idx] += 1
        idx = idx[byte >= 0x80]
    if idx.size:
        raise Unsupported("a varint longer than 10 bytes")
    return val, n
