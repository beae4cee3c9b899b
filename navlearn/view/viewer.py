"""The rerun view of recordings, the command's flow: a reader of MCAP files, never a
passenger in the learner.

:func:`view` reads one or more recordings (docs/recording.md) episode by episode and logs them to a
rerun stream: a viewer it spawns, a web viewer, or an ``.rrd`` file. With several
recordings each goes under its own entity prefix (the file stem), so two policies in one
world can be watched side by side. This module checks the arguments and every file,
opens the stream, and hands each recording to :func:`navlearn.view.rerun_log.log_recording`;
the entity paths and what is logged under them are :mod:`navlearn.view.scene`, the
layout :mod:`navlearn.view.layout`, the drawn shapes :mod:`navlearn.view.drawing`.
"""

from __future__ import annotations

import os
import re
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any
from urllib.parse import quote

from navlearn.errors import RecordingError, ViewerError
from navlearn.replay.reader import open_recording
from navlearn.sim.world import world_from_dict
from navlearn.view.layout import blueprint
from navlearn.view.rerun_log import log_recording

APPLICATION_ID = "navlearn"
BATCH_DECISIONS = 20_000  # decisions per send_columns batch (memory vs. per-call cost)
# per-decision rows of a view, by default (about 780 bytes each in the .rrd with noise):
# the last episodes that fit are shown in full, the ones before as trajectories only
DETAIL_DECISIONS = 100_000


def parse_episodes(text: str | None) -> slice | None:
    """``"0:20"``, ``"5:"``, ``":10"`` or ``"7"`` as a slice of episode positions (None: all)."""
    if text is None or text.strip() in ("", ":"):
        return None
    s = text.strip()
    match = re.fullmatch(r"(\d*)\s*:\s*(\d*)", s)
    if match:
        a, b = match.groups()
        start, stop = int(a) if a else 0, int(b) if b else None
    elif s.isdigit():
        start, stop = int(s), int(s) + 1
    else:
        raise ValueError(f"episodes {text!r}: expected START:STOP, START:, :STOP or N (0-based)")
    if stop is not None and stop <= start:
        raise ValueError(f"episodes {text!r}: STOP must be above START")
    return slice(start, stop)


def entity_prefixes(paths: Sequence[str | Path]) -> list[str]:
    """One entity prefix per recording: empty for one, the (unique) file stems for several."""
    if len(paths) <= 1:
        return [""] * len(paths)
    out: list[str] = []
    for p in paths:
        stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(p).stem) or "rec"
        name, k = stem, 1
        while name in out:
            k += 1
            name = f"{stem}_{k}"
        out.append(name)
    return out


WEB_PORT = 9090  # rerun's default port for the web viewer's page


def web_viewer_url(grpc_url: str, web_port: int = WEB_PORT) -> str:
    """The page to open in a browser for a served stream (the web viewer on ``web_port``,
    told where the data is)."""
    return f"http://localhost:{web_port}/?url={quote(grpc_url, safe=':/')}"


NO_VIEWER_HINT = "save the run with --save FILE.rrd, or serve it with --web"


def spawn_viewer(rr: Any, stream: Any, blueprint: Any) -> None:
    """Start a rerun viewer for ``stream``: the ``rerun`` on PATH, else the one that
    rerun-sdk installed beside this Python (a venv used without activating it, where
    rerun's own lookup fails with a traceback)."""
    if sys.platform.startswith("linux") and not any(
        os.environ.get(v) for v in ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")
    ):
        raise ViewerError(
            f"no display to open the rerun viewer on (DISPLAY unset); {NO_VIEWER_HINT}"
        )
    beside = str(Path(sys.executable).parent)
    exe = shutil.which("rerun") or shutil.which("rerun", path=beside)
    if exe is None:
        raise ViewerError(f"no rerun viewer on PATH or in {beside}; {NO_VIEWER_HINT}")
    try:
        rr.spawn(executable_path=exe, default_blueprint=blueprint, recording=stream)
    except RuntimeError as exc:
        first = (str(exc).strip().splitlines() or ["no reason given"])[0]
        raise ViewerError(f"the rerun viewer did not start ({first}); {NO_VIEWER_HINT}") from None


