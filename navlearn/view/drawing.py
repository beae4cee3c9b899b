"""What the viewer draws, computed from recorded arrays: pure NumPy, no rerun.

Sonar rays and heading arrows from poses, packed colours, the running success rates,
and the Q-table as pictures (a per-state grid, a viridis colour map, the greedy action
per state). :mod:`navlearn.view.rerun_log` sends what these return.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from navlearn.sim.sensors import N_SONAR, SONAR_ANGLES
from navlearn.sim.world import ROBOT_RADIUS

SUCCESS_WINDOW = 50  # episodes in the moving success rate
HEADING_LENGTH = 0.35  # metres, the drawn heading arrow
UNLEARNED = 9  # greedy-action class of a state whose Q-row is all zero


def pack_colors(rgba: np.ndarray) -> np.ndarray:
    """(n, 4) uint8 RGBA as rerun's packed 0xRRGGBBAA uint32."""
    c = np.asarray(rgba, dtype=np.uint32)
    return (c[:, 0] << 24) | (c[:, 1] << 16) | (c[:, 2] << 8) | c[:, 3]


def sonar_rays(pose: np.ndarray, sonar: np.ndarray) -> np.ndarray:
    """(n, 12, 2, 2) float32: each sonar's ray from the robot's surface to its reading."""
    f4 = np.float32
    h = pose[:, 2]
    ch, sh = np.cos(h).astype(f4)[:, None], np.sin(h).astype(f4)[:, None]
    ca, sa = np.cos(SONAR_ANGLES).astype(f4), np.sin(SONAR_ANGLES).astype(f4)
    dx = ch * ca - sh * sa  # cos(heading + angle)
    dy = sh * ca + ch * sa  # sin(heading + angle)
    x, y = pose[:, 0:1].astype(f4), pose[:, 1:2].astype(f4)
    far = sonar.astype(f4) + f4(ROBOT_RADIUS)
    rays = np.empty((len(pose), N_SONAR, 2, 2), f4)
    rays[:, :, 0, 0] = x + f4(ROBOT_RADIUS) * dx
    rays[:, :, 0, 1] = y + f4(ROBOT_RADIUS) * dy
    rays[:, :, 1, 0] = x + far * dx
    rays[:, :, 1, 1] = y + far * dy
    return rays


def heading_vectors(pose: np.ndarray) -> np.ndarray:
    """(n, 2) float32 arrows of HEADING_LENGTH along each heading."""
    h = pose[:, 2]
    return (HEADING_LENGTH * np.stack([np.cos(h), np.sin(h)], axis=1)).astype(np.float32)


def running_success(
    reached: np.ndarray, before: tuple[int, int], window: Sequence[bool]
) -> tuple[np.ndarray, np.ndarray]:
    """Cumulative and moving-window success rates, continuing from earlier episodes.

    ``before`` is (reached, episodes) so far; ``window`` the last outcomes (True = reached).
    """
    r = np.asarray(reached, dtype=np.float64)
    cum = (before[0] + np.cumsum(r)) / (before[1] + np.arange(1, len(r) + 1))
    hist = np.concatenate([np.asarray(window, dtype=np.float64), r])
    c = np.concatenate([[0.0], np.cumsum(hist)])
    ends = np.arange(len(window) + 1, len(hist) + 1)
    starts = np.maximum(0, ends - SUCCESS_WINDOW)
    return cum, (c[ends] - c[starts]) / (ends - starts)


def q_grid(values: np.ndarray, radices: Sequence[int]) -> np.ndarray:
    """Per-state values as a 2D grid: rows = the most significant digit (the image block)."""
    rows = int(radices[0]) if len(radices) > 1 else 1
    return np.asarray(values).reshape(rows, -1)


# 9 stops of matplotlib's viridis, so the viewer needs no matplotlib
_VIRIDIS = np.array(
    [
        (68, 1, 84),
        (71, 44, 122),
        (59, 81, 139),
        (44, 113, 142),
        (33, 144, 141),
        (39, 173, 129),
        (92, 200, 99),
        (170, 220, 50),
        (253, 231, 37),
    ],
    dtype=np.float64,
)


def colormap(values: np.ndarray) -> np.ndarray:
    """Values mapped to viridis RGB (uint8), scaled from their minimum to their maximum."""
    v = np.asarray(values, dtype=np.float64)
    lo, hi = float(np.min(v)), float(np.max(v))
    x = np.zeros_like(v) if hi <= lo else (v - lo) / (hi - lo)
    pos = x * (len(_VIRIDIS) - 1)
    i = np.minimum(pos.astype(np.int64), len(_VIRIDIS) - 2)
    f = (pos - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - f) + _VIRIDIS[i + 1] * f
    return np.round(rgb).astype(np.uint8)


def greedy_classes(q: np.ndarray) -> np.ndarray:
    """Greedy action per state (lowest index on ties), UNLEARNED where the row is all zero."""
    cls = np.argmax(q, axis=1).astype(np.uint8)
    cls[~np.any(q != 0, axis=1)] = UNLEARNED
    return cls


def action_color(i: int) -> np.ndarray:
    """A distinct colour per action (a 9-step hue wheel)."""
    hue = i / 9.0
    k = (np.array([5.0, 3.0, 1.0]) + hue * 6.0) % 6.0
    rgb = 1.0 - np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0) * 0.75
    return np.round(rgb * 255).astype(np.uint8)
