"""Protobuf messages and MCAP message records encoded many at a time, from NumPy columns.

The recorder writes six small protobuf messages a decision. Building and serialising
them one by one with the protobuf runtime costs about 1.5 us each in Python, which was
most of what recording cost. An episode's decisions all have the same message layout,
so they are encoded here at once, when the episode ends: a :class:`RowTemplate` lists the
pieces of one row (constant bytes, varint and double fields, raw little-endian words,
length prefixes), :meth:`RowTemplate.encode` lays every row of an episode into one byte
matrix with a "keep" mask (proto3 leaves out fields at their default value, and a varint
takes 1 to 10 bytes), fills the length prefixes from the mask, and the kept bytes in
row-major order are the concatenated rows.

The bytes are exactly what the protobuf runtime writes for the same values
(``tests/test_pbcolumns.py`` holds them against ``SerializeToString``): fields in field
number order, defaults omitted, negative int32 as ten-byte varints, a touched sub-message
written even when empty.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_SHIFTS = np.arange(0, 70, 7, dtype=np.uint64)  # the ten 7-bit groups of a 64-bit varint
_THRESHOLDS = np.array([1 << (7 * i) for i in range(1, 10)], dtype=np.uint64)
_CONT = np.uint8(0x80)


def varint(value: int) -> bytes:
    """One protobuf varint (negative values as 64-bit two's complement, like int32/int64)."""
    value &= (1 << 64) - 1
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def tag(number: int, wire_type: int) -> bytes:
    """A field's key: field number and wire type (0 varint, 1 fixed64, 2 length-delimited)."""
    return varint((number << 3) | wire_type)


@dataclass
class _Piece:
    kind: str  # const | varint | double | raw_int | raw_float | len
    data: bytes = b""  # const bytes; the key of a varint/double field
    columns: tuple[int, ...] = ()  # input columns (varint, double: one; raw: one or more)
    size: int = 1  # len: bytes of the prefix (1: protobuf varint < 128; 8: MCAP uint64)
    end: int = -1  # len: index of the first piece after the delimited span


class RowTemplate:
    """The layout of one row of records; build once, :meth:`encode` once per episode.

    Rows are given as two matrices, ``ints`` (n, len(int_columns)) int64 and ``floats``
    (n, len(float_columns)) float64; pieces name the columns they take.
    """

    def __init__(self, int_columns: list[str], float_columns: list[str]) -> None:
        self.int_columns = {c: i for i, c in enumerate(int_columns)}
        self.float_columns = {c: i for i, c in enumerate(float_columns)}
        self.pieces: list[_Piece] = []
        self._open: list[int] = []
        self._cache: dict[tuple[int, ...], _Layout] = {}
        self._input_columns: dict[tuple[str, int], np.ndarray] = {}

    def _columns(self, kind: str) -> np.ndarray:
        """The input columns of the pieces of one kind, in order (cached per layout)."""
        key = (kind, len(self.pieces))
        kinds = ("double", "raw_float") if kind == "float" else (kind,)
        if key not in self._input_columns:
            self._input_columns[key] = np.array(
                [c for k in kinds for p in self.pieces if p.kind == k for c in p.columns],
                dtype=np.intp,
            )
        return self._input_columns[key]

    # -- building ------------------------------------------------------------------------
    def const(self, data: bytes) -> None:
        """Bytes that every row carries (pre-serialised constant fields, record headers)."""
        if self.pieces and self.pieces[-1].kind == "const":
            self.pieces[-1].data += data
        else:
            self.pieces.append(_Piece("const", data))

    def varint_field(self, number: int, column: str) -> None:
        """An int32/int64/uint64/bool/enum field from int column ``column``; left out at 0."""
        self.pieces.append(_Piece("varint", tag(number, 0), (self.int_columns[column],)))

    def double_field(self, number: int, column: str) -> None:
        """A double field from float column ``column``; left out at +0.0 (as proto3 does)."""
        self.pieces.append(_Piece("double", tag(number, 1), (self.float_columns[column],)))

    def packed_doubles(self, number: int, columns: list[str]) -> None:
        """A repeated double field, one value a row from each of the float ``columns``."""
        self.const(tag(number, 2) + varint(8 * len(columns)))
        self.pieces.append(
            _Piece("raw_float", columns=tuple(self.float_columns[c] for c in columns))
        )

    def uint64(self, column: str) -> None:
        """Int column ``column`` as 8 little-endian bytes (an MCAP uint64 field)."""
        self.pieces.append(_Piece("raw_int", columns=(self.int_columns[column],)))

    def begin(self, number: int | None = None, *, size: int = 1) -> None:
        """Open a length-delimited span: a sub-message field ``number`` (1-byte length, so
        under 128 bytes), or with ``number=None`` a bare ``size``-byte length prefix."""
        if number is not None:
            self.const(tag(number, 2))
        self._open.append(len(self.pieces))
        self.pieces.append(_Piece("len", size=size))

    def end(self) -> None:
        """Close the innermost span opened by :meth:`begin`."""
        self.pieces[self._open.pop()].end = len(self.pieces)

    # -- encoding ------------------------------------------------------------------------
    def _layout(self, widths: tuple[int, ...]) -> _Layout:
        """Where each piece's bytes go in a row, for varint fields of at most ``widths``
        bytes (one per varint field; cached: an episode's widths repeat)."""
        if widths in self._cache:
            return self._cache[widths]
        if self._open:
            raise ValueError("a span was begun and not ended")
        pieces = self.pieces
        row = bytearray()  # the row with every constant byte (consts, keys) in place
        pos: dict[str, list[int]] = {k: [] for k in ("key", "byte", "double", "int", "float")}
        starts: list[int] = []  # each piece's first column
        nv = 0
        for p in pieces:
            at = len(row)
            starts.append(at)
            if p.kind == "const":
                row += p.data
            elif p.kind == "len":
                row += bytes(p.size)
            elif p.kind == "varint":
                pos["key"].append(at)
                pos["byte"] += range(at + 1, at + 1 + widths[nv])
                row += p.data + bytes(widths[nv])
                nv += 1
            elif p.kind == "double":
                pos["key"].append(at)  # keys of varints then doubles: see encode
                pos["double"] += range(at + 1, at + 9)
                row += p.data + bytes(8)
            else:
                pos["int" if p.kind == "raw_int" else "float"] += range(at, at + 8 * len(p.columns))
                row += bytes(8 * len(p.columns))
        width = len(row)
        starts.append(width)
        # a span's length is the number of kept bytes between its prefix and its end
        spans = [k for k, p in enumerate(pieces) if p.kind == "len"]
        # the kept bytes between span boundaries are summed segment by segment
        # (np.add.reduceat), a span is a run of segments: no matrix product, whose BLAS
        # threads cost more than the whole encoding on a busy core
        lo = [starts[k] + pieces[k].size for k in spans]
        hi = [starts[pieces[k].end] for k in spans]
        bounds = sorted({0, *lo, *hi} - {width})
        seg = {b: i for i, b in enumerate(bounds)}
        seg[width] = len(bounds)
        prefix = np.array([pieces[k].size for k in spans], dtype=np.intp)
        if not set(prefix.tolist()) <= {1, 8}:
            raise ValueError("length prefixes are 1 or 8 bytes")
        short, long = np.flatnonzero(prefix == 1), np.flatnonzero(prefix == 8)
        # varint keys first, then double keys, as encode's keep mask has them
        keys = [starts[k] for k, p in enumerate(pieces) if p.kind == "varint"]
        keys += [starts[k] for k, p in enumerate(pieces) if p.kind == "double"]
        out = _Layout(
            row=np.frombuffer(bytes(row), dtype=np.uint8),
            key_at=np.array(keys, dtype=np.intp),
            byte_at=np.array(pos["byte"], dtype=np.intp),
            byte_field=np.repeat(np.arange(nv), widths),
            byte_shift=np.concatenate([_SHIFTS[:w] for w in (0, *widths)]),
            float_at=np.array(pos["double"] + pos["float"], dtype=np.intp),
            int_at=np.array(pos["int"], dtype=np.intp),
            bounds=np.array(bounds, dtype=np.intp),
            span_lo=np.array([seg[c] for c in lo], dtype=np.intp),
            span_hi=np.array([seg[c] for c in hi], dtype=np.intp),
            short=short,
            short_at=np.array([starts[spans[j]] for j in short], dtype=np.intp),
            long=long,
            long_at=np.array([starts[spans[j]] + b for j in long for b in range(8)], np.intp),
        )
        self._cache[widths] = out
        return out

    def encode(self, ints: np.ndarray, floats: np.ndarray) -> bytes:
        """The rows of ``ints`` (n, int columns) and ``floats`` (n, float columns), concatenated."""
        n = len(ints)
        if n == 0:
            return b""
        u = np.ascontiguousarray(ints[:, self._columns("varint")], dtype=np.int64).view(np.uint64)
        widths = np.searchsorted(_THRESHOLDS, u.max(axis=0), side="right") + 1
        widths[~u.any(axis=0)] = 0  # a field that is 0 in every row takes no bytes
        lay = self._layout(tuple(widths.tolist()))
        row = np.repeat(lay.row[None, :], n, axis=0)
        keep = np.ones(row.shape, dtype=bool)
        f = np.ascontiguousarray(floats[:, self._columns("float")], dtype="<f8")
        nd = len(lay.key_at) - u.shape[1]
        # proto3: a field at its default (0, +0.0) is left out, key and all
        keep[:, lay.key_at] = np.concatenate([u != 0, f[:, :nd].view(np.uint64) != 0], axis=1)
        # a varint is 7 bits a byte, low bits first, the top bit set on all but the last;
        # the byte of rank r is kept where the value shifted right by 7r is not 0
        shifted = u[:, lay.byte_field] >> lay.byte_shift
        keep[:, lay.byte_at] = shifted != 0
        row[:, lay.byte_at] = np.where(shifted > 0x7F, shifted | 0x80, shifted).astype(np.uint8)
        row[:, lay.float_at] = f.view(np.uint8)
        keep[:, lay.float_at[: 8 * nd]] = np.repeat(keep[:, lay.key_at[u.shape[1] :]], 8, axis=1)
        if len(lay.int_at):
            values = np.ascontiguousarray(ints[:, self._columns("raw_int")], dtype="<i8")
            row[:, lay.int_at] = values.view(np.uint8)
        if len(lay.short) or len(lay.long):
            counts = np.zeros((n, len(lay.bounds) + 1), dtype=np.int64)
            np.cumsum(
                np.add.reduceat(keep, lay.bounds, axis=1, dtype=np.int64), axis=1, out=counts[:, 1:]
            )
            spans = counts[:, lay.span_hi] - counts[:, lay.span_lo]
            if len(lay.short):
                short = spans[:, lay.short]
                if short.max() >= 128:
                    raise ValueError("a sub-message of 128 bytes or more")
                row[:, lay.short_at] = short
            if len(lay.long):
                long = np.ascontiguousarray(spans[:, lay.long], dtype="<i8")
                row[:, lay.long_at] = long.view(np.uint8)
        return row[keep].tobytes()


@dataclass
class _Layout:
    row: np.ndarray  # (width,) uint8: the constant bytes in place, zeros elsewhere
    key_at: np.ndarray  # columns of the keys of varint fields, then of double fields
    byte_at: np.ndarray  # columns of the varint bytes; of each, its field and 7 * rank
    byte_field: np.ndarray
    byte_shift: np.ndarray
    float_at: np.ndarray  # columns of the 8 bytes of each double field, then raw floats
    int_at: np.ndarray  # columns of raw ints (8 bytes each)
    bounds: np.ndarray  # columns where a segment starts (every span edge)
    span_lo: np.ndarray  # each span: its first segment and the segment after its last
    span_hi: np.ndarray
    short: np.ndarray  # spans with a 1-byte length, and their columns
    short_at: np.ndarray
    long: np.ndarray  # spans with an 8-byte length; long_at: 8 columns each, in order
    long_at: np.ndarray
