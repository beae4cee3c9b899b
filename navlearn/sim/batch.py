"""The batched simulator: N robots under one fixed greedy policy, stepped at once in NumPy.

Nothing learns while a fixed policy is applied, so its episodes are independent and can
all advance in lockstep, one sensing period per iteration, as arrays over robots (and
robots x objects x sensors for the sonar). This module is that loop: the motion, the
contacts, the quantiser, the held actions, the time limit and the outcomes of
:class:`navlearn.sim.env.NavigationEnv` under :class:`navlearn.sim.wrappers.HoldAction`,
for many episodes at once. The 12 sonars and the camera over arrays of robots are
:mod:`navlearn.sim.batch_sensors`; the noise, drawn block by block per episode,
:mod:`navlearn.sim.batch_noise`.

pymunk stays the reference (docs/design.md): every operation here is the float arithmetic the
scalar path performs, in the same order, so that the results are not merely close but
equal, bit for bit (``tests/test_batch.py`` holds the outcomes, the decision counts and
the recorded files to the scalar path on every built-in world, with noise off and on):

- motion: the body gets the arc's chord / dt as velocity, then pymunk integrates
  ``p += (v + v_bias) * dt`` and ``angle += (w + w_bias) * dt`` with zero biases;
- contacts: pymunk's circle-circle test at the end of the step, ``distsq < (r1 + r2)**2``;
  the target before the obstacles, then the field;
- ``math.hypot`` is not libm's ``hypot`` (NumPy's ``np.hypot`` differs from it in the last
  bit now and then), so :func:`navlearn.sim.batch_sensors.py_hypot` redoes
  CPython's algorithm on arrays;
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

from navlearn.codes import Mode, Outcome
from navlearn.sim.batch_noise import noise_stream
from navlearn.sim.batch_sensors import Senses, sense_stacked
from navlearn.sim.env import DEFAULT_DT
from navlearn.sim.noise import BLOCK, NoiseSpec, resolve_noise
from navlearn.sim.robot import ACTIONS, TREAD, WHEEL_SPEED
from navlearn.sim.sensors import N_SONAR, SensorGeometry
from navlearn.sim.world import ROBOT_RADIUS, World
from navlearn.state.quantizer import LOST_STATES, Quantizer, QuantizerSpec, default_spec

# wheel speeds of each action, m/s, as robot.Robot.step computes them (level * speed)
_V_WHEELS = np.array([(lw * WHEEL_SPEED, rw * WHEEL_SPEED) for lw, rw in ACTIONS])
# a row of a recording's readings matrix (navlearn.record.recorder.episode_rows): t, visible, side,
# state, g_x, g_h, x, y, heading, 12 ranges
READING_FIELDS = 9 + N_SONAR
COLLECT = ("outcomes", "decisions", "readings")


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
    idx: np.ndarray | None = None  # the mixed-radix index so far (0 before the first feature)
    if image:
        img: np.ndarray | None = None
        for feature, bins, edges, _ in image:
            b = edges.searchsorted(s.g_x if feature == "g_x" else s.g_h, side="right")
            img = b if img is None else img * bins + b
        assert img is not None  # image lists at least one feature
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
        assert self.states is not None, "collected without decisions"
        return self.states[self.offsets[i] : self.offsets[i + 1]]

    def episode_actions(self, i: int) -> np.ndarray:
        assert self.actions is not None, "collected without decisions"
        return self.actions[self.offsets[i] : self.offsets[i + 1]]

    def episode_rows(self, i: int, mode: int = Mode.POLICY) -> tuple[np.ndarray, np.ndarray]:
        """Episode ``i`` as :func:`navlearn.record.recorder.episode_rows`' (r, d) matrices, its
        actions of ``mode``, none learned."""
        a, b = self.offsets[i], self.offsets[i + 1]
        assert self.actions is not None and self.ticks is not None and self.rewards is not None
        assert self.readings is not None, "collected without readings"
        d = np.empty((b - a, 5))
        d[:, 0] = self.actions[a:b]
        d[:, 1] = mode
        d[:, 2] = 0.0
        d[:, 3] = self.ticks[a:b]
        d[:, 4] = self.rewards[a:b]
        return self.readings[a + i : b + i + 1], d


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
    pol = _checked_policy(policy, quantizer.n_states)
    geom = SensorGeometry.of(world)
    max_steps = int(round(world.time_limit / dt))
    max_ticks = max(1, int(round(max_hold / dt))) if hold else 1
    keep_decisions = collect != "outcomes"
    keep_readings = collect == "readings"
    n = len(starts)

    pos, h = _start_poses(world, starts)
    noise_of = _PeriodNoise(world, seeds, max_steps, n)
    ids = np.arange(n)  # the episodes still running, as indexes into the start order
    outcomes = np.zeros(n, np.int64)
    decisions = np.zeros(n, np.int64)
    log: list[tuple[np.ndarray, ...]] = []  # per tick: the decisions that ended there
    readings_log: list[np.ndarray] = []
    t = 0

    centres = geom.centres
    senses = sense_stacked(geom, pos, h, centres - pos[:, :, None], noise_of.senses(t, ids))
    plan = _plan(quantizer.spec)
    s0 = quantize_batch(quantizer, senses, plan)
    first_readings = _reading_rows(senses, s0, pos, h, t * dt) if keep_readings else None
    act = pol[s0]
    ticks = np.zeros(n, np.int64)
    made = np.zeros(n, np.int64)  # decisions made so far by each running episode
    reward = np.zeros(n)
    touch2 = (ROBOT_RADIUS + geom.radii) * (ROBOT_RADIUS + geom.radii)  # pymunk's mindist**2
    field = np.array([[world.width], [world.height]])
    cs = np.empty((2, n))  # cos and sin of the headings, reused period after period
    while len(ids):
        pos, h = _move(act, noise_of.wheels(t, ids), pos, h, cs, dt)
        t += 1
        dxy = centres - pos[:, :, None]
        out, reached = _contacts(pos, dxy, touch2, field, t >= max_steps)
        # the senses at period t
        senses = sense_stacked(geom, pos, h, dxy, noise_of.senses(t, ids))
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
                    readings_log.append(_reading_rows(senses, state, pos, h, t * dt)[e])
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
    result = BatchResult(outcomes, decisions, np.zeros(n + 1, np.int64))
    np.cumsum(decisions, out=result.offsets[1:])
    if keep_decisions:
        _add_decisions(result, log, readings_log if keep_readings else None, first_readings)
    return result


def _checked_policy(policy: Sequence[int] | np.ndarray, n_states: int) -> np.ndarray:
    """``policy`` as an int64 array of one valid action per state, or a ValueError."""
    pol = np.asarray(policy, np.int64)
    if pol.shape != (n_states,):
        raise ValueError(f"policy has shape {pol.shape}, expected ({n_states},)")
    if len(pol) and (pol.min() < 0 or pol.max() >= len(ACTIONS)):
        raise ValueError(f"policy actions must be 0..{len(ACTIONS) - 1}")
    return pol


def _start_poses(
    world: World, starts: Sequence[tuple[float, float, float]]
) -> tuple[np.ndarray, np.ndarray]:
    """The robots' positions (2, N: x then y, metres) and headings (N, radians), placed as
    NavigationEnv.reset places the robot; a ValueError for a start that is not free."""
    n = len(starts)
    pos, h = np.empty((2, n)), np.empty(n)
    for i, pose in enumerate(starts):
        px, py, ph = (float(v) for v in pose)
        if not world.pose_is_free(px, py):
            raise ValueError(
                f"start pose ({px:.3f}, {py:.3f}) touches an object or leaves the field"
            )
        pos[0, i], pos[1, i], h[i] = px, py, math.remainder(ph, 2 * math.pi)
    return pos, h


class _PeriodNoise:
    """The noise of each period of the running episodes, drawn block by block per episode
    as NavigationEnv._noise_row draws it; none at all in a noiseless world."""

    def __init__(self, world: World, seeds: Sequence[int], max_steps: int, n: int) -> None:
        self.blocks = noise_stream(world.noise, seeds, max_steps) if world.noise.enabled else None
        self.private: dict[int, np.random.Generator] = {}  # the generators past the kept blocks
        self.wheel = self.sonar = self.camera = np.empty((BLOCK, n, 0))  # the block of period t

    def senses(self, t: int, ids: np.ndarray) -> tuple[np.ndarray | None, np.ndarray | None]:
        """The sonar and camera noise of period t of the episodes ``ids`` (at the first
        period of a block, the block is drawn)."""
        if self.blocks is None:
            return None, None
        row = t % BLOCK
        if row == 0:
            self.wheel, self.sonar, self.camera = self.blocks.block(t // BLOCK, ids, self.private)
        return self.sonar[row].take(ids, axis=0), self.camera[row].take(ids, axis=0)

    def wheels(self, t: int, ids: np.ndarray) -> np.ndarray | None:
        """The wheel-speed factors of the motion over period t (its block was drawn when
        period t was sensed)."""
        if self.blocks is None:
            return None
        return self.wheel[t % BLOCK].take(ids, axis=0)


def _reading_rows(
    s: Senses, state: np.ndarray, pos: np.ndarray, h: np.ndarray, time: float
) -> np.ndarray:
    """The readings of the robots at ``time`` as rows of a recording's readings matrix."""
    r = np.empty((len(state), READING_FIELDS))
    r[:, 0] = time
    r[:, 1] = s.visible
    r[:, 2] = s.side
    r[:, 3] = state
    r[:, 4] = s.g_x
    r[:, 5] = s.g_h
    r[:, 6:8] = pos.T
    r[:, 8] = h
    r[:, 9:] = s.ranges
    return r


