"""Screenshots of a page in headless Chromium, driven over the DevTools protocol on a pipe.

``chromium --screenshot`` shoots at the page's load event, before the rerun web viewer has
compiled its WebAssembly and drawn anything, and ``--virtual-time-budget`` does not wait
for that either. So Chromium runs with ``--remote-debugging-pipe`` (commands on fd 3,
replies on fd 4, JSON messages ended by a NUL byte; no extra package), and the page is
shot every ``every`` seconds until ``ready(png_bytes)`` says it shows what is wanted or
``timeout`` passes. Rendering is software (SwiftShader); no window, no GPU.

    python tools/browser_shot.py URL out.png [--size 1600x900] [--wait 20]

``tests/test_browser.py`` uses it on ``navlearn view --web``; the screenshot in docs/ was
taken with it (docs/viewer.md says how).
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

FLAGS = [
    "--headless",
    "--no-sandbox",  # CI runs as root
    "--use-angle=swiftshader",  # WebGL in software: there is no GPU
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",  # this machine's network is closed
    "--disable-component-update",
    "--disable-sync",
    "--disable-quic",
    "--no-first-run",
    "--no-default-browser-check",
    "--hide-scrollbars",
    "--mute-audio",
]


def find_chromium() -> str | None:
    """Debian's chromium, or another Chromium or Chrome on PATH."""
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        exe = shutil.which(name)
        if exe:
            return exe
    return None


class Browser:
    """One headless Chromium with one page; a context manager that always ends it."""

    def __init__(self, exe: str, size: tuple[int, int] = (1600, 900)) -> None:
        self._dir = tempfile.TemporaryDirectory(prefix="navlearn-chromium-")
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()

        def fds() -> None:  # in the child: the protocol's fds 3 (commands) and 4 (replies)
            a, b = os.dup(to_child_r), os.dup(from_child_w)
            os.dup2(a, 3)
            os.dup2(b, 4)

        self.proc = subprocess.Popen(
            [
                exe,
                *FLAGS,
                f"--user-data-dir={self._dir.name}",
                f"--window-size={size[0]},{size[1]}",
                "--remote-debugging-pipe",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
            # close_fds would close 3 and 4 after preexec_fn; Python's own descriptors are
            # not inheritable anyway, and dup2 makes 3 and 4 inheritable
            close_fds=False,
            preexec_fn=fds,
            start_new_session=True,  # so that close() ends its helper processes too
        )
        os.close(to_child_r)
        os.close(from_child_w)
        self._id = 0
        self._buf = b""
        self._session: str | None = None
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self._session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        self.call("Page.enable")
        self.call(
            "Emulation.setDeviceMetricsOverride",
            {"width": size[0], "height": size[1], "deviceScaleFactor": 1, "mobile": False},
        )

    def call(self, method: str, params: dict | None = None, timeout: float = 60) -> dict:
        """Send one command (to the page once attached) and wait for its reply."""
        self._id += 1
        msg: dict[str, Any] = {"id": self._id, "method": method, "params": params or {}}
        if self._session is not None and not method.startswith(("Target.", "Browser.")):
            msg["sessionId"] = self._session
        os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        deadline = time.monotonic() + timeout
        while True:
            while b"\0" in self._buf:
                raw, self._buf = self._buf.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    if "error" in reply:
                        raise RuntimeError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                raise TimeoutError(f"{method}: no reply from Chromium")
            ready, _, _ = select.select([self._from_child], [], [], left)
            if ready:
                data = os.read(self._from_child, 1 << 20)
                if not data:
                    raise TimeoutError(f"{method}: Chromium closed the pipe")
                self._buf += data

    def navigate(self, url: str) -> None:
        self.call("Page.navigate", {"url": url})

    def screenshot(self) -> bytes:
        """The page as PNG bytes."""
        return base64.b64decode(self.call("Page.captureScreenshot", {"format": "png"})["data"])

    def close(self) -> None:
        """End Chromium and every process it started (its process group)."""
        try:
            if self.proc.poll() is None:
                try:
                    self.call("Browser.close", timeout=5)
                except (RuntimeError, TimeoutError, OSError):
                    pass
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    pass
            try:
                os.killpg(self.proc.pid, signal.SIGKILL)  # helpers left in its session
            except ProcessLookupError:
                pass
            self.proc.wait(timeout=10)
        finally:
            for fd in (self._to_child, self._from_child):
                try:
                    os.close(fd)
                except OSError:
                    pass
            self._dir.cleanup()

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def shoot_when(
    url: str,
    out: Path,
    ready: Callable[[bytes], bool] = lambda png: True,
    *,
    timeout: float = 60,
    every: float = 2.0,
    settle: float = 0.0,
    size: tuple[int, int] = (1600, 900),
    exe: str | None = None,
) -> bool:
    """Load ``url`` and write a screenshot to ``out`` once ``ready`` accepts one (after
    ``settle`` more seconds), or the last one at ``timeout``; whether ``ready`` accepted."""
    exe = exe or find_chromium()
    if exe is None:
        raise FileNotFoundError("no chromium on PATH")
    with Browser(exe, size) as b:
        b.navigate(url)
        deadline = time.monotonic() + timeout
        png = b""
        while time.monotonic() < deadline:
            time.sleep(every)
            png = b.screenshot()
            if ready(png):
                if settle:
                    time.sleep(settle)
                    png = b.screenshot()
                out.write_bytes(png)
                return True
        out.write_bytes(png)
        return False


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("url")
    ap.add_argument("out", type=Path)
    ap.add_argument("--size", default="1600x900", help="WIDTHxHEIGHT")
    ap.add_argument("--wait", type=float, default=20.0, help="seconds before the shot")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    start = time.monotonic()
    shoot_when(
        args.url,
        args.out,
        lambda png: time.monotonic() - start >= args.wait,
        timeout=args.wait + 30,
        size=(w, h),
    )
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