def view(
    paths: Sequence[str | Path] | str | Path,
    episodes: slice | None = None,
    stride: int = 1,
    save: str | Path | None = None,
    web: bool = False,
    spawn: bool = True,
    *,
    batch: int = BATCH_DECISIONS,
    fast: bool = True,
    web_port: int = WEB_PORT,
    grpc_port: int | None = None,
    open_browser: bool = False,
    detail: int | None = DETAIL_DECISIONS,
) -> dict[str, Any]:
    """Show recordings in rerun: into ``save`` (an .rrd), a web viewer, or a spawned viewer.

    ``episodes`` selects episodes by position in each recording (``slice(0, 20)``),
    ``stride`` logs the decisions whose global index is a multiple of it. Returns what was
    logged per recording and in all, and under ``stream`` the open RecordingStream of a
    web viewer or spawned viewer (a web viewer's server lives as long as it does). A web
    viewer's page is served on ``web_port`` and its data on ``grpc_port`` (None: rerun's
    default, 9876); ``open_browser`` asks the system to open the page.

    ``detail`` bounds the per-decision rows of the view (shared evenly between the
    recordings; None: every decision, the CLI's ``--all``): of a longer recording, the last
    episodes that fit are logged in full and the earlier ones as trajectories and
    outcomes only, which each recording's ``left_out`` says. A selection (``episodes``)
    is logged in full.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    if not paths:
        raise ValueError("view: no recording given")
    if stride < 1:
        raise ValueError(f"stride must be at least 1, got {stride}")
    if detail is not None and detail < 0:
        raise ValueError(f"detail must be at least 0, got {detail}")
    if episodes is not None and (episodes.step not in (None, 1) or (episodes.start or 0) < 0):
        raise ValueError("episodes: a slice START:STOP of non-negative positions, step 1")
    if save is None and not web and not spawn:
        raise ValueError("view: nothing to show into (give save=, web=True or spawn=True)")
    recs = [open_recording(p) for p in paths]  # every file checked before anything is logged
    for r in recs:
        if not r.world_data():
            raise RecordingError(f"{r.path}: no world_data in its metadata; cannot draw the world")
    import rerun as rr  # lazy: heavy, and only a view needs it

    prefixes = entity_prefixes([r.path for r in recs])
    worlds = [world_from_dict(r.world_data() or {}, str(r.path)) for r in recs]
    fields = [(w.width, w.height) for w in worlds]
    bp = blueprint(prefixes, prefixes, fields)
    stream = rr.RecordingStream(APPLICATION_ID)
    url = None
    if save is not None:
        Path(save).parent.mkdir(parents=True, exist_ok=True)  # as every output of navlearn
        try:
            stream.save(save, default_blueprint=bp)
        except RuntimeError as exc:  # rerun's own error for a file it cannot open
            first = (str(exc).strip().splitlines() or ["no reason given"])[0]
            raise ViewerError(f"{save}: cannot write the .rrd ({first})") from None
    elif web:
        url = stream.serve_grpc(grpc_port=grpc_port, default_blueprint=bp)
        rr.serve_web_viewer(web_port=web_port, open_browser=open_browser, connect_to=url)
    else:
        spawn_viewer(rr, stream, bp)
    t0 = time.perf_counter()
    try:
        share = None if detail is None else detail // len(recs)
        stats = [
            log_recording(rr, stream, p, r, w, episodes, stride, batch, fast, share)
            for p, r, w in zip(prefixes, recs, worlds, strict=True)
        ]
    finally:
        lost: RuntimeError | None = None
        try:
            stream.flush()
        except RuntimeError as exc:  # a spawned viewer that died (no GPU, closed at once...)
            lost = exc
        if save is not None:
            stream.disconnect()
    if lost is not None:
        first = (str(lost).strip().splitlines() or ["no reason given"])[0]
        if save is not None:
            raise ViewerError(f"{save}: writing the .rrd failed ({first})")
        raise ViewerError(f"the rerun viewer stopped answering ({first}); {NO_VIEWER_HINT}")
    return {
        "recordings": [{**s.__dict__, "left_out": s.left_out()} for s in stats],
        "prefixes": prefixes,
        "episodes": sum(s.episodes for s in stats),
        "decisions": sum(s.decisions for s in stats),
        "rows": sum(s.rows for s in stats),
        "seconds": time.perf_counter() - t0,
        "save": None if save is None else str(save),
        "url": url,
        "web_url": None if url is None else web_viewer_url(url, web_port),
        "stream": stream if save is None else None,
    }
