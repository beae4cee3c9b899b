"""The web view in a real browser: ``navlearn view REC --web`` on free ports, loaded in
headless Chromium (software rendering), screenshot, and checked for our own layers.

The one test of the suite that starts a viewer (a web page in a headless browser, no
window). It fails on a blank page and on a viewer that received no recording: it looks
for the colours of the trajectory layer (a collision's red, drawn in "all trajectories
and collisions so far") and of the start region's outline in the viewer's 2D views,
which no part of rerun's own interface uses. Every process it starts (the navlearn
command and its servers, Chromium and its helpers) runs in its own process group and is
ended at the end, passed or failed.

``.ci/run`` installs Debian's chromium; where no Chromium is on PATH the test is skipped.
"""

from __future__ import annotations

import io
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import browser_shot  # noqa: E402

from navlearn.view.scene import OUTCOME_COLORS, START_COLOR  # noqa: E402

CHROMIUM = browser_shot.find_chromium()
pytestmark = [
    pytest.mark.slow,  # an integration module: the fast subset leaves it out
    pytest.mark.skipif(
        CHROMIUM is None, reason="no chromium on PATH (.ci/run installs Debian's chromium)"
    ),
]
SIZE = (1280, 800)
TIMEOUT = 120  # s: WebAssembly compiled and the data drawn by a software rasterizer
MIN_PIXELS = 40


def free_ports(n: int) -> list[int]:
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def colour_pixels(png: bytes, rgb: tuple[int, ...], tol: int = 30) -> int:
    """Pixels of the viewer's views within ``tol`` of ``rgb`` (the title bar left out)."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    views = img[40:]  # rerun's top bar has an orange warning sign of its own
    return int(np.all(np.abs(views - np.array(rgb[:3])) <= tol, axis=2).sum())


def shows_our_layers(png: bytes) -> bool:
    return (
        colour_pixels(png, OUTCOME_COLORS["COLLIDED"]) >= MIN_PIXELS
        and colour_pixels(png, START_COLOR) >= MIN_PIXELS
    )


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"navlearn view exited early ({proc.returncode})")
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return
        time.sleep(0.2)
    raise AssertionError(f"nothing listens on port {port} after {timeout} s")


def stop(proc: subprocess.Popen) -> None:
    """Ctrl-C to the command (it stops its servers), then its whole process group."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.wait(timeout=10)


def view_in_browser(recordings: list[Path], out: Path) -> tuple[bool, bytes]:
    """Serve ``recordings`` with ``navlearn view --web`` and shoot the page until it shows
    our layers (or TIMEOUT); (whether it did, the last screenshot)."""
    web, grpc = free_ports(2)
    proc = subprocess.Popen(
        [sys.executable, "-m", "navlearn.cli", "view", *map(str, recordings), "--web"]
        + ["--web-port", str(web), "--grpc-port", str(grpc), "--no-browser"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
        env={**os.environ, "RERUN_ANALYTICS": "0"},
    )
    try:
        wait_for_port(web, proc)
        wait_for_port(grpc, proc)
        url = f"http://127.0.0.1:{web}/?url=rerun%2Bhttp://127.0.0.1:{grpc}/proxy"
        ok = browser_shot.shoot_when(
            url, out, shows_our_layers, timeout=TIMEOUT, size=SIZE, exe=CHROMIUM
        )
        return ok, out.read_bytes()
    finally:
        stop(proc)
        assert proc.poll() is not None


def test_the_web_view_shows_the_recording_in_a_browser(small_runs, tmp_path):
    ok, png = view_in_browser([small_runs["app"]], tmp_path / "view.png")
    red = colour_pixels(png, OUTCOME_COLORS["COLLIDED"])
    blue = colour_pixels(png, START_COLOR)
    assert ok, f"no recording on the page after {TIMEOUT} s: {red} red, {blue} blue pixels"


def test_the_check_fails_on_a_blank_page():
    buf = io.BytesIO()
    Image.new("RGB", SIZE, (13, 16, 17)).save(buf, format="PNG")  # rerun's dark background
    assert not shows_our_layers(buf.getvalue())
