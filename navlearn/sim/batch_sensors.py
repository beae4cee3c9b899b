"""The batched senses: the 12 sonars and the camera of N robots at once, in NumPy, bit for bit.

:func:`sense_batch` is :func:`navlearn.sim.sensors.sense` over arrays of robots (and
robots x objects x sensors for the sonar), with every float operation the scalar path
performs, in the same order, so that the readings are equal, not merely close:

- ``math.hypot`` is not libm's ``hypot`` (NumPy's ``np.hypot`` differs in the last bit
  about once in 400 calls), so :func:`py_hypot` redoes CPython's algorithm on arrays;
- the clips are written as Python evaluates ``min`` and ``max`` (:func:`_clip`);
- NumPy sends ``arctan2``, ``arcsin`` and ``tan`` to Intel's SVML on CPUs with AVX-512,
  whose last bit differs from libm's (which ``math`` calls) in a few calls in a hundred, so
  those three are computed as libm computes them (:func:`_libm`), and only where a
  reading needs them: the target's bearing, the pairs within the sonar's reach, the
  frames that see the target. (``sin``, ``cos`` and ``sqrt`` agree with libm on every CPU
  NumPy dispatches for; ``tests/test_batch.py`` holds the whole to the scalar path.)

:mod:`navlearn.sim.batch` steps the robots and calls :func:`sense_stacked` every period.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from navlearn.sim.sensors import (
    CAMERA_FOCAL,
    CAMERA_HALF_FOV,
    CAMERA_HALF_HEIGHT,
    N_SONAR,
    SONAR_HALF_CONE,
    SONAR_MAX_RANGE,
    SONAR_SPACING,
    TARGET_HEIGHT,
    SensorGeometry,
)
from navlearn.sim.world import ROBOT_RADIUS

_REACH_MAX = SONAR_MAX_RANGE + ROBOT_RADIUS  # centre distance of a maximum reading, metres
_MAX_CONES = 8  # a disc's cones span at most 2 * (90 + 15) degrees: 8 sensors at 30 degrees
_TAN_HALF_FOV = math.tan(CAMERA_HALF_FOV)
_SPLIT = 134217729.0  # 2**27 + 1: Veltkamp's splitter for exact products


# -- exact arithmetic helpers --------------------------------------------------------------
def _square(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(a * a rounded, its exact error) without FMA: Dekker's product of a with itself.

    The same float operations as the product of two copies of ``a`` (the split of ``a``
    done once, and ``al * ah`` once, which equals ``ah * al`` exactly)."""
    p = a * a
    c = _SPLIT * a
    ah = c - (c - a)
    al = a - ah
    m = al * ah
    return p, al * al - (((p - ah * ah) - m) - m)


