"""Golden check: run a tiny, deterministic navlearn pipeline and digest what it wrote.

For behaviour-preserving refactors: store the digests of the code before, run again after
and compare. The same code must give the same digests (checked: two runs in a row agree).

Usage::

    python tools/golden.py --out /tmp/golden1 --write docs/golden.json   # store
    python tools/golden.py --out /tmp/golden2 --check docs/golden.json   # compare
    python tools/golden.py --out /tmp/golden3                            # just DIR/golden.json

``--out DIR`` must not exist or be empty; ``--write`` refuses to overwrite without
``--force``; ``--check`` prints every mismatch and exits 1 if there is one.

The pipeline (each a ``navlearn`` CLI subprocess run with DIR as its working directory,
so the relative paths that recordings and JSON hold are the same wherever DIR is;
``--noise off``, fixed seeds, tiny budgets, ``--json`` where the command has it):

1. ``train --world E1 --trials 300 --eval-every 100 --eval-trials 50 --seed 0``
2. ``run --world E2 --policy train.mcap --trials 60 --seed 1`` (21 collisions to relearn)
3. ``relearn run.mcap --max-trials 200 --seed 2 --rs-prev 0.9``
4. ``adapt --worlds E1,E2 -o adapt --seed 0 --learn-trials 200 --reference rs
   --relearn-trials 100 --eval-trials 50`` (against RS = 0.9 the monitor sees P1's drop
   in E2, so the run applies, relearns and evaluates)
5. ``view relearn.mcap --save view.rrd``

Every file written gets a digest in DIR/golden.json: ``.mcap`` (also those in DIR/adapt),
``.rrd``, ``.json`` (adapt's table2.json), the JSON each command printed (saved as
``STEP.stdout.json``), and any other file (raw bytes, e.g. table2.md).

What a digest leaves out, and why (everything else is in it):

* Wall-clock keys, in MCAP Metadata records (values that are JSON objects or lists are
  parsed and stripped recursively) and in the printed JSON: a key whose ``_``-separated
  words include one of ``WALL_CLOCK_WORDS`` (``wall_time`` in every result, ``seconds`` in
  ``view --json``; the rest are there for fields that may come). Not a bare ``time``
  word: ``time_limit`` is a world parameter.
* SHA-256 of other files (``parent_sha256``, ``lineage[].sha256``): those files hold
  wall_time, so their hashes differ between identical runs. Each is replaced by whether
  it matches the referenced file (resolved beside the recording): ``ok``, ``mismatch``
  or ``missing``.
* MCAP fields that are offsets or lengths of, or CRCs over, bytes that hold wall-clock
  text: the ``navlearn.result`` metadata, the last record of the data section, holds
  ``wall_time`` as a float whose text length varies from run to run, so everything
  after it moves. Two identical runs differ (checked record by record, field by field)
  in exactly ``MetadataIndex.length``, ``SummaryOffset.group_start`` and the three
  ``Footer`` fields (``summary_start``, ``summary_offset_start``, ``summary_crc``): those
  are left out (``MCAP_EXCLUDED``). Kept because they do not differ: chunk, attachment
  and metadata offsets (they come before), ``SummaryOffset.group_length`` and
  ``DataEnd.data_section_crc`` (navlearn writes 0). The records are read with
  ``mcap.stream_reader.StreamReader`` (chunks decompressed: messages and message
  indexes are hashed, not compressed bytes).
* In the .rrd (read back with ``rerun.chunk.RrdReader``): row ids, the ``log_time`` /
  ``log_tick`` timelines, Timestamp components (``RecordingInfo:start_time``), store ids,
  and chunk ids and boundaries (rows are hashed one by one, sorted, per entity). The
  blueprint's random view and container UUIDs are replaced by a digest of what they name
  (Merkle-style), so the layout is still checked.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any

WALL_CLOCK_WORDS = frozenset(
    {
        "wall",
        "clock",
        "elapsed",
        "seconds",
        "started",
        "finished",
        "created",
        "date",
        "host",
        "hostname",
        "timestamp",
        "duration",
    }
)

# record type -> fields left out of its digest: those two identical runs differ in, because
# they are offsets/lengths of, or CRCs over, the wall-clock text of navlearn.result
MCAP_EXCLUDED: dict[str, frozenset[str]] = {
    "MetadataIndex": frozenset({"length"}),
    "SummaryOffset": frozenset({"group_start"}),
    "Footer": frozenset({"summary_start", "summary_offset_start", "summary_crc"}),
}

CLI = "from navlearn.cli.app import main; main(prog_name='navlearn')"
QUIET = ["--noise", "off", "-q"]
STEPS: list[tuple[str, list[str]]] = [
    (
        "train",
        ["train", "--world", "E1", "--trials", "300", "--eval-every", "100"]
        + ["--eval-trials", "50", "--seed", "0", *QUIET, "--writer", "inline"]
        + ["-o", "train.mcap", "--json"],
    ),
    (
        "run",
        ["run", "--world", "E2", "--policy", "train.mcap", "--trials", "60", "--seed", "1"]
        + [*QUIET, "--writer", "inline", "-o", "run.mcap", "--json"],
    ),
    (
        "relearn",
        ["relearn", "run.mcap", "-o", "relearn.mcap", "--relearn-trials", "200", "--seed", "2"]
        + [*QUIET, "--writer", "inline", "--rs-prev", "0.9", "--preset", "paper-strict"]
        + ["--json"],
    ),
    (
        "adapt",
        ["adapt", "--worlds", "E1,E2", "-o", "adapt", "--seed", "0", "--learn-trials", "200"]
        + ["--reference", "rs", "--relearn-trials", "100", "--eval-trials", "50", *QUIET]
        + ["--preset", "paper-strict", "--json"],
    ),
    ("view", ["view", "relearn.mcap", "--save", "view.rrd", "--json"]),
]

UUID = re.compile(r"[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}")
GOLDEN = "golden.json"


# -- wall-clock keys -------------------------------------------------------------------------


def is_wall_clock(key: str) -> bool:
    """Whether a key names a wall-clock figure: one of its words is in WALL_CLOCK_WORDS."""
    return any(w in WALL_CLOCK_WORDS for w in re.split(r"[_\-\s.]+", key.lower()))


def strip_wall_clock(value: Any) -> Any:
    """``value`` without wall-clock keys, recursively through dicts and lists; a string that
    holds a JSON object or list is parsed, stripped and, if that removed something,
    re-serialized (canonically), else kept as it was."""
    if isinstance(value, dict):
        return {k: strip_wall_clock(v) for k, v in value.items() if not is_wall_clock(str(k))}
    if isinstance(value, list | tuple):
        return [strip_wall_clock(v) for v in value]
    if isinstance(value, str) and value[:1] in ("{", "["):
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            return value
        stripped = strip_wall_clock(parsed)
        return value if stripped == parsed else canonical_json(stripped)
    return value


def check_file_hashes(value: Any, base: Path) -> Any:
    """``value`` with every SHA-256 of another file (``X_sha256`` beside ``X``, or ``sha256``
    beside ``file``) replaced by ``ok``, ``mismatch`` or ``missing`` against that file,
    resolved in ``base``; JSON strings are handled as in ``strip_wall_clock``."""
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            ref = _hash_of(k)
            if ref is not None and isinstance(v, str) and isinstance(value.get(ref), str):
                path = base / value[ref]
                if not path.is_file():
                    out[k] = "missing"
                else:
                    out[k] = "ok" if file_sha256(path) == v else "mismatch"
            else:
                out[k] = check_file_hashes(v, base)
        return out
    if isinstance(value, list | tuple):
        return [check_file_hashes(v, base) for v in value]
    if isinstance(value, str) and value[:1] in ("{", "["):
        try:
            parsed = json.loads(value)
        except json.JSONDecodeError:
            return value
        checked = check_file_hashes(parsed, base)
        return value if checked == parsed else canonical_json(checked)
    return value


def _hash_of(key: str) -> str | None:
    """The key naming the file whose SHA-256 ``key`` holds, if it holds one."""
    if key == "sha256":
        return "file"
    return key.removesuffix("_sha256") if key.endswith("_sha256") else None


def file_sha256(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), ensure_ascii=False)


# -- digests ---------------------------------------------------------------------------------


def _feed(h: Any, value: Any) -> None:
    """Hash ``value`` unambiguously (type tag, length, content)."""
    if isinstance(value, bytes | bytearray | memoryview):
        b = bytes(value)
        h.update(b"b%d:" % len(b))
        h.update(b)
    elif isinstance(value, str):
        b = value.encode()
        h.update(b"s%d:" % len(b))
        h.update(b)
    elif value is None:
        h.update(b"n")
    elif isinstance(value, bool):
        h.update(b"T" if value else b"F")
    elif isinstance(value, int):
        h.update(b"i%d;" % value)
    elif isinstance(value, float):
        h.update(b"f" + repr(value).encode() + b";")
    elif isinstance(value, dict):
        h.update(b"d%d:" % len(value))
        for k in sorted(value):
            _feed(h, k)
            _feed(h, value[k])
    elif isinstance(value, list | tuple):
        h.update(b"l%d:" % len(value))
        for v in value:
            _feed(h, v)
    else:
        raise TypeError(f"cannot digest {type(value).__name__}")


EXCLUDED = object()


IGNORED: set[str] = set()  # metadata records left out as if never written (--ignore-record)


def _without_ignored(records: list[Any]) -> list[Any]:
    """The records as a file without the IGNORED metadata records would have them: those
    records and their index entries gone, the counts and group lengths that include
    them made smaller (an index entry is 29 bytes and its name)."""
    out, metadata, index_bytes = [], 0, 0
    for r in records:
        kind = type(r).__name__
        if kind in ("Metadata", "MetadataIndex") and r.name in IGNORED:
            metadata += kind == "Metadata"
            index_bytes += 29 + len(r.name.encode()) if kind == "MetadataIndex" else 0
            continue
        out.append(r)
    for r in out:
        kind = type(r).__name__
        if kind == "Statistics":
            r.metadata_count -= metadata
        elif kind == "SummaryOffset" and r.group_opcode == 0x0D:  # the metadata indexes
            r.group_length -= index_bytes
    return out


def mcap_records(path: Path) -> Iterator[tuple[str, dict[str, Any]]]:
    """(record type, fields) for every record of an MCAP file, as the digest sees them:
    excluded fields are ``EXCLUDED``, metadata stripped of wall-clock keys, file hashes
    checked."""
    from mcap.stream_reader import StreamReader

    base = path.parent
    with open(path, "rb") as f:
        records = list(StreamReader(f, skip_magic=False).records)
        for record in _without_ignored(records) if IGNORED else records:
            name = type(record).__name__
            skip = MCAP_EXCLUDED.get(name, frozenset())
            out: dict[str, Any] = {}
            for fl in fields(record):
                v = getattr(record, fl.name)
                if fl.name in skip:
                    v = EXCLUDED
                elif name == "Metadata" and fl.name == "metadata":
                    v = check_file_hashes(strip_wall_clock(dict(v)), base)
                out[fl.name] = v
            yield name, out


def mcap_digest(path: str | Path) -> str:
    h = hashlib.sha256()
    for name, rec in mcap_records(Path(path)):
        _feed(h, name)
        for k, v in rec.items():
            _feed(h, k)
            if v is EXCLUDED:
                h.update(b"x")
            else:
                _feed(h, v)
    return h.hexdigest()


def json_digest(value: Any, base: Path | None = None) -> str:
    """Digest of a JSON value without its wall-clock keys (file hashes checked in ``base``)."""
    value = strip_wall_clock(value)
    if base is not None:
        value = check_file_hashes(value, base)
    return hashlib.sha256(canonical_json(value).encode()).hexdigest()


def _plain(value: Any) -> Any:
    """A JSON-able form of a value from ``pyarrow`` ``to_pylist``."""
    if isinstance(value, bytes):
        return {"bytes": value.hex()}
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, float) and value != value:
        return "NaN"
    return value


def rrd_rows(path: Path) -> dict[str, dict[str, list[str]]]:
    """Per store kind and entity path, the rows of an .rrd as canonical JSON strings,
    sorted: every timeline but log_time/log_tick (durations and times as integers) and
    every component but Timestamp ones; no row ids, no chunk boundaries, no store ids.
    Blueprint UUIDs are replaced by a digest of what they name."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    out: dict[str, dict[str, list[str]]] = {}
    for store in reader.recordings() + reader.blueprints():
        rows: dict[str, list[dict[str, Any]]] = {}
        for chunk in reader.stream(store=store):
            if chunk.is_empty:
                continue
            batch = chunk.to_record_batch()
            columns: dict[str, list[Any]] = {}
            for fl, col in zip(batch.schema, batch.columns, strict=True):
                meta = {k.decode(): v.decode() for k, v in (fl.metadata or {}).items()}
                kind = meta.get("rerun:kind")
                if kind == "control" or fl.name in ("log_time", "log_tick"):
                    continue
                if meta.get("rerun:component_type") == "rerun.components.Timestamp":
                    continue
                if kind == "index" and (
                    pa.types.is_duration(col.type) or pa.types.is_timestamp(col.type)
                ):
                    col = col.cast(pa.int64())
                columns[fl.name] = col.to_pylist()
            key = ("static:" if chunk.is_static else "") + chunk.entity_path
            target = rows.setdefault(key, [])
            for i in range(batch.num_rows):
                target.append({k: _plain(v[i]) for k, v in columns.items() if v[i] is not None})
        if store.kind == "blueprint":
            rows = _canonical_blueprint(rows)
        out[f"{store.kind}:{store.application_id}"] = {
            e: sorted(canonical_json(r) for r in rs) for e, rs in sorted(rows.items())
        }
    return out


