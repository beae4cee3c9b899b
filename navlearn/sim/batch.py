"""The batched simulator: N robots under one fixed greedy policy, stepped at once in NumPy.

Nothing learns while a fixed policy is applied, so its episodes are independent and can
all advance in lockstep, one sensing period per iteration, as arrays over robots (and
robots x objects x sensors for the sonar). This module is that loop: the motion, the
contacts, the 12 sonars, the camera, the noise, the quantiser, the held actions, the
time limit and the outcomes of :class:`navlearn.sim.env.NavigationEnv` under
:class:`navlearn.sim.wrappers.HoldAction`, for many episodes at once.

pymunk stays the reference (SPEC 1): every operation here is the float arithmetic the
scalar path performs, in the same order, so that the results are not merely close but
equal, bit for bit (``tests/test_batch.py`` holds the outcomes, the decision counts and
the recorded files to the scalar path on every built-in world, with noise off and on):

- motion: the body gets the arc's chord / dt as velocity, then pymunk integrates
  ``p += (v + v_bias) * dt`` and ``angle += (w + w_bias) * dt`` with zero biases;
- contacts: pymunk's circle-circle test at the end of the step, ``distsq < (r1 + r2)**2``;
  the target before the obstacles, then the field;
- ``math.hypot`` is not libm's ``hypot`` (NumPy's ``np.hypot`` differs in the last bit
  about once in 400 calls), so :func:`py_hypot` redoes CPython's algorithm on arrays;
- the noise comes from each episode's own generator (:func:`navlearn.sim.noise.episode_generator`),
  drawn block by block in :func:`navlearn.sim.noise.draw_block`'s order.

``docs/design.md`` says what is vectorised and how it is held to pymunk;
``docs/benchmarks.md`` how fast it is.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navlearn.record import messages as msg
from navlearn.sim.env import DEFAULT_DT
from navlearn.sim.noise import BLOCK, NoiseSpec, episode_generator, resolve_noise
from navlearn.sim.robot import ACTIONS, TREAD, WHEEL_SPEED, Outcome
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
from navlearn.sim.world import ROBOT_RADIUS, World
from navlearn.state.quantizer import LOST_STATES, Quantizer, QuantizerSpec, default_spec

# wheel speeds of each action, m/s, as robot.Robot.step computes them (level * speed)
_V_WHEELS = np.array([(lw * WHEEL_SPEED, rw * WHEEL_SPEED) for lw, rw in ACTIONS])
_REACH_MAX = SONAR_MAX_RANGE + ROBOT_RADIUS  # centre distance of a maximum reading, metres
_MAX_CONES = 8  # a disc's cones span at most 2 * (90 + 15) degrees: 8 sensors at 30 degrees
_TAN_HALF_FOV = math.tan(CAMERA_HALF_FOV)
_SPLIT = 134217729.0  # 2**27 + 1: Veltkamp's splitter for exact products
# a row of a recording's readings matrix (recording.episode_rows): t, visible, side,
# state, g_x, g_h, x, y, heading, 12 ranges
READING_FIELDS = 9 + N_SONAR
COLLECT = ("outcomes", "decisions", "readings")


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
    bearing: np.ndarray,
    noise: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`navlearn.sim.sensors.sonar_ranges` for N robots: (N, 12) ranges in metres.

    ``d`` and ``bearing`` are (N, M) over the M circles (target first): the centre
    distances (``math.hypot`` of the offsets dx, dy) and ``atan2(dy, dx) - heading``. Only the
    (robot, circle) pairs within reach are visited, and of those only the cones that the
    scalar loop visits (``ceil((bearing - reach) / sp)`` .. ``floor(...)``).
    """
    n = d.shape[0]
    radii = geom.radii[None, :]
    inside = (d <= radii).any(axis=1)  # a robot's centre inside an object reads 0 everywhere
    near = np.full(n * N_SONAR, _REACH_MAX)
    rob, obj = np.nonzero((d - radii < _REACH_MAX) & (d > radii))
    if len(rob):
        dp, rp, bp = d[rob, obj], geom.radii[obj], bearing[rob, obj]
        reach = np.arcsin(rp / dp) + SONAR_HALF_CONE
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
    g_x = np.tan(rel) / -_TAN_HALF_FOV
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
    return _sense(geom, pos, heading, geom.centres - pos[:, :, None], sonar_noise, camera_noise)


