"""Whether this machine can show a page in a browser: on Linux only where there is a
display (X11 or Wayland); elsewhere the system opens one."""

from __future__ import annotations

import os
import sys

DISPLAY_VARIABLES = ("DISPLAY", "WAYLAND_DISPLAY", "WAYLAND_SOCKET")


def can_open_browser() -> bool:
    """True where asking the system to open a page can show it."""
    display = any(os.environ.get(v) for v in DISPLAY_VARIABLES)
    return display or not sys.platform.startswith("linux")
