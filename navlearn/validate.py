"""Checks at the boundary: what a file or a value must be before the rest of navlearn
trusts it (docs/design.md, "Hostile input").

Every check raises one of :mod:`navlearn.errors`' expected errors with a message that
names the file and the record, key or field, so the command line prints it as one line.
From here on the code may trust what it was given: a Q-table is a finite float array of
shape (n_states, 9), visit counts are non-negative integers of the same shape, a state
list holds states of the space, and an ``.npy`` attachment was refused before NumPy
allocated anything its header claimed beyond what the bytes hold.
"""

from __future__ import annotations

import ast
import io
import math
import os
import re
import stat
import struct
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.codes import N_ACTIONS
from navlearn.errors import FieldError, OutputError, RecordingError

# -- .npy bytes ----------------------------------------------------------------------


def _npy_header(data: bytes) -> tuple[tuple[int, ...], np.dtype, bool, int]:
    """(shape, dtype, fortran_order, header end) of ``.npy`` bytes; ValueError if bad.

    Parsed by hand (the header is a Python literal) so that no shape it claims is ever
    handed to NumPy before it is checked against the bytes."""
    if len(data) < 10 or data[:6] != b"\x93NUMPY":
        raise ValueError("no .npy magic")
    major = data[6]
    if major == 1:
        (hlen,), at = struct.unpack_from("<H", data, 8), 10
    elif major in (2, 3):
        if len(data) < 12:
            raise ValueError("a cut header")
        (hlen,), at = struct.unpack_from("<I", data, 8), 12
    else:
        raise ValueError(f"unknown .npy format version {major}")
    if hlen > 1 << 16 or at + hlen > len(data):
        raise ValueError("a header longer than the file")
    try:
        head = ast.literal_eval(data[at : at + hlen].decode("utf-8" if major == 3 else "latin1"))
    except (ValueError, SyntaxError, MemoryError, RecursionError, UnicodeDecodeError):
        raise ValueError("a header that is not a Python literal") from None
    if not isinstance(head, dict) or set(head) != {"descr", "fortran_order", "shape"}:
        raise ValueError("a header without exactly descr, fortran_order and shape")
    shape, fortran = head["shape"], head["fortran_order"]
    if not isinstance(shape, tuple) or not all(
        isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
    ):
        raise ValueError(f"shape {shape!r} is not a tuple of sizes")
    if len(shape) > 32 or not isinstance(fortran, bool):
        raise ValueError("a malformed header")
    if not isinstance(head["descr"], str):
        raise ValueError("a structured dtype (navlearn's tables are plain arrays)")
    try:
        dtype = np.dtype(head["descr"])
    except (TypeError, ValueError):
        raise ValueError(f"dtype {head['descr']!r} is not a NumPy dtype") from None
    return shape, dtype, fortran, at + hlen


def load_npy_file(
    path: str | Path, where: str, error: type[Exception] = RecordingError
) -> np.ndarray:
    """The array in an ``.npy`` file, checked as :func:`load_npy` checks bytes, before
    more than its header is read."""
    regular_file(path, ".npy table", error)
    with open(path, "rb") as f:
        head = f.read(12 + (1 << 16))
        size = os.fstat(f.fileno()).st_size
    try:
        shape, dtype, _fortran, start = _npy_header(head)
    except ValueError as exc:
        raise error(f"{where}: not a .npy array: {exc}") from None
    _check_npy(shape, dtype, size - start, where, error)
    return _load_checked(path, where, error)


def _check_npy(shape: tuple[int, ...], dtype: np.dtype, have: int, where: str, error: type) -> None:
    if dtype.hasobject or dtype.kind not in "biuf":
        raise error(f"{where}: dtype {dtype} (navlearn's tables are numbers)")
    need = math.prod(shape) * dtype.itemsize
    if need != have:
        raise error(
            f"{where}: its header claims shape {shape} of {dtype} ({need} bytes) "
            f"but {have} bytes follow it"
        )


def _load_checked(
    source: str | Path | io.BytesIO, where: str, error: type[Exception]
) -> np.ndarray:
    """``np.load`` of ``.npy`` bytes whose header :func:`_check_npy` accepted."""
    try:
        # an ndarray: np.load returns something else only for .npz or pickles, refused above
        array: np.ndarray = np.load(source, allow_pickle=False)
    except (ValueError, OSError, EOFError) as exc:
        raise error(f"{where}: not a .npy array: {exc}") from None
    return array


def load_npy(data: bytes, where: str) -> np.ndarray:
    """The array in ``.npy`` bytes, refused (:class:`RecordingError`) when the header is
    malformed, names an object or structured dtype, or claims more bytes than follow it."""
    try:
        shape, dtype, _fortran, start = _npy_header(data)
    except ValueError as exc:
        raise RecordingError(f"{where}: not a .npy array: {exc}") from None
    _check_npy(shape, dtype, len(data) - start, where, RecordingError)
    return _load_checked(io.BytesIO(data), where, RecordingError)