def _sense(geom, pos, heading, dxy, sonar_noise, camera_noise) -> Senses:
    """:func:`sense_batch` given the robots' positions (2, N) and the offsets (2, N, M)
    of the circles from them, x then y."""
    d = _hypot(dxy)
    dx, dy = dxy
    bearing = np.arctan2(dy, dx) - heading[:, None]
    ranges = sonar_batch(geom, d, bearing, sonar_noise)
    vis, g_x, g_h, side = camera_batch(geom, pos, dxy, d[:, 0], bearing[:, 0], camera_noise)
    return Senses(ranges, vis, g_x, g_h, side)


# -- the quantiser -------------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def _plan(spec: QuantizerSpec) -> tuple[list, list, set[str], int, bool]:
    """A spec's bins as arrays, made once per spec (NumPy would convert the tuples of
    edges at every call): image and sonar (feature, bins, edges, table), the sonar
    feature names, the first lost-target image state, and whether the sonar features
    are d_min and theta_min only (the paper's, read without the features dict).

    ``table``: for theta_min, which takes the 12 values 30 * i (the direction of sensor
    i), the bin of each i, so that a period takes the bin instead of searching for it;
    None for the other features."""

    def table(feature: str, edges: np.ndarray) -> np.ndarray | None:
        if feature != "theta_min":
            return None
        return edges.searchsorted(np.arange(N_SONAR) * 30.0, side="right")

    image = [(f.feature, f.bins, np.asarray(f.edges, np.float64), None) for f in spec.image]
    sonar = []
    for f in spec.sonar:
        edges = np.asarray(f.edges, np.float64)
        sonar.append((f.feature, f.bins, edges, table(f.feature, edges)))
    n_vis = spec.image_states - LOST_STATES if spec.image else 0
    names = {f.feature for f in spec.sonar}
    return image, sonar, names, n_vis, names <= {"d_min", "theta_min"}


def quantize_batch(q: Quantizer, s: Senses, plan: tuple | None = None) -> np.ndarray:
    """:meth:`navlearn.state.quantizer.Quantizer.index` for N readings: (N,) int64 states.
    ``plan``: ``_plan(q.spec)``, which a caller quantising every period looks up once."""
    image, sonar, names, n_vis, paper = plan or _plan(q.spec)
    idx = None  # the mixed-radix index so far (0 before the first feature)
    if image:
        img = None
        for feature, bins, edges, _ in image:
            b = edges.searchsorted(s.g_x if feature == "g_x" else s.g_h, side="right")
            img = b if img is None else img * bins + b
        idx = np.where(s.visible, img, np.where(s.side > 0, n_vis, n_vis + 1))
    if sonar:
        if paper:  # d_min and theta_min (the first of equal minima, as list.index finds)
            i_min = np.argmin(s.ranges, axis=1)
            feats = {"d_min": s.ranges.min(axis=1)}
        else:
            feats = sonar_features_batch(s.ranges, names)
        for feature, bins, edges, table in sonar:
            if paper and table is not None:  # theta_min = 30 * i_min: its bin by i_min
                b = table.take(i_min)
            else:
                b = edges.searchsorted(feats[feature], side="right")
            idx = b if idx is None else idx * bins + b
    return np.zeros(len(s.visible), np.int64) if idx is None else idx


def sonar_features_batch(ranges: np.ndarray, names: set[str]) -> dict[str, np.ndarray]:
    """:func:`navlearn.state.features.sonar_features` for (N, 12) ranges: the features in ``names``."""
    out: dict[str, np.ndarray] = {}
    i_min = np.argmin(ranges, axis=1)  # the first of equal minima, as list.index finds it
    # the minimum's value (a tie of 0.0 and -0.0 may give either: the bins do not differ)
    d_min = ranges.min(axis=1)
    out["d_min"] = d_min
    t_min = i_min * 30.0
    out["theta_min"] = t_min
    if names & {"d_max", "d_diff", "theta_max", "theta_mean", "theta_diff"}:
        i_max = np.argmax(ranges, axis=1)
        d_max = ranges.max(axis=1)
        t_max = i_max * 30.0
        gap = np.abs(t_max - t_min)
        width = np.where(gap > 180.0, 360.0 - gap, gap)
        mean = np.where(
            gap <= 180.0,
            np.minimum(t_min, t_max) + width / 2.0,
            np.maximum(t_min, t_max) + width / 2.0,
        )
        out.update(
            d_max=d_max,
            d_diff=d_max - d_min,
            theta_max=t_max,
            theta_mean=np.remainder(mean, 360.0),
            theta_diff=width,
        )
    if "d_mean" in names:  # math.fsum is exactly rounded; a NumPy sum is not
        out["d_mean"] = np.array([math.fsum(r) for r in ranges.tolist()]) / N_SONAR
    return out


