"""Protobuf messages and MCAP message records encoded many at a time, from NumPy columns.

The recorder writes six small protobuf messages a decision. Building and serialising
them one by one with the protobuf runtime costs about 1.5 us each in Python, which was
most of what recording cost. An episode's decisions all have the same message layout,
so they are encoded here at once, when the episode ends: a :class:`RowTemplate` lists the
pieces of one row (constant bytes, varint and double fields, raw little-endian words,
length prefixes), :meth:`RowTemplate.encode` lays every row of an episode into one byte
matrix with a "keep" mask (proto3 leaves out fields at their default value, and a varint
takes 1 to 10 bytes), fills the length prefixes from the fields' kept lengths, and the
kept bytes in row-major order are the concatenated rows.

The bytes are exactly what the protobuf runtime writes for the same values
(``tests/test_pbcolumns.py`` holds them against ``SerializeToString``): fields in field
number order, defaults omitted, negative int32 as ten-byte varints, a touched sub-message
written even when empty.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

_SHIFTS = np.arange(0, 70, 7, dtype=np.uint64)  # the ten 7-bit groups of a 64-bit varint
# searchsorted(_THRESHOLDS, v, "right") is the bytes of varint v: 0 for 0 (left out), 1..10
_THRESHOLDS = np.array([1 << (7 * i) for i in range(10)], dtype=np.uint64)
_FIELD_BYTES = np.array([0, *range(2, 12)], dtype=np.float64)  # with the (1-byte) key
# OpenBLAS multiplies on one thread up to M N K = 65,536 x 4; the span product stays below
_SINGLE_THREAD_MNK = 262_144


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


def _short_tag(number: int, wire_type: int) -> bytes:
    """The key of a field that may be left out: one byte (field numbers 1..15) here."""
    if not 1 <= number <= 15:
        raise ValueError(f"field {number}: only fields 1..15 can be left out at their default")
    return tag(number, wire_type)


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
        self._input_columns: dict[tuple[str, int], Any] = {}

    def _columns(self, kind: str) -> np.ndarray:
        """The input columns of the pieces of one kind, in order (cached per layout)."""
        key = (kind, len(self.pieces))
        kinds = {"float": ("double", "raw_float"), "int": ("varint", "raw_int")}.get(kind, (kind,))
        if key not in self._input_columns:
            self._input_columns[key] = np.array(
                [c for k in kinds for p in self.pieces if p.kind == k for c in p.columns],
                dtype=np.intp,
            )
        return self._input_columns[key]

    def _float_identity(self) -> bool:
        """Whether the template takes the float columns as they are, each once, in order."""
        key = ("identity", len(self.pieces))
        if key not in self._input_columns:
            cols = self._columns("float").tolist()
            self._input_columns[key] = cols == list(range(len(self.float_columns)))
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
        self.pieces.append(_Piece("varint", _short_tag(number, 0), (self.int_columns[column],)))

    def double_field(self, number: int, column: str) -> None:
        """A double field from float column ``column``; left out at +0.0 (as proto3 does)."""
        self.pieces.append(_Piece("double", _short_tag(number, 1), (self.float_columns[column],)))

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
        # A span's length is its fixed bytes (consts, prefixes, raw words) plus the kept
        # bytes of the varint and double fields inside it (encode: a product with the
        # span x field membership matrix, over the few fields, not every byte of the row).
        spans = [k for k, p in enumerate(pieces) if p.kind == "len"]
        if not {pieces[k].size for k in spans} <= {1, 8}:
            raise ValueError("length prefixes are 1 or 8 bytes")
        spans.sort(key=lambda k: pieces[k].size)  # 1-byte lengths first, then 8-byte
        n_short = sum(1 for k in spans if pieces[k].size == 1)
        # the fields' lengths come as varints then doubles (see encode)
        order = [k for k, p in enumerate(pieces) if p.kind == "varint"]
        order += [k for k, p in enumerate(pieces) if p.kind == "double"]
        rank = {k: i for i, k in enumerate(order)}

        def fixed(k: int) -> int:
            p = pieces[k]
            if p.kind == "const":
                return len(p.data)
            if p.kind == "len":
                return p.size
            return 8 * len(p.columns) if p.kind in ("raw_int", "raw_float") else 0

        # which fields each span holds (columns in encode's order: varints, then doubles)
        member = np.zeros((len(spans), len(order)))
        span_fixed = []
        for i, k in enumerate(spans):
            inside = range(k + 1, pieces[k].end)
            span_fixed.append(sum(fixed(j) for j in inside))
            member[i, [rank[j] for j in inside if j in rank]] = 1.0
        short_at = [starts[k] for k in spans[:n_short]]
        long_at = [starts[k] + b for k in spans[n_short:] for b in range(8)]
        keys = [starts[k] for k in order]  # varint keys, then double keys
        out = _Layout(
            row=np.frombuffer(bytes(row), dtype=np.uint8),
            # encode writes one block of values and one block of keep flags, each in
            # the order of these positions
            write_at=np.array(
                pos["byte"] + pos["double"] + pos["float"] + pos["int"] + short_at + long_at,
                dtype=np.intp,
            ),
            keep_at=np.array(keys + pos["byte"] + pos["double"], dtype=np.intp),
            byte_field=np.repeat(np.arange(nv), widths),
            byte_shift=np.concatenate([_SHIFTS[:w] for w in (0, *widths)]),
            spans=member,
            block=max(1, _SINGLE_THREAD_MNK // max(1, member.size)),
            span_fixed=np.array(span_fixed, dtype=np.float64)[:, None],
            n_short=n_short,
        )
        self._cache[widths] = out
        return out

    def encode(self, ints: np.ndarray, floats: np.ndarray) -> bytes:
        """The rows of ``ints`` (n, int columns) and ``floats`` (n, float columns), concatenated."""
        return self.encode_with_lengths(ints, floats)[0]

    def encode_with_lengths(self, ints: np.ndarray, floats: np.ndarray) -> tuple[bytes, np.ndarray]:
        """:meth:`encode`'s bytes, and the values of the 8-byte length prefixes (the MCAP
        record lengths), (n, spans) int64 in the order the spans were begun: from them a
        record's offset in the rows is a cumulative sum (the MCAP message index).

        About thirty NumPy calls whatever the number of rows: in a training run they run
        once an episode, cold, and their number is what costs (a 2-D fancy assignment
        costs some 5 us however few its elements); so the values are written into the row
        matrix by one assignment and the keep flags by another.
        """
        n = len(ints)
        if n == 0:
            return b"", np.zeros((0, 0), np.int64)
        # the varint columns, then the raw 8-byte ones, in one gather
        g = ints.take(self._columns("int"), axis=1).astype("<i8", copy=False)
        nv = len(self._columns("varint"))
        u = g[:, :nv].view(np.uint64)
        nbytes = np.searchsorted(_THRESHOLDS, u, side="right")  # 0 for a 0, else 1..10
        lay = self._layout(tuple(nbytes.max(axis=0).tolist()))
        f = floats  # used as it is when it is in the template's order
        if not (self._float_identity() and f.dtype == "<f8" and f.flags.c_contiguous):
            f = np.ascontiguousarray(floats[:, self._columns("float")], dtype="<f8")
        nd = len(self._columns("double"))
        # proto3: a field at its default (0, +0.0) is left out, key and all
        present = f[:, :nd].view(np.uint64) != 0
        # a varint is 7 bits a byte, low bits first, the top bit set on all but the last;
        # the byte of rank r is kept where the value shifted right by 7r is not 0
        shifted = u[:, lay.byte_field] >> lay.byte_shift
        values = [
            np.where(shifted > 0x7F, shifted | 0x80, shifted).astype(np.uint8),
            f.view(np.uint8),
            g[:, nv:].view(np.uint8),
        ]
        if len(lay.spans):
            # each field's kept bytes (key and value), a row a field, varints then doubles;
            # a span's length is its fixed bytes plus the kept bytes of its fields: one
            # small product, (spans x fields) @ (fields x rows), in blocks of rows that
            # keep it under OpenBLAS's threading threshold (M N K <= 262,144), whose
            # threads would cost more on a busy core than the whole encoding
            kept = np.concatenate([_FIELD_BYTES[nbytes.T], 9.0 * present.T])
            b = lay.block
            spans = np.concatenate([lay.spans @ kept[:, i : i + b] for i in range(0, n, b)], axis=1)
            spans += lay.span_fixed
            short = spans[: lay.n_short]
            if lay.n_short and short.max() >= 128:
                raise ValueError("a sub-message of 128 bytes or more")
            values.append(short.T.astype(np.uint8))
            long = np.ascontiguousarray(spans[lay.n_short :].T, "<i8")
            values.append(long.view(np.uint8))
        else:
            long = np.zeros((n, 0), np.int64)
        row = np.repeat(lay.row[None, :], n, axis=0)
        row[:, lay.write_at] = np.concatenate(values, axis=1)
        keep = np.ones(row.shape, dtype=bool)
        keep[:, lay.keep_at] = np.concatenate(
            [nbytes != 0, present, shifted != 0, np.repeat(present, 8, axis=1)], axis=1
        )
        return row[keep].tobytes(), long


@dataclass
class _Layout:
    row: np.ndarray  # (width,) uint8: the constant bytes in place, zeros elsewhere
    write_at: np.ndarray  # columns of varint bytes, doubles and raw floats, raw ints, lengths
    keep_at: np.ndarray  # columns of the keys (varints, doubles), varint bytes, double bytes
    byte_field: np.ndarray  # each varint byte: its field and 7 * its rank
    byte_shift: np.ndarray
    spans: np.ndarray  # (spans, fields) 1 where a span holds a field (varints, doubles)
    block: int  # rows per span product, under OpenBLAS's single-thread size
    span_fixed: np.ndarray  # (spans, 1) each span's bytes other than the fields'
    n_short: int  # spans with a 1-byte length (first), then those with 8 bytes