_TURN = np.array([[-1.0], [1.0]])  # x gets c * fx - s * fy, y gets s * fx + c * fy


def _move(
    act: np.ndarray,
    wheel_noise: np.ndarray | None,
    pos: np.ndarray,
    h: np.ndarray,
    cs: np.ndarray,
    dt: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The positions and headings after one period of the actions ``act``: robot.Robot.step,
    then pymunk's position update (``cs``: room for the cosines and sines)."""
    wheels = _V_WHEELS.take(act, axis=0)  # (N, 2): left, right, m/s
    if wheel_noise is not None:
        wheels = wheels * wheel_noise
    v_l, v_r = wheels.T
    v = 0.5 * (v_l + v_r)  # m/s forward
    w = (v_r - v_l) / TREAD  # rad/s counter-clockwise
    turning = np.abs(w) > 1e-12
    q = v / np.where(turning, w, 1.0)
    wdt = w * dt
    fx = np.where(turning, q * np.sin(wdt) / dt, v)
    fy = np.where(turning, q * (1.0 - np.cos(wdt)) / dt, 0.0)
    k = len(act)
    np.cos(h, out=cs[0, :k])
    np.sin(h, out=cs[1, :k])
    # (c * fx - s * fy, s * fx + c * fy) + 0.0 (pymunk adds the zero bias velocity);
    # a - b is a + (-b) exactly, and (-1) * b is -b
    step = cs[:, :k] * fx + cs[::-1, :k] * fy * _TURN + 0.0
    return pos + step * dt, h + (w + 0.0) * dt


# the outcomes as plain ints: an IntEnum written into an array costs a lookup a period
_TIMEOUT, _OUT_OF_FIELD = int(Outcome.TIMEOUT), int(Outcome.OUT_OF_FIELD)
_COLLIDED, _REACHED = int(Outcome.COLLIDED), int(Outcome.REACHED)


def _contacts(
    pos: np.ndarray, dxy: np.ndarray, touch2: np.ndarray, field: np.ndarray, last: bool
) -> tuple[np.ndarray, np.ndarray]:
    """The outcome of each robot at the end of a step (0: none yet; ``last``: the time
    limit is reached) and whether it reached the target: pymunk's CircleToCircle against
    the objects (``dxy``: their offsets from the robots), then the field."""
    sq = dxy * dxy
    hit = sq[0] + sq[1] < touch2
    reached = hit[:, 0]
    inside = ((0.0 <= pos) & (pos <= field)).all(axis=0)
    # the later assignment wins: the target, then an obstacle, then the field
    out = np.where(inside, _TIMEOUT if last else 0, _OUT_OF_FIELD)
    out[hit[:, 1:].any(axis=1)] = _COLLIDED
    out[reached] = _REACHED
    return out, reached


def _add_decisions(
    result: BatchResult,
    log: list[tuple[np.ndarray, ...]],
    readings_log: list[np.ndarray] | None,
    first_readings: np.ndarray | None,
) -> None:
    """Put the decisions (and with ``readings_log``, the readings) that ``simulate``
    logged tick by tick into ``result``, by episode, each in time order."""
    n = len(result)
    if not log:  # no episode at all
        log.append(tuple(np.zeros(0, dt_) for dt_ in (np.int64,) * 4 + (np.float64,)))
    cols = [np.concatenate(c) for c in zip(*log, strict=True)]
    order = np.argsort(cols[0], kind="stable")  # by episode, each in time order
    result.states, result.actions, result.ticks, result.rewards = (c[order] for c in cols[1:])
    if readings_log is not None:
        ends = np.concatenate([*readings_log, np.zeros((0, READING_FIELDS))])[order]
        rows = np.empty((n + len(ends), READING_FIELDS))
        first = result.offsets[:-1] + np.arange(n)  # each episode's start row
        rows[first] = first_readings
        mask = np.ones(len(rows), bool)
        mask[first] = False
        rows[mask] = ends
        result.readings = rows