# -- the episodes --------------------------------------------------------------------------
@dataclass
class BatchResult:
    """The episodes of one :func:`simulate` call, in start order.

    ``outcomes`` and ``decisions`` per episode; with ``collect="decisions"`` or more, the
    decisions of all episodes one after the other (episode ``i``'s are
    ``offsets[i]:offsets[i + 1]``): the state each started in, its action, ticks and
    reward; with ``collect="readings"``, ``readings`` holds each episode's
    ``decisions + 1`` readings (the start, then the end of each decision) in the layout of
    :func:`navlearn.record.recorder.episode_rows`, episode ``i``'s at
    ``offsets[i] + i:offsets[i + 1] + i + 1``.
    """

    outcomes: np.ndarray
    decisions: np.ndarray
    offsets: np.ndarray
    states: np.ndarray | None = None
    actions: np.ndarray | None = None
    ticks: np.ndarray | None = None
    rewards: np.ndarray | None = None
    readings: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.outcomes)

    def outcome(self, i: int) -> Outcome:
        return Outcome(int(self.outcomes[i]))

    def episode_states(self, i: int) -> np.ndarray:
        """The state of each decision of episode ``i``."""
        return self.states[self.offsets[i] : self.offsets[i + 1]]

    def episode_actions(self, i: int) -> np.ndarray:
        return self.actions[self.offsets[i] : self.offsets[i + 1]]

    def episode_rows(self, i: int, mode: int = msg.MODE_POLICY) -> tuple[np.ndarray, np.ndarray]:
        """Episode ``i`` as :func:`navlearn.record.recorder.episode_rows`' (r, d) matrices, its
        actions of ``mode``, none learned."""
        a, b = self.offsets[i], self.offsets[i + 1]
        d = np.empty((b - a, 5))
        d[:, 0] = self.actions[a:b]
        d[:, 1] = mode
        d[:, 2] = 0.0
        d[:, 3] = self.ticks[a:b]
        d[:, 4] = self.rewards[a:b]
        return self.readings[a + i : b + i + 1], d