def _canonical_blueprint(rows: dict[str, list[dict[str, Any]]]) -> dict[str, list[Any]]:
    """The blueprint's entities with each random UUID replaced by a digest of the rows of
    the entity it names and its sub-entities (with their own UUIDs replaced in turn)."""
    owner: dict[str, str] = {}  # uuid -> the entity path it names (/view/<uuid>)
    for e in rows:
        m = UUID.search(e)
        if m and e.endswith(m.group()):
            owner[m.group()] = e
    labels: dict[str, str] = {}

    def label(uuid: str, seen: frozenset[str] = frozenset()) -> str:
        if uuid in labels:
            return labels[uuid]
        if uuid in seen or uuid not in owner:
            return "uuid"
        root = owner[uuid]
        mine = {
            e[len(root) :]: rows[e] for e in sorted(rows) if e == root or e.startswith(root + "/")
        }
        text = canonical_json(replace(mine, seen | {uuid}))
        labels[uuid] = "@" + hashlib.sha256(text.encode()).hexdigest()[:16]
        return labels[uuid]

    def replace(value: Any, seen: frozenset[str] = frozenset()) -> Any:
        if isinstance(value, str):
            return UUID.sub(lambda m: label(m.group(), seen), value)
        if isinstance(value, dict):
            return {replace(k, seen): replace(v, seen) for k, v in value.items()}
        if isinstance(value, list):
            if len(value) == 16 and all(isinstance(b, int) and 0 <= b < 256 for b in value):
                # a UUID as 16 bytes (ViewportBlueprint:root_container)
                s = bytes(value).hex()
                uuid = f"{s[:8]}-{s[8:12]}-{s[12:16]}-{s[16:20]}-{s[20:]}"
                if uuid in owner:
                    return label(uuid, seen)
            return [replace(v, seen) for v in value]
        return value

    return {replace(e): replace(rs) for e, rs in rows.items()}


