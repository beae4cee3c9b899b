"""Export throughput: decisions per second and peak memory of ``navlearn export`` (issue 17),
beside ``view --save`` on the same file.

The recording is ``tools/bench_view.py``'s synthetic one (40 E1 episodes sensed by the
real environment, replayed through the real Recorder until it holds at least
``--decisions``), or ``--input``. Each repeat runs ``export_parquet`` (decisions and the
episodes table) end to end in a fresh process, so peak memory (``ru_maxrss``) is per
repeat; wall time, CPU time and memory are medians over the repeats. ``--view`` times
``view(..., save=out.rrd)`` on the same file, as ``bench_view.py`` does.

    python tools/bench_export.py                              # 1,000,000 decisions, 3 repeats
    python tools/bench_export.py --input big.mcap --repeats 5 --view --json
    python tools/bench_export.py --input p1.mcap --minari   # and a Minari dataset of it

``--minari`` also times ``export_minari`` (:mod:`navlearn.replay.minari`, the states,
then ``--raw``) into a temporary ``MINARI_DATASETS_PATH``, each repeat in a fresh
process (the import of minari included), and its ratio to the Parquet export (the
target: at most 2).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

TARGET_DECISIONS_PER_S = 1_000_000
TARGET_PEAK_MB = 500


def _child(recording: str, out: str) -> None:
    """One timed export in this process; prints JSON (seconds, cpu, decisions, peak RSS)."""
    before = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    from navlearn.replay.export import export_parquet

    r = export_parquet([recording], out, episodes_output=out + ".episodes", force=True)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    print(
        json.dumps(
            {
                "seconds": dt,
                "cpu_seconds": (after.ru_utime + after.ru_stime)
                - (before.ru_utime + before.ru_stime),
                "decisions": r.decisions,
                "episodes": r.episodes,
                "row_groups": r.row_groups,
                "parquet_bytes": os.path.getsize(out),
                "peak_rss_mb": after.ru_maxrss / 1024,
            }
        )
    )


def _mcap_child(recording: str) -> None:
    """Decode every message of the recording with mcap's own Python reader and protobuf
    decoder, as a user without navlearn would; prints JSON (seconds, messages, decisions)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    t0 = time.perf_counter()
    messages = decisions = 0
    with open(recording, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, _decoded in reader.iter_decoded_messages():
            messages += 1
            decisions += channel.topic == "/state"
    print(json.dumps({"seconds": time.perf_counter() - t0, "messages": messages,
                      "decisions": decisions}))  # fmt: skip


def _minari_child(recording: str, root: str, raw: bool) -> None:
    """One timed Minari export in this process into a new ``root``; prints JSON
    (seconds, cpu, episodes). Each repeat writes a new dataset folder: replacing one is
    9,000 files to delete first (5 s here, and the file system stays slow for seconds
    after), where the Parquet export replaces one file."""
    os.environ["MINARI_DATASETS_PATH"] = root
    before = resource.getrusage(resource.RUSAGE_SELF)
    t0 = time.perf_counter()
    from navlearn.replay.minari import export_minari

    r = export_minari([recording], "bench/minari-v0", raw=raw)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_SELF)
    size = sum(f.stat().st_size for f in Path(r.path).rglob("*") if f.is_file())
    row = {
        "seconds": dt,
        "cpu_seconds": (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime),
        "decisions": r.decisions,
        "episodes": r.episodes,
        "dataset_bytes": size,
        "peak_rss_mb": after.ru_maxrss / 1024,
    }
    print(json.dumps(row))


def _split(recording: str, out: str) -> None:
    """The two halves of an export timed apart (CPU seconds): decoding the recording into
    columns (navlearn.replay.indexed), then the columns into Parquet row groups."""
    import pyarrow.parquet as pq

    from navlearn.replay import tables
    from navlearn.replay.reader import open_recording

    rec = open_recording(recording)
    c0 = time.process_time()
    batches = list(tables.column_batches(rec))
    c1 = time.process_time()
    with pq.ParquetWriter(out, tables.DECISION_SCHEMA, compression="zstd") as w:
        for c in batches:
            w.write_batch(tables._decisions_batch(rec.path.name, c))
    c2 = time.process_time()
    n = sum(c.decisions for c in batches)
    row = {"decisions": n, "decode_cpu_s": c1 - c0, "write_cpu_s": c2 - c1}
    # the floor under any decoder: every chunk decompressed and its CRC checked, as the
    # readers must, and the same columns written with the other Parquet codecs
    row.update(_chunk_floor(recording))
    for codec in ("snappy", "lz4"):
        c0 = time.process_time()
        with pq.ParquetWriter(out, tables.DECISION_SCHEMA, compression=codec) as w:
            for c in batches:
                w.write_batch(tables._decisions_batch(rec.path.name, c))
        row[f"write_{codec}_cpu_s"] = time.process_time() - c0
    print(json.dumps(row))