class _Noise:
    """The noise of a set of episodes, block by block (:data:`BLOCK` periods each).

    Block b of episode i is drawn from the episode's own generator
    (:func:`navlearn.sim.noise.episode_generator`) when period b * BLOCK is first reached, in
    :func:`navlearn.sim.noise.draw_block`'s order, and scaled by
    :func:`navlearn.sim.noise.scale_block`'s formulas, for all the episodes that reach it at
    once. The first ``keep`` blocks are kept: an evaluation runs the same starts with
    the same seeds every time (SPEC 3), so a later evaluation of another policy reads the
    noise its episodes meet instead of drawing it again (:func:`_noise_for` caches one
    such stream per seed set). Blocks past ``keep`` are drawn for one simulation only,
    from copies of the generators, so the kept stream stays where its blocks end.
    """

    def __init__(self, spec: NoiseSpec, seeds: Sequence[int], keep: int) -> None:
        self.spec = spec
        self.seeds = [int(s) for s in seeds]
        self.keep = keep
        self.rngs: list[np.random.Generator | None] = [None] * len(self.seeds)
        self.blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []

    def block(
        self, b: int, ids: np.ndarray, private: dict[int, np.random.Generator]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Block ``b`` (wheel, sonar, camera; arrays (BLOCK, episodes, values), so that
        a period's rows are one contiguous matrix) with the episodes ``ids`` drawn;
        ``private``: this simulation's generators for blocks past ``keep`` (every episode
        of ``ids`` has been through blocks 0..b-1 of this simulation)."""
        n = len(self.seeds)
        if b < self.keep:
            while len(self.blocks) <= b:
                self.blocks.append(
                    (
                        np.empty((BLOCK, n, 2)),  # speed factors, from period k to k + 1
                        np.empty((BLOCK, n, N_SONAR)),  # range offsets, m (inf: missed)
                        np.empty((BLOCK, n, 3)),  # g_x offset, g_h offset, missed (1.0)
                        np.zeros(n, bool),  # drawn
                    )
                )
            wheel, sonar, camera, drawn = self.blocks[b]
            todo = ids[~drawn[ids]]
            if len(todo):
                rngs = [self._rng(i) for i in todo.tolist()]
                self._draw(rngs, todo, wheel, sonar, camera)
                drawn[todo] = True
            return wheel, sonar, camera
        for i in ids.tolist():  # this simulation's own copies from block ``keep`` on
            if i not in private:
                rng = self._rng(i)
                private[i] = copy = np.random.Generator(type(rng.bit_generator)())
                copy.bit_generator.state = rng.bit_generator.state
        wheel, sonar, camera = (np.empty((BLOCK, n, m)) for m in (2, N_SONAR, 3))
        self._draw([private[i] for i in ids.tolist()], ids, wheel, sonar, camera)
        return wheel, sonar, camera

    def _rng(self, i: int) -> np.random.Generator:
        rng = self.rngs[i]
        if rng is None:
            rng = self.rngs[i] = episode_generator(self.seeds[i])
        return rng

    def _draw(
        self,
        rngs: list[np.random.Generator],
        ids: np.ndarray,
        wheel: np.ndarray,
        sonar: np.ndarray,
        camera: np.ndarray,
    ) -> None:
        k = len(ids)
        # the wheel and sonar normals are consecutive in draw_block's order, so one call
        # draws both (a Generator's normals do not depend on how a run of them is split)
        normal = np.empty((k, BLOCK * (2 + N_SONAR)))
        su, cn, cu = np.empty((k, BLOCK, N_SONAR)), np.empty((k, BLOCK, 2)), np.empty((k, BLOCK))
        for row, rng in enumerate(rngs):
            rng.standard_normal(out=normal[row])
            rng.random(out=su[row])
            rng.standard_normal(out=cn[row])
            rng.random(out=cu[row])
        wn = normal[:, : 2 * BLOCK].reshape(k, BLOCK, 2)
        sn = normal[:, 2 * BLOCK :].reshape(k, BLOCK, N_SONAR)
        spec = self.spec
        wheel[:, ids] = np.maximum(0.0, 1.0 + spec.wheel * wn).swapaxes(0, 1)
        sonar[:, ids] = np.where(su < spec.sonar_miss, np.inf, spec.sonar * sn).swapaxes(0, 1)
        camera[:, ids, 0] = (spec.camera_gx * cn[..., 0]).T
        camera[:, ids, 1] = (spec.camera_gh * cn[..., 1]).T
        camera[:, ids, 2] = (cu < spec.camera_miss).T


# the kept noise of recent seed sets (evaluations reuse theirs), the most recent last:
# at most _NOISE_KEEP_BYTES of blocks in all (500 starts keep all of a 60 s limit, 22 MB)
_NOISE_CACHE: dict[tuple[NoiseSpec, tuple[int, ...]], _Noise] = {}
_NOISE_KEEP_BYTES = 64 * 2**20
_BLOCK_BYTES = BLOCK * (2 + N_SONAR + 3) * 8  # one episode's block of noise


def _noise_for(spec: NoiseSpec, seeds: Sequence[int], max_steps: int) -> _Noise:
    """The noise stream of ``seeds`` under ``spec``: kept from an earlier simulation of
    the same seeds where there was one."""
    key = (spec, tuple(int(s) for s in seeds))
    stream = _NOISE_CACHE.pop(key, None)
    if stream is None:
        per_block = max(len(key[1]), 1) * _BLOCK_BYTES
        keep = min(-(-(max_steps + 1) // BLOCK), _NOISE_KEEP_BYTES // per_block)
        stream = _Noise(spec, key[1], keep)
        if keep == 0:  # too many episodes to keep any of their noise
            return stream
    _NOISE_CACHE[key] = stream
    kept = sum(len(v.seeds) * v.keep * _BLOCK_BYTES for v in _NOISE_CACHE.values())
    while kept > _NOISE_KEEP_BYTES:  # the oldest out first
        old = _NOISE_CACHE.pop(next(iter(_NOISE_CACHE)))
        kept -= len(old.seeds) * old.keep * _BLOCK_BYTES
    return stream


def simulate(
    world: World,
    policy: Sequence[int] | np.ndarray,
    starts: Sequence[tuple[float, float, float]],
    seeds: Sequence[int],
    *,
    spec: QuantizerSpec | None = None,
    dt: float = DEFAULT_DT,
    hold: bool = True,
    max_hold: float = 3.0,
    noise: str | NoiseSpec | dict | None = None,
    collect: str = "outcomes",
) -> BatchResult:
    """Run a fixed policy from every start at once: the episodes the scalar env gives.

    Episode ``i`` is ``env.reset(seed=seeds[i], options={"pose": starts[i]})`` and then
    ``policy[state]`` at every decision, on ``learner.make_env``'s stack (a
    :class:`navlearn.sim.wrappers.HoldAction` of ``max_hold`` seconds when ``hold``).
    ``noise``: as the env's ``noise=`` (None: the world's own). ``collect``: what to keep
    beyond the outcomes and decision counts (:class:`BatchResult`).
    """
    if collect not in COLLECT:
        raise ValueError(f"collect must be one of {', '.join(COLLECT)}, not {collect!r}")
    if len(starts) != len(seeds):
        raise ValueError(f"{len(starts)} starts but {len(seeds)} seeds")
    world = world.with_noise(resolve_noise(noise))
    quantizer = Quantizer(spec or default_spec())
    pol = np.asarray(policy, np.int64)
    if pol.shape != (quantizer.n_states,):
        raise ValueError(f"policy has shape {pol.shape}, expected ({quantizer.n_states},)")
    if len(pol) and (pol.min() < 0 or pol.max() >= len(ACTIONS)):
        raise ValueError(f"policy actions must be 0..{len(ACTIONS) - 1}")
    geom = SensorGeometry.of(world)
    max_steps = int(round(world.time_limit / dt))
    max_ticks = max(1, int(round(max_hold / dt))) if hold else 1
    keep_decisions = collect != "outcomes"
    keep_readings = collect == "readings"
    n = len(starts)

    pos, h = np.empty((2, n)), np.empty(n)  # x then y, metres; heading, radians
    for i, pose in enumerate(starts):  # as NavigationEnv.reset places the robot
        px, py, ph = (float(v) for v in pose)
        if not world.pose_is_free(px, py):
            raise ValueError(
                f"start pose ({px:.3f}, {py:.3f}) touches an object or leaves the field"
            )
        pos[0, i], pos[1, i], h[i] = px, py, math.remainder(ph, 2 * math.pi)
    noisy = world.noise.enabled
    noise_blocks = _noise_for(world.noise, seeds, max_steps) if noisy else None
    private: dict[int, np.random.Generator] = {}  # the generators past the kept blocks
    wheel_b = sonar_b = camera_b = np.empty((BLOCK, n, 0))  # the block of period t

    ids = np.arange(n)  # the episodes still running, as indexes into the start order
    outcomes = np.zeros(n, np.int64)
    decisions = np.zeros(n, np.int64)
    log: list[tuple[np.ndarray, ...]] = []  # per tick: the decisions that ended there
    readings_log: list[np.ndarray] = []
    t = 0

    def noise_rows(ids: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The sonar and camera noise of period t of the episodes ``ids``."""
        if noise_blocks is None:
            return None, None
        nonlocal wheel_b, sonar_b, camera_b
        row = t % BLOCK
        if row == 0:  # the first period of a block: draw it (NavigationEnv._noise_row)
            wheel_b, sonar_b, camera_b = noise_blocks.block(t // BLOCK, ids, private)
        return sonar_b[row].take(ids, axis=0), camera_b[row].take(ids, axis=0)

    def reading_rows(s: Senses, state: np.ndarray, pos, h) -> np.ndarray:
        r = np.empty((len(state), READING_FIELDS))
        r[:, 0] = t * dt
        r[:, 1] = s.visible
        r[:, 2] = s.side
        r[:, 3] = state
        r[:, 4] = s.g_x
        r[:, 5] = s.g_h
        r[:, 6:8] = pos.T
        r[:, 8] = h
        r[:, 9:] = s.ranges
        return r

    centres = geom.centres
    senses = _sense(geom, pos, h, centres - pos[:, :, None], *noise_rows(ids))
    plan = _plan(quantizer.spec)
    s0 = quantize_batch(quantizer, senses, plan)
    first_readings = reading_rows(senses, s0, pos, h) if keep_readings else None
    act = pol[s0]
    ticks = np.zeros(n, np.int64)
    made = np.zeros(n, np.int64)  # decisions made so far by each running episode
    reward = np.zeros(n)
    touch2 = (ROBOT_RADIUS + geom.radii) * (ROBOT_RADIUS + geom.radii)  # pymunk's mindist**2
    field = np.array([[world.width], [world.height]])
    # the outcomes as plain ints: an IntEnum written into an array costs a lookup a period
    o_timeout, o_out = int(Outcome.TIMEOUT), int(Outcome.OUT_OF_FIELD)
    o_collided, o_reached = int(Outcome.COLLIDED), int(Outcome.REACHED)
    turn = np.array([[-1.0], [1.0]])  # x gets c * fx - s * fy, y gets s * fx + c * fy
    cs = np.empty((2, n))
    while len(ids):
        # motion over period t: robot.Robot.step, then pymunk's position update
        wheels = _V_WHEELS.take(act, axis=0)  # (N, 2): left, right, m/s
        if noise_blocks is not None:
            wheels = wheels * wheel_b[t % BLOCK].take(ids, axis=0)
        v_l, v_r = wheels.T
        v = 0.5 * (v_l + v_r)  # m/s forward
        w = (v_r - v_l) / TREAD  # rad/s counter-clockwise
        turning = np.abs(w) > 1e-12
        q = v / np.where(turning, w, 1.0)
        wdt = w * dt
        fx = np.where(turning, q * np.sin(wdt) / dt, v)
        fy = np.where(turning, q * (1.0 - np.cos(wdt)) / dt, 0.0)
        k = len(ids)
        np.cos(h, out=cs[0, :k])
        np.sin(h, out=cs[1, :k])
        # (c * fx - s * fy, s * fx + c * fy) + 0.0 (pymunk adds the zero bias velocity);
        # a - b is a + (-b) exactly, and (-1) * b is -b
        step = cs[:, :k] * fx + cs[::-1, :k] * fy * turn + 0.0
        pos = pos + step * dt
        h = h + (w + 0.0) * dt
        t += 1
        # contacts at the end of the step (pymunk's CircleToCircle), then the field
        dxy = centres - pos[:, :, None]
        sq = dxy * dxy
        hit = sq[0] + sq[1] < touch2
        reached = hit[:, 0]
        inside = ((0.0 <= pos) & (pos <= field)).all(axis=0)
        # the later assignment wins: the target, then an obstacle, then the field
        out = np.where(inside, o_timeout if t >= max_steps else 0, o_out)
        out[hit[:, 1:].any(axis=1)] = o_collided
        out[reached] = o_reached
        # the senses at period t
        senses = _sense(geom, pos, h, dxy, *noise_rows(ids))
        state = quantize_batch(quantizer, senses, plan)
        if keep_decisions:  # an evaluation needs no rewards: reaching ends the episode
            reward = reward + np.where(reached, 1.0, 0.0)
        ticks += 1
        done = out != 0
        ended = done | (state != s0) | (ticks >= max_ticks)
        if ended.any():
            made += ended
            if keep_decisions:
                e = np.nonzero(ended)[0]
                log.append((ids[e], s0[e], act[e], ticks[e], reward[e]))
                reward[ended] = 0.0
                if keep_readings:
                    readings_log.append(reading_rows(senses, state, pos, h)[e])
            # a new decision where one ended (those that are done leave below)
            s0 = np.where(ended, state, s0)
            act = np.where(ended, pol.take(state), act)
            ticks[ended] = 0
        if done.any():
            outcomes[ids[done]] = out[done]
            decisions[ids[done]] = made[done]
            live = ~done
            ids, pos, h = ids[live], pos[:, live], h[live]
            s0, act, ticks, reward = s0[live], act[live], ticks[live], reward[live]
            made = made[live]
    offsets = np.zeros(n + 1, np.int64)
    np.cumsum(decisions, out=offsets[1:])
    result = BatchResult(outcomes, decisions, offsets)
    if keep_decisions:
        if not log:  # no episode at all
            log.append(tuple(np.zeros(0, dt_) for dt_ in (np.int64,) * 4 + (np.float64,)))
        cols = [np.concatenate(c) for c in zip(*log, strict=True)]
        order = np.argsort(cols[0], kind="stable")  # by episode, each in time order
        result.states, result.actions, result.ticks, result.rewards = (c[order] for c in cols[1:])
        if keep_readings:
            ends = np.concatenate([*readings_log, np.zeros((0, READING_FIELDS))])[order]
            rows = np.empty((n + len(ends), READING_FIELDS))
            first = offsets[:-1] + np.arange(n)  # each episode's start row
            rows[first] = first_readings
            mask = np.ones(len(rows), bool)
            mask[first] = False
            rows[mask] = ends
            result.readings = rows
    return result