def rrd_digest(path: str | Path) -> str:
    return hashlib.sha256(canonical_json(rrd_rows(Path(path))).encode()).hexdigest()


def file_digest(path: Path) -> str:
    """The digest of one output, by its kind."""
    if path.suffix == ".mcap":
        return mcap_digest(path)
    if path.suffix == ".rrd":
        return rrd_digest(path)
    if path.suffix == ".json":
        return json_digest(json.loads(path.read_text()), path.parent)
    return file_sha256(path)


def digest_folder(out: Path) -> dict[str, str]:
    """{path relative to ``out``: digest} for every file under ``out`` but golden.json."""
    return {
        p.relative_to(out).as_posix(): file_digest(p)
        for p in sorted(out.rglob("*"))
        if p.is_file() and p.relative_to(out).as_posix() != GOLDEN
    }


# -- the pipeline ----------------------------------------------------------------------------


def run_pipeline(out: Path) -> None:
    env = dict(os.environ, RERUN_ANALYTICS="0", MPLBACKEND="Agg")
    for i, (name, args) in enumerate(STEPS, 1):
        print(f"[{i}/{len(STEPS)}] navlearn {' '.join(args)}", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run(
            [sys.executable, "-c", CLI, *args],
            cwd=out,
            env=env,
            capture_output=True,
            text=True,
            check=False,
        )
        if proc.returncode != 0:
            sys.stderr.write(proc.stdout + proc.stderr)
            raise SystemExit(f"golden: step {name} failed (exit {proc.returncode})")
        json.loads(proc.stdout)  # it printed one JSON object
        (out / f"{name}.stdout.json").write_text(proc.stdout)
        print(f"      done in {time.perf_counter() - t0:.1f} s", flush=True)


def compare(got: dict[str, str], want: dict[str, str]) -> list[str]:
    """One line per output whose digest differs, is missing or is new."""
    lines = []
    for k in sorted(set(got) | set(want)):
        if k not in got:
            lines.append(f"missing: {k}")
        elif k not in want:
            lines.append(f"new: {k}")
        elif got[k] != want[k]:
            lines.append(f"differs: {k}: {got[k][:16]} (stored {want[k][:16]})")
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, required=True, help="output folder (new or empty)")
    ap.add_argument("--check", type=Path, help="compare with this stored golden.json")
    ap.add_argument("--write", type=Path, help="store the digests in this file")
    ap.add_argument("--force", action="store_true", help="let --write overwrite")
    ap.add_argument(
        "--ignore-record", action="append", default=[], metavar="NAME",
        help="digest MCAP files as if this metadata record (e.g. navlearn.run) were not in "
        "them: checks that a change which adds a record leaves every other byte alone",
    )  # fmt: skip
    a = ap.parse_args(argv)
    IGNORED.update(a.ignore_record)
    out: Path = a.out.resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        ap.error(f"--out {a.out} exists and is not an empty folder")
    if a.write and a.write.exists() and not a.force:
        ap.error(f"--write {a.write} exists (--force to overwrite)")
    if a.check and not a.check.is_file():
        ap.error(f"--check {a.check}: no such file")
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    run_pipeline(out)
    print("digesting ...", flush=True)
    digests = digest_folder(out)
    (out / GOLDEN).write_text(json.dumps(digests, indent=1) + "\n")
    print(f"{len(digests)} digests in {out / GOLDEN} ({time.perf_counter() - t0:.1f} s in all)")
    if a.write:
        a.write.write_text(json.dumps(digests, indent=1) + "\n")
        print(f"stored in {a.write}")
    if a.check:
        mismatches = compare(digests, json.loads(a.check.read_text()))
        for line in mismatches:
            print(line)
        if mismatches:
            print(f"golden check FAILED: {len(mismatches)} mismatch(es) against {a.check}")
            return 1
        print(f"golden check passed against {a.check}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
