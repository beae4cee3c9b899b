"""Primitive features of paper Table 1, from the sonar profile and the camera.

Range features are metres; direction features are degrees counter-clockwise from the
heading, in [0, 360) (theta_diff, a width, in [0, 180]). Ties in the sonar profile go to
the lowest sensor index, so that features are a function of the readings alone.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

SONAR_FEATURES = (
    "d_min",
    "d_max",
    "d_mean",
    "d_diff",
    "theta_min",
    "theta_max",
    "theta_mean",
    "theta_diff",
)
IMAGE_FEATURES = ("g_x", "g_h")
FEATURES = IMAGE_FEATURES + SONAR_FEATURES

_SPACING_DEG = 30.0  # degrees between neighbouring sonars


def sonar_features(ranges: Sequence[float]) -> dict[str, float]:
    """All eight sonar features of paper Table 1 from the 12 ranges (metres)."""
    r = list(ranges)
    d_min = min(r)
    d_max = max(r)
    i_min = r.index(d_min)
    i_max = r.index(d_max)
    t_min = i_min * _SPACING_DEG
    t_max = i_max * _SPACING_DEG
    width = abs(t_max - t_min)
    if width > 180.0:
        width = 360.0 - width
    # the mean direction is the midpoint of the shorter arc between the two
    lo = min(t_min, t_max)
    mean = lo + width / 2.0 if abs(t_max - t_min) <= 180.0 else max(t_min, t_max) + width / 2.0
    return {
        "d_min": d_min,
        "d_max": d_max,
        "d_mean": math.fsum(r) / len(r),
        "d_diff": d_max - d_min,
        "theta_min": t_min,
        "theta_max": t_max,
        "theta_mean": mean % 360.0,
        "theta_diff": width,
    }


def all_features(ranges: Sequence[float], g_x: float, g_h: float) -> dict[str, float]:
    """Every primitive feature: the eight sonar features plus g_x and g_h."""
    out = sonar_features(ranges)
    out["g_x"] = g_x
    out["g_h"] = g_h
    return out