# -- tables --------------------------------------------------------------------------


def q_table(
    q: Any, n_states: int, where: str, error: type[Exception] = RecordingError
) -> np.ndarray:
    """``q`` as float64 (n_states, 9), or ``error``: not a float array of that shape, or
    not finite (a NaN Q-value has no greedy action)."""
    if not isinstance(q, np.ndarray) or q.dtype.kind != "f" or q.shape != (n_states, N_ACTIONS):
        got = f"{q.dtype} {q.shape}" if isinstance(q, np.ndarray) else type(q).__name__
        raise error(
            f"{where}: a Q-table must be a float array of shape ({n_states}, {N_ACTIONS}), got {got}"
        )
    if not np.isfinite(q).all():
        bad = np.argwhere(~np.isfinite(q))[0].tolist()
        raise error(f"{where}: Q-values must be finite, Q{tuple(bad)} is {q[tuple(bad)]}")
    return q.astype(np.float64, copy=False)


def visit_table(v: Any, n_states: int, where: str) -> np.ndarray:
    """``v`` as int64 (n_states, 9) counts, or :class:`RecordingError`."""
    if not isinstance(v, np.ndarray) or v.shape != (n_states, N_ACTIONS):
        got = v.shape if isinstance(v, np.ndarray) else type(v).__name__
        raise RecordingError(
            f"{where}: visit counts must have shape ({n_states}, {N_ACTIONS}), got {got}"
        )
    if v.dtype.kind not in "biu":
        raise RecordingError(f"{where}: visit counts must be integers, got {v.dtype}")
    if v.size and v.min() < 0:
        raise RecordingError(f"{where}: visit counts must be >= 0, got {v.min()}")
    return v.astype(np.int64, copy=False)


def state_list(s: Any, n_states: int, where: str) -> np.ndarray:
    """``s`` as an int64 vector of states in 0..n_states-1, or :class:`RecordingError`."""
    if not isinstance(s, np.ndarray) or s.ndim != 1 or s.dtype.kind not in "iu":
        got = f"{s.dtype} {s.shape}" if isinstance(s, np.ndarray) else type(s).__name__
        raise RecordingError(f"{where}: a state list must be a 1-D integer array, got {got}")
    if s.size and (s.min() < 0 or s.max() >= n_states):
        raise RecordingError(f"{where}: states must lie in 0..{n_states - 1}")
    return s.astype(np.int64, copy=False)


# -- metadata ------------------------------------------------------------------------

_NUMBER = (int, float)
# the navlearn metadata record's keys that navlearn reads, and what their JSON must be
METADATA_TYPES: dict[str, tuple[type, ...]] = {
    "version": (str,),
    "phase": (str,),
    "world": (str,),
    "layout": (str,),
    "world_data": (dict,),
    "seed": (int,),
    "alpha": _NUMBER,
    "gamma": _NUMBER,
    "beta": (*_NUMBER, type(None)),
    "epsilon": (dict,),
    "quantizer": (dict,),
    "config": (dict,),
    "parent": (str,),
    "parent_sha256": (str,),
    "lineage": (list,),
    "rs_p": (*_NUMBER, type(None)),
    "rs_c": (*_NUMBER, type(None)),
    "rs_d": (*_NUMBER, type(None)),
    "purpose": (str,),
    "policy_label": (str,),
    "policy_file": (str,),
}
RESULT_TYPES: dict[str, tuple[type, ...]] = {
    "policy": (str,),
    "policy_episodes": (int,),
    "policy_success_rate": (*_NUMBER, type(None)),
    "final_success_rate": (*_NUMBER, type(None)),
    "greedy_success_rate": (*_NUMBER, type(None)),
    "curve": (list,),
    "reached_rs_d": (bool,),
    "policy_trials": (int,),
    "explore_restarts": (list,),
}
POLICY_NAMES = ("q_final.npy", "q_best.npy", "q_initial.npy", "q_policy.npy")
# the rates a recording states: each a fraction of trials
RATES = ("rs_p", "rs_c", "rs_d", "policy_success_rate", "final_success_rate", "greedy_success_rate")
# the labels evaluations give their policies: P1, P2... (Table 2), N1... and M_<world>
# (the baselines' naive transfer and modules)
POLICY_LABEL = re.compile(r"[PN][1-9][0-9]{0,5}|M_[A-Za-z0-9._-]{1,64}")


def _kind(t: tuple[type, ...]) -> str:
    names = {dict: "a JSON object", list: "a JSON array", str: "a string", int: "an integer"}
    names[bool] = "true or false"
    names.update({float: "a number", type(None): "null"})
    return " or ".join(dict.fromkeys(names[x] for x in t if not (x is int and float in t)))