def _chunk_floor(recording: str) -> dict[str, float]:
    """CPU seconds to decompress every chunk of ``recording`` and to check their CRCs,
    with no decoding: navlearn's own record walk (``repack``) and decompressor."""
    import struct
    import zlib

    from navlearn.record.repack import _read_records
    from navlearn.replay.layout import OP_CHUNK, decompress

    chunks = []
    with open(recording, "rb") as f:
        f.seek(8)  # after the magic
        for op, body, _raw in _read_records(f, os.path.getsize(recording)):
            if op == OP_CHUNK:  # times, uncompressed size and crc, compression, records
                usize = struct.unpack_from("<Q", body, 16)[0]
                clen = struct.unpack_from("<I", body, 28)[0]
                comp = body[32 : 32 + clen].decode()
                chunks.append((comp, body[40 + clen :], usize))
    c0 = time.process_time()
    plain = [decompress(c, b, u) for c, b, u in chunks]
    c1 = time.process_time()
    for b in plain:
        zlib.crc32(b or b"")
    c2 = time.process_time()
    return {"chunks": len(chunks), "decompress_cpu_s": c1 - c0, "crc_cpu_s": c2 - c1}


def child(kind: str, *args: object) -> dict[str, Any]:
    """Run this script's ``kind`` child in a fresh interpreter; the JSON it printed last."""
    cmd = [sys.executable, __file__, kind, *map(str, args)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def run_once(recording: Path, out: Path, kind: str = "--child") -> dict[str, Any]:
    """Time one export in a fresh interpreter (the import of navlearn.replay.export included)."""
    return child(kind, recording, out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--decisions", type=int, default=1_000_000, help="size of the synthetic file")
    ap.add_argument("--input", type=Path, help="use this recording instead of a synthetic one")
    ap.add_argument("--keep", type=Path, help="write the synthetic recording here and keep it")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--view", action="store_true", help="time view --save on the same file too")
    ap.add_argument("--minari", action="store_true", help="time a Minari export of it too")
    ap.add_argument(
        "--mcap-reader", action="store_true",
        help="time decoding it with mcap's own reader and protobuf decoder too (export's "
        "target: at least 10x that rate)",
    )  # fmt: skip
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--split-child", nargs=2, help=argparse.SUPPRESS)
    ap.add_argument("--minari-child", nargs=3, help=argparse.SUPPRESS)
    ap.add_argument("--mcap-child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(*args.child)
        return
    if args.mcap_child:
        _mcap_child(args.mcap_child)
        return
    if args.minari_child:
        _minari_child(args.minari_child[0], args.minari_child[1], args.minari_child[2] == "raw")
        return
    if args.split_child:
        _split(*args.split_child)
        return
    sys.path.insert(0, str(Path(__file__).parent))
    import bench_view

    say = (lambda *a: print(*a, file=sys.stderr, flush=True)) if args.json else print
    with tempfile.TemporaryDirectory(prefix="bench_export_") as tmp:
        work = Path(tmp)
        if args.input:
            rec = args.input
        else:
            rec = args.keep or work / "synthetic.mcap"
            t0 = time.perf_counter()
            n = bench_view.write_synthetic(rec, args.decisions)
            say(f"wrote {rec}: {n:,} decisions in {time.perf_counter() - t0:.0f} s")
        rows = []
        for k in range(args.repeats):
            load = os.getloadavg()[0]
            r = run_once(rec, work / "out.parquet")
            r["load"] = load
            rows.append(r)
            say(
                f"  export {k + 1}: {r['seconds']:.2f} s, {r['decisions'] / r['seconds']:,.0f} "
                f"decisions/s, CPU {r['cpu_seconds']:.2f} s, peak {r['peak_rss_mb']:.0f} MB "
                f"(load {load:.1f})"
            )
        split = []
        for _ in range(args.repeats):
            r = run_once(rec, work / "split.parquet", "--split-child")
            split.append(r)
            say(
                f"  decode {r['decisions'] / r['decode_cpu_s']:,.0f} decisions per CPU-s, "
                f"columns to Parquet {r['decisions'] / r['write_cpu_s']:,.0f} per CPU-s "
                f"(snappy {r['write_snappy_cpu_s']:.2f}, lz4 {r['write_lz4_cpu_s']:.2f} CPU-s); "
                f"floor: {r['chunks']} chunks decompressed in {r['decompress_cpu_s']:.2f} "
                f"CPU-s, CRCs {r['crc_cpu_s']:.2f} CPU-s"
            )
        minari_rows: dict[str, list[dict[str, Any]]] = {}
        if args.minari:
            for kind in ("state", "raw"):
                minari_rows[kind] = []
                for k in range(args.repeats):
                    load = os.getloadavg()[0]
                    root = str(work / f"minari-{kind}-{k}")
                    r = child("--minari-child", rec, root, kind)
                    r["load"] = load
                    minari_rows[kind].append(r)
                    say(
                        f"  minari ({kind}) {k + 1}: {r['seconds']:.2f} s, {r['episodes']:,} "
                        f"episodes, CPU {r['cpu_seconds']:.2f} s, "
                        f"{r['dataset_bytes'] / 2**20:.1f} MB, peak {r['peak_rss_mb']:.0f} MB "
                        f"(load {load:.1f})"
                    )
        mcap_rows = []
        if args.mcap_reader:
            for k in range(args.repeats):
                r = child("--mcap-child", rec)
                mcap_rows.append(r)
                say(
                    f"  mcap reader {k + 1}: {r['seconds']:.2f} s, "
                    f"{r['messages'] / r['seconds']:,.0f} messages/s, "
                    f"{r['decisions'] / r['seconds']:,.0f} decisions/s"
                )
        view_rows = []
        if args.view:
            for k in range(args.repeats):
                load = os.getloadavg()[0]
                r = bench_view.run_once(rec, work / "out.rrd", 1)
                r["load"] = load
                view_rows.append(r)
                say(
                    f"  view --save {k + 1}: {r['seconds']:.2f} s, "
                    f"{r['decisions'] / r['seconds']:,.0f} decisions/s, CPU {r['cpu_seconds']:.2f}"
                    f" s, peak {r['peak_rss_mb']:.0f} MB (load {load:.1f})"
                )

    def summary(rs: list[dict[str, Any]]) -> dict[str, Any]:
        sec = statistics.median(r["seconds"] for r in rs)
        cpu = statistics.median(r["cpu_seconds"] for r in rs)
        n = rs[0]["decisions"]
        return {
            "decisions": n,
            "median_seconds": sec,
            "decisions_per_s": n / sec,
            "median_cpu_seconds": cpu,
            "decisions_per_cpu_s": n / cpu,
            "median_peak_rss_mb": statistics.median(r["peak_rss_mb"] for r in rs),
            "max_peak_rss_mb": max(r["peak_rss_mb"] for r in rs),
            "load": [r["load"] for r in rs],
            "repeats": rs,
        }

    out: dict[str, Any] = {
        "machine": {
            "python": sys.version.split()[0],
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
        },
        "recording": str(rec),
        "export": summary(rows),
    }
    n = split[0]["decisions"]
    out["split"] = {
        "decode_decisions_per_cpu_s": n / statistics.median(r["decode_cpu_s"] for r in split),
        "write_decisions_per_cpu_s": n / statistics.median(r["write_cpu_s"] for r in split),
        "repeats": split,
    }
    if view_rows:
        out["view_save"] = summary(view_rows)
    if mcap_rows:
        sec = statistics.median(r["seconds"] for r in mcap_rows)
        rate = mcap_rows[0]["decisions"] / sec
        out["mcap_reader"] = {
            "median_seconds": sec,
            "messages_per_s": mcap_rows[0]["messages"] / sec,
            "decisions_per_s": rate,
            "export_ratio": out["export"]["decisions_per_s"] / rate,
            "repeats": mcap_rows,
        }
        say(
            f"mcap's reader: {rate:,.0f} decisions/s; export is "
            f"{out['mcap_reader']['export_ratio']:.1f} x that (target: at least 10)"
        )
    for kind, rs in minari_rows.items():
        out[f"minari_{kind}"] = summary(rs)
        ratio = out[f"minari_{kind}"]["median_seconds"] / out["export"]["median_seconds"]
        out[f"minari_{kind}"]["ratio_to_export"] = ratio
        say(
            f"minari ({kind}): {out[f'minari_{kind}']['median_seconds']:.2f} s median, "
            f"{ratio:.2f} x the Parquet export's {out['export']['median_seconds']:.2f} s "
            f"(target: at most 2)"
        )
    e = out["export"]
    speed = "met" if e["decisions_per_s"] >= TARGET_DECISIONS_PER_S else "MISSED"
    memory = "met" if e["max_peak_rss_mb"] < TARGET_PEAK_MB else "MISSED"
    say(
        f"export: {e['decisions_per_s']:,.0f} decisions/s (target {TARGET_DECISIONS_PER_S:,}: "
        f"{speed}), {e['decisions_per_cpu_s']:,.0f} per CPU-s, peak {e['max_peak_rss_mb']:.0f} MB "
        f"(target < {TARGET_PEAK_MB}: {memory})"
    )
    sp = out["split"]
    say(
        f"  of which: decoding {sp['decode_decisions_per_cpu_s']:,.0f} decisions per CPU-s, "
        f"columns to Parquet {sp['write_decisions_per_cpu_s']:,.0f} per CPU-s"
    )
    if view_rows:
        v = out["view_save"]
        say(
            f"view --save: {v['decisions_per_s']:,.0f} decisions/s, "
            f"{v['decisions_per_cpu_s']:,.0f} per CPU-s, peak {v['max_peak_rss_mb']:.0f} MB"
        )
    if args.json:
        print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