def py_hypot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``math.hypot(x, y)`` elementwise, bit for bit: CPython's ``vector_norm`` on arrays.

    Scales by a power of two, sums the squares with their exact errors, takes the root
    and applies one differential correction (CPython's Modules/mathmodule.c). Finite
    inputs, not subnormal, as distances here are. Both coordinates go through each NumPy
    call together: its fixed cost, not the arithmetic, is what a step pays for.
    """
    return _hypot(np.stack((x, y)))


def _hypot(xy: np.ndarray) -> np.ndarray:
    """:func:`py_hypot` of ``xy[0]`` and ``xy[1]`` (the simulation keeps them stacked)."""
    a = np.abs(xy)
    mx = np.maximum(a[0], a[1])
    if not mx.all():  # math.hypot(0, 0) is 0 (the algorithm below would divide by it)
        zero = mx == 0.0
        return np.where(zero, 0.0, py_hypot(np.where(zero, 1.0, xy[0]), xy[1]))
    scale = np.ldexp(1.0, -np.frexp(mx)[1])
    hi, lo = _square(a * scale)
    csum = 1.0 + hi[0]  # each addition exact: csum, with frac2 its lost low part
    frac2 = 0.0 + (hi[0] - (csum - 1.0))
    s = csum + hi[1]
    frac2 = frac2 + (hi[1] - (s - csum))
    csum = s
    frac1 = (0.0 + lo[0]) + lo[1]
    h = np.sqrt(csum - 1.0 + (frac1 + frac2))
    # CPython adds the product of -h and h; rounding is symmetric in sign, so that
    # product and its error are those of h * h negated, and x + -y is x - y exactly
    hi, lo = _square(h)
    s = csum - hi
    frac2 = frac2 - (hi + (s - csum))  # + (-hi - (s - csum)), each term negated
    frac1 = frac1 - lo
    h = h + (s - 1.0 + (frac1 + frac2)) / (2.0 * h)
    return h / scale


_NUMPY_OF = {math.atan2: np.arctan2, math.asin: np.arcsin, math.tan: np.tan}


@functools.cache
def _reversed_is_libm() -> bool:
    """Whether NumPy computes :data:`_NUMPY_OF`'s functions with libm on reversed arrays.

    Its SIMD loops (SVML among them) take only positive strides, so on an array read
    backwards it runs its scalar loop, which calls libm: 5-9x cheaper than calling
    ``math`` element by element. That is NumPy's inner working, not its promise, so it is
    checked once here, on 4,096 arguments of each (on an AVX-512 CPU about 5 % of them
    differ on SVML's path), and :func:`_libm` calls ``math`` when the check fails.
    """
    rng = np.random.default_rng(12)
    a, b = rng.uniform(-4.0, 4.0, (2, 4096))
    u = rng.uniform(-1.0, 1.0, 4096)
    return all(
        np.array_equal(_numpy_reversed(f, *args), _math_each(f, *args))
        for f, args in ((math.atan2, (a, b)), (math.asin, (u,)), (math.tan, (a,)))
    )


def _numpy_reversed(f: Callable[..., float], *args: np.ndarray) -> np.ndarray:
    return _NUMPY_OF[f](*(x.ravel()[::-1] for x in args))[::-1].reshape(args[0].shape)


def _math_each(f: Callable[..., float], *args: np.ndarray) -> np.ndarray:
    flat = [x.ravel().tolist() for x in args]
    return np.array(list(map(f, *flat)), dtype=np.float64).reshape(args[0].shape)


def _libm(f: Callable[..., float], *args: np.ndarray) -> np.ndarray:
    """``f`` (``math.atan2``, ``asin`` or ``tan``) elementwise over equal-shaped arrays,
    bit for bit as ``math`` gives it."""
    return (_numpy_reversed if _reversed_is_libm() else _math_each)(f, *args)


def _clip(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """``min(hi, max(lo, v))`` as Python evaluates it (the first argument wins ties)."""
    v = np.where(v > lo, v, lo)
    return np.where(v < hi, v, hi)


# -- senses --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Senses:
    """What N robots sense: ranges (N, 12) m, visible (N,), g_x, g_h (N,), side (N,)."""

    ranges: np.ndarray
    visible: np.ndarray
    g_x: np.ndarray
    g_h: np.ndarray
    side: np.ndarray


def sonar_batch(
    geom: SensorGeometry,
    d: np.ndarray,
    dxy: np.ndarray,
    heading: np.ndarray,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`navlearn.sim.sensors.sonar_ranges` for N robots: (N, 12) ranges in metres.

    ``d`` is (N, M) over the M circles (target first): the centre distances
    (``math.hypot`` of the offsets ``dxy``, (2, N, M)); ``heading`` is (N,). Only the
    (robot, circle) pairs within reach are visited, each at its bearing
    ``atan2(dy, dx) - heading``, and of those only the cones that the scalar loop visits
    (``ceil((bearing - reach) / sp)`` .. ``floor(...)``).
    """
    n = d.shape[0]
    radii = geom.radii[None, :]
    inside = (d <= radii).any(axis=1)  # a robot's centre inside an object reads 0 everywhere
    near = np.full(n * N_SONAR, _REACH_MAX)
    rob, obj = np.nonzero((d - radii < _REACH_MAX) & (d > radii))
    if len(rob):
        dp, rp = d[rob, obj], geom.radii[obj]
        bp = _libm(math.atan2, dxy[1][rob, obj], dxy[0][rob, obj]) - heading[rob]
        reach = _libm(math.asin, rp / dp) + SONAR_HALF_CONE
        sp = SONAR_SPACING
        jlo = np.ceil((bp - reach) / sp)
        jhi = np.floor((bp + reach) / sp)
        cone = jlo[:, None] + np.arange(_MAX_CONES)  # (P, 8) candidate cone indices j
        pi, ki = np.nonzero(cone <= jhi[:, None])
        j = cone[pi, ki]
        dj, rj, bj = dp[pi], rp[pi], bp[pi]
        edge = np.abs(bj - j * sp) - SONAR_HALF_CONE  # the nearer cone edge to the bearing
        s = dj * np.sin(edge)
        disc = rj * rj - s * s
        # where disc < 0 the cone misses the disc: it reads nothing (the maximum)
        edge_dist = np.where(
            disc >= 0.0, dj * np.cos(edge) - np.sqrt(np.maximum(disc, 0.0)), _REACH_MAX
        )
        dist = np.where(edge <= 0.0, dj - rj, edge_dist)
        slot = rob[pi] * N_SONAR + np.mod(j, N_SONAR).astype(np.int64)
        np.minimum.at(near, slot, dist)
    v = near.reshape(n, N_SONAR) - ROBOT_RADIUS
    if noise is not None:  # an echo gets the noise (inf: a missed echo)
        v = np.where(v < SONAR_MAX_RANGE, v + noise, v)
    # the scalar clip, 0 if v < 0 else (top if v > top else v): no reading is -0.0 (a
    # difference or a sum with a continuous offset), so no tie of zeros is at stake
    v = np.minimum(np.maximum(v, 0.0), SONAR_MAX_RANGE)
    v[inside] = 0.0
    return v


def camera_batch(
    geom: SensorGeometry,
    pos: np.ndarray,
    dxy: np.ndarray,
    d: np.ndarray,
    bearing: np.ndarray,
    noise: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`navlearn.sim.sensors.camera` (with :func:`navlearn.sim.sensors.sense`'s camera
    noise, rows of [g_x offset, g_h offset, missed]) for N robots: visible, g_x, g_h, side.

    ``pos``: the robots' positions (2, N), x then y; ``dxy``: the offsets (2, N, M) of
    the circles from them, the target first; ``d`` and ``bearing``: the target's
    ``math.hypot`` and ``atan2(dy, dx) - heading`` (N,).
    """
    rel = np.remainder(bearing + math.pi, 2 * math.pi) - math.pi  # radians, + is to the left
    side = np.sign(rel).astype(np.int64)  # 1 left, -1 right, 0 dead ahead (-0.0 too)
    visible = np.abs(rel) <= CAMERA_HALF_FOV
    if geom.obstacles:  # the segment robot -> target against every obstacle at once
        # sensors._segment_hits_circle, x and y in each call: v the segment, (2, N, 1)
        v = dxy[:, :, :1]
        vv = v * v
        length2 = vv[0] + vv[1]
        dot = dxy[:, :, 1:] * v  # the obstacles' offsets (cx - x0, cy - y0) times v
        if length2.all():
            u = (dot[0] + dot[1]) / length2
            # max(0, min(1, u)) as _segment_hits_circle takes it: only the sign of a
            # zero t may differ, and px * px + py * py does not carry it
            t = np.maximum(np.minimum(u, 1.0), 0.0)
        else:  # a robot at the target's centre: its segment is a point
            at_target = length2 == 0.0
            u = (dot[0] + dot[1]) / np.where(at_target, 1.0, length2)
            t = np.where(at_target, 0.0, _clip(u, 0.0, 1.0))
        p = pos[:, :, None] + t * v - geom.centres[:, :, 1:]  # x0 + t * vx - cx, ...
        pp = p * p
        r = geom.radii[None, 1:]
        visible &= (pp[0] + pp[1] >= r * r).all(axis=1)  # no obstacle within r of it
    depth = d * np.cos(rel)
    depth = np.where(visible, depth, 1.0)  # > 0 wherever the target is in view
    # image x grows to the right: -tan / T, which is tan / -T exactly
    g_x = np.zeros_like(rel)
    g_x[visible] = _libm(math.tan, rel[visible]) / -_TAN_HALF_FOV
    # min(1, g_h): g_h is positive, so the two agree whichever NumPy returns on a tie
    g_h = np.minimum(CAMERA_FOCAL * TARGET_HEIGHT / (2.0 * CAMERA_HALF_HEIGHT * depth), 1.0)
    if noise is not None:
        visible &= noise[:, 2] == 0.0  # a missed frame hides the target
        # min(1, max(lo, v)) as sensors.sense clips: no zero is at stake (a sum with a
        # continuous offset is never -0.0) and the bounds have one representation each
        g_x = np.minimum(np.maximum(g_x + noise[:, 0], -1.0), 1.0)
        g_h = np.minimum(np.maximum(g_h + noise[:, 1], 0.0), 1.0)
    g_x = np.where(visible, g_x, 0.0)
    g_h = np.where(visible, g_h, 0.0)
    return visible, g_x, g_h, side


def sense_batch(
    geom: SensorGeometry,
    x: np.ndarray,
    y: np.ndarray,
    heading: np.ndarray,
    sonar_noise: np.ndarray | None = None,
    camera_noise: np.ndarray | None = None,
) -> Senses:
    """:func:`navlearn.sim.sensors.sense` for N robots at once (noise rows: (N, 12), (N, 3))."""
    pos = np.stack((x, y))
    dxy = geom.centres - pos[:, :, None]
    return sense_stacked(geom, pos, heading, dxy, (sonar_noise, camera_noise))


def sonar_ranges_batch(
    geom: SensorGeometry, x: np.ndarray, y: np.ndarray, heading: np.ndarray
) -> np.ndarray:
    """:func:`navlearn.sim.sensors.sonar_ranges` without noise for N robots: (N, 12) metres."""
    dxy = geom.centres - np.stack((x, y))[:, :, None]
    return sonar_batch(geom, _hypot(dxy), dxy, heading)


def sense_stacked(
    geom: SensorGeometry,
    pos: np.ndarray,
    heading: np.ndarray,
    dxy: np.ndarray,
    noise: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
) -> Senses:
    """:func:`sense_batch` given the robots' positions (2, N) and the offsets (2, N, M)
    of the circles from them, x then y; ``noise``: the sonar and camera rows."""
    sonar_noise, camera_noise = noise
    d = _hypot(dxy)
    ranges = sonar_batch(geom, d, dxy, heading, sonar_noise)
    bearing = _libm(math.atan2, dxy[1, :, 0], dxy[0, :, 0]) - heading  # the target's
    vis, g_x, g_h, side = camera_batch(geom, pos, dxy, d[:, 0], bearing, camera_noise)
    return Senses(ranges, vis, g_x, g_h, side)