def metadata(values: dict[str, Any], types: dict[str, tuple[type, ...]], where: str) -> None:
    """Check the decoded values of a metadata record against ``types``."""
    for key, want in types.items():
        if key not in values:
            continue
        v = values[key]
        ok = isinstance(v, want) and not (isinstance(v, bool) and bool not in want)
        if ok and isinstance(v, float) and not math.isfinite(v):
            ok = False
        if not ok:
            text = repr(v)
            text = text if len(text) <= 40 else text[:37] + "..."
            raise FieldError(f"{where}: {key} must be {_kind(want)}, got {text}")
    for key in RATES:
        v = values.get(key)
        if key in types and isinstance(v, int | float) and not 0.0 <= v <= 1.0:
            raise FieldError(f"{where}: {key} must be a rate from 0 to 1, got {v!r}")
    label = values.get("policy_label")
    if types is METADATA_TYPES and label is not None and not POLICY_LABEL.fullmatch(label):
        shown = printable(label[:40])
        raise FieldError(
            f"{where}: policy_label must be a label navlearn writes (P1, P2, ..., N1, ..., "
            f"M_<world>), got {shown!r}"
        )
    if types is RESULT_TYPES:
        for i, t in enumerate(values.get("explore_restarts", [])):
            if not isinstance(t, int) or isinstance(t, bool):
                raise FieldError(f"{where}: explore_restarts[{i}] must be an integer")
    if types is METADATA_TYPES:
        for i, item in enumerate(values.get("lineage", [])):
            if not isinstance(item, dict):
                raise FieldError(f"{where}: lineage[{i}] must be a JSON object")
        for k in ("config", "epsilon"):
            for name, v in values.get(k, {}).items():
                if isinstance(v, float) and not math.isfinite(v):
                    raise FieldError(f"{where}: {k}.{name} must be finite, got {v}")


# -- files ---------------------------------------------------------------------------

_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))  # fmt: skip


def file_kind(mode: int) -> str:
    """What a path that is not a regular file is, in words."""
    return next((name for test, name in _KINDS if test(mode)), "not a regular file")


def regular_file(path: str | Path, what: str, error: type[Exception] = RecordingError) -> Path:
    """``path`` if it is a regular file (links followed); anything else is refused at
    once, before an open that would block (a FIFO) or read for ever (a device)."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise error(f"{p}: no such file") from None
    except (OSError, ValueError) as exc:
        raise error(f"{p}: cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise error(f"{p}: a folder, not a {what}")
    if not stat.S_ISREG(st.st_mode):
        raise error(f"{p}: {file_kind(st.st_mode)}, not a {what}; navlearn reads regular files")
    return p


# -- outputs -------------------------------------------------------------------------


def same_file(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name one file: the same real path, or the same inode (a hard link)."""
    try:
        if os.path.realpath(a) == os.path.realpath(b):
            return True
        sa, sb = os.stat(a), os.stat(b)
    except (OSError, ValueError):
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def output_path(out: str | Path, force: bool, inputs: Iterable[str | Path | None] = ()) -> Path:
    """``out``, refused when it names one of ``inputs`` (``force`` never allows that),
    when it is a folder, or when it exists and ``force`` is not given."""
    p = Path(out)
    for i in inputs:
        if i is not None and same_file(p, i):
            raise OutputError(f"{p}: is an input of this command ({i}); write somewhere else")
    if p.is_dir():
        raise IsADirectoryError(f"{p} is a directory")
    writable_path(p)
    if p.exists() and not force:
        raise FileExistsError(f"{p} exists (use --force to overwrite)")
    return p


def writable_path(p: Path) -> None:
    """Refuse to write onto anything but a regular file or a new path (a device node, a
    FIFO or a socket would be replaced, or block the writer)."""
    try:
        st = os.stat(p)
    except (OSError, ValueError):
        return
    if not stat.S_ISREG(st.st_mode) and not stat.S_ISDIR(st.st_mode):
        raise OutputError(
            f"{p}: {file_kind(st.st_mode)}; navlearn writes only regular files or new paths"
        )


def input_files(*values: str | Path | None) -> list[Path]:
    """The values that name existing files (a world may be a built-in name, not a file)."""
    return [Path(v) for v in values if v is not None and Path(v).is_file()]


# -- text ----------------------------------------------------------------------------


def file_part(text: str) -> str:
    """``text`` as a part of a file name or an entity path: letters, digits, - and _
    kept, every other character _."""
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in text)


def printable(text: Any) -> str:
    """``text`` with control characters escaped, safe to print to a terminal."""
    s = str(text)
    if s.isprintable():
        return s
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in s)
