"""The pure parts of environmental change adaptation (paper section 4, SPEC 4): the
desired rate RS_d, the states around the collisions S_r, the never-experienced states
S_u, and the change monitor (a Bernoulli CUSUM), whose detection delay and false-alarm
rate are checked against bounds derived from the CUSUM's own arithmetic.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from navlearn.adapt.monitor import (
    ChangeMonitor,
    collision_states,
    desired_rate,
    simulate_monitor,
    unexperienced_states,
)
from navlearn.codes import Outcome
from navlearn.learn.learner import EpisodeResult

# -- RS_d = RS_c + beta (RS_p - RS_c) (paper eq. 2) ----------------------------------------


@pytest.mark.parametrize(
    ("rs_p", "rs_c", "beta", "expected"),
    [
        (0.9, 0.6, 0.5, 0.75),  # halfway back
        (0.909, 0.610, 0.5, 0.7595),  # the paper's P1 on E1 and E2
        (0.8, 0.4, 0.25, 0.5),  # a quarter of the way back
        (0.8, 0.4, 0.75, 0.7),
        (0.5, 0.7, 0.5, 0.6),  # the new world is easier: RS_d lies between them still
        (1.0, 0.0, 0.5, 0.5),
    ],
)
def test_desired_rate_by_hand(rs_p, rs_c, beta, expected):
    assert desired_rate(rs_p, rs_c, beta) == pytest.approx(expected, abs=1e-12)


def test_desired_rate_default_beta_is_the_papers_half():
    assert desired_rate(0.9, 0.5) == pytest.approx(0.7, abs=1e-12)


@pytest.mark.parametrize(("rs_p", "rs_c"), [(0.9, 0.61), (0.3, 0.8), (0.0, 1.0), (0.7, 0.7)])
def test_desired_rate_beta_edges(rs_p, rs_c):
    assert desired_rate(rs_p, rs_c, 0.0) == pytest.approx(rs_c, abs=1e-15)  # keep P as it is
    assert desired_rate(rs_p, rs_c, 1.0) == pytest.approx(rs_p, abs=1e-15)  # full recovery


@pytest.mark.parametrize("beta", [-0.1, -1e-9, 1.0 + 1e-9, 1.5, float("nan")])
def test_desired_rate_rejects_beta_outside_unit_interval(beta):
    with pytest.raises(ValueError, match="beta"):
        desired_rate(0.9, 0.6, beta)


# -- S_r: the states of the last k decisions before each collision -------------------------


def ep(outcome, states):
    return SimpleNamespace(outcome=outcome, states=states)


def test_collision_states_takes_the_last_k_states_of_collisions_only():
    episodes = [
        ep("COLLIDED", [1, 2, 3, 4, 5]),
        ep("REACHED", [6, 7, 8]),
        ep("TIMEOUT", [9, 10, 11]),
        ep("OUT_OF_FIELD", [12, 13, 14]),
        ep("COLLIDED", [20, 21, 22, 23]),
    ]
    got = collision_states(episodes, k=3)
    assert dict(got) == {3: 1, 4: 1, 5: 1, 21: 1, 22: 1, 23: 1}
    assert dict(collision_states(episodes, k=1)) == {5: 1, 23: 1}


def test_collision_states_other_outcomes_only_when_asked():
    episodes = [ep("COLLIDED", [1, 2]), ep("TIMEOUT", [3, 4, 5]), ep("REACHED", [6])]
    assert dict(collision_states(episodes, 2, outcomes=("COLLIDED", "TIMEOUT"))) == {
        1: 1,
        2: 1,
        4: 1,
        5: 1,
    }
    assert dict(collision_states(episodes, 2, outcomes=("TIMEOUT",))) == {4: 1, 5: 1}
    assert dict(collision_states(episodes, 2, outcomes=("REACHED",))) == {6: 1}


def test_collision_states_counts_a_state_once_per_collision():
    episodes = [
        ep("COLLIDED", [9, 7, 5, 7, 7]),  # tail 5, 7, 7: 7 counts once here
        ep("COLLIDED", [7, 8]),  # 7 again in another collision: twice in all
        ep("REACHED", [7, 7, 7]),
    ]
    got = collision_states(episodes, k=3)
    assert dict(got) == {5: 1, 7: 2, 8: 1}
    assert got.most_common(1) == [(7, 2)]


def test_collision_states_k_larger_than_the_episode_takes_all_of_it():
    episodes = [ep("COLLIDED", [4, 5]), ep("COLLIDED", [6])]
    assert dict(collision_states(episodes, k=50)) == {4: 1, 5: 1, 6: 1}


@pytest.mark.parametrize("k", [0, -1, -3])
def test_collision_states_k_below_one_raises(k):
    with pytest.raises(ValueError, match="k"):
        collision_states([ep("COLLIDED", [1, 2, 3])], k=k)


def test_collision_states_takes_outcome_enums_and_numpy_states():
    """The learner's EpisodeResult (an Outcome enum, a list) and the replay's Episode
    (a name, a NumPy array) both work; the states come back as plain ints."""
    episodes = [
        EpisodeResult(Outcome.COLLIDED, 3, [11, 12, 13]),
        EpisodeResult(Outcome.REACHED, 2, [14, 15]),
        ep("COLLIDED", np.array([12, 16], dtype=np.int64)),
    ]
    got = collision_states(episodes, k=2)
    assert dict(got) == {12: 2, 13: 1, 16: 1}
    assert all(type(s) is int for s in got)


def test_collision_states_of_no_collision_is_empty():
    assert not collision_states([ep("REACHED", [1, 2]), ep("TIMEOUT", [3])])
    assert not collision_states([])


# -- S_u: the states in which no action was ever taken -------------------------------------


def test_unexperienced_states():
    visits = np.zeros((6, 9), dtype=np.int64)
    visits[1, 0] = 3
    visits[4, 8] = 1
    visits[5] = 2
    got = unexperienced_states(visits)
    assert got.tolist() == [0, 2, 3]
    assert np.issubdtype(got.dtype, np.integer)
    assert unexperienced_states(np.zeros((4, 9))).tolist() == [0, 1, 2, 3]
    assert unexperienced_states(np.ones((4, 9))).tolist() == []


# -- the change monitor --------------------------------------------------------------------


def llr(rs_p: float, drop: float) -> tuple[float, float]:
    """The log-likelihood ratio of a success and of a failure, rate rs_p - drop vs rs_p."""
    p0, p1 = rs_p, rs_p - drop
    return math.log(p1 / p0), math.log((1 - p1) / (1 - p0))


def stream(rate: float, n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).random(n) < rate


def alarm_time(outcomes: np.ndarray, **kw) -> int | None:
    mon = ChangeMonitor(0.9, **kw)
    for ok in outcomes:
        if mon.update(bool(ok)):
            return mon.alarm_at
    return None


def reference_alarms(rate: float, n: int, seeds: range, rs_p=0.9, drop=0.2, h=None) -> np.ndarray:
    """An independent CUSUM, vectorised over streams: the alarm trial (1-based) of each
    stream, 0 where none. Seeds apart from the ones the monitor is tested on."""
    h = ChangeMonitor(rs_p).threshold if h is None else h  # the monitor's default
    win, loss = llr(rs_p, drop)
    x = np.stack([np.where(stream(rate, n, s), win, loss) for s in seeds])
    c = np.zeros(len(seeds))
    alarm = np.zeros(len(seeds), dtype=np.int64)
    for t in range(n):
        c = np.maximum(0.0, c + x[:, t])
        alarm[(alarm == 0) & (c >= h)] = t + 1
    return alarm


def binom_upper(n: int, p: float, level: float = 0.999) -> int:
    """The smallest m with P(Binomial(n, p) <= m) >= level."""
    cdf = 0.0
    for m in range(n + 1):
        cdf += math.comb(n, m) * p**m * (1 - p) ** (n - m)
        if cdf >= level:
            return m
    return n


def test_statistic_follows_the_cusum_recursion_and_is_never_negative():
    rs_p, drop, h = 0.85, 0.25, 4.0
    win, loss = llr(rs_p, drop)
    outcomes = stream(0.6, 400, seed=3)
    mon = ChangeMonitor(rs_p, drop=drop, threshold=h)
    c = 0.0
    first = None
    for t, ok in enumerate(outcomes, start=1):
        c = max(0.0, c + (win if ok else loss))
        if first is None and c >= h:
            first = t
        raised = mon.update(bool(ok))
        assert mon.statistic == pytest.approx(c, abs=1e-9)
        assert mon.statistic >= 0.0
        assert raised is (first is not None)  # once raised, it stays raised
    assert first is not None, "a 60 % stream against 85 % must raise at some point"
    assert mon.alarm_at == first and mon.changed
    assert mon.trials == len(outcomes) == len(mon.history)
    assert min(mon.history) >= 0.0
    assert mon.history.count(0.0) > 0  # the statistic did hit its floor on the way


def test_a_run_of_successes_keeps_the_statistic_at_zero():
    mon = ChangeMonitor(0.9)
    for _ in range(200):
        assert not mon.update(True)
    assert mon.statistic == 0.0 and mon.alarm_at is None and not mon.changed


def test_consecutive_failures_needed_match_the_threshold():
    """From 0, n failures in a row raise once n * log(0.3 / 0.1) >= the threshold."""
    _, loss = llr(0.9, 0.2)
    mon = ChangeMonitor(0.9)
    need = math.ceil(mon.threshold / loss)
    for i in range(1, need + 1):
        raised = mon.update(False)
        assert raised is (i == need)
    assert mon.alarm_at == need


def test_monitor_detects_a_clear_drop():
    """A fall from 90 % to 50 %: raised within 80 trials in nearly all of 50 seeds, after
    a mean delay inside the bounds the CUSUM's drift gives.

    Bounds (per trial, X the log-likelihood ratio, mu = E[X] > 0 after the drop):
    - miss within n trials: the CUSUM is at least the plain random walk S_n, so a miss
      needs S_n < h; Hoeffding gives P <= exp(-2 (n mu - h)^2 / (n (loss - win)^2)).
    - mean delay: each CUSUM increment has mean in [mu, E[max(X, 0)]], and the
      statistic stops between h and h + loss, so E[T] lies in
      [h / E[max(X, 0)], (h + loss) / mu] (optional stopping).
    """
    rate, n, h = 0.5, 80, ChangeMonitor(0.9).threshold
    win, loss = llr(0.9, 0.2)
    mu = rate * win + (1 - rate) * loss
    assert mu > 0
    p_miss = math.exp(-2 * (n * mu - h) ** 2 / (n * (loss - win) ** 2))
    seeds = range(50)
    delays = [alarm_time(stream(rate, 2000, s)) for s in seeds]
    assert all(d is not None for d in delays)
    misses = sum(d > n for d in delays)
    assert misses <= binom_upper(50, p_miss), (misses, p_miss)
    assert misses <= 5  # "nearly all": at least 45 of 50
    mean = float(np.mean(delays))
    se = float(np.std(delays, ddof=1)) / math.sqrt(len(delays))
    lo, hi = h / ((1 - rate) * loss), (h + loss) / mu
    assert lo - 3 * se <= mean <= hi + 3 * se, (mean, lo, hi)
    # never before the fewest failures that can reach the threshold
    assert min(delays) >= math.ceil(h / loss)


def test_monitor_agrees_with_an_independent_cusum_monte_carlo():
    """False alarms of the monitor on 50 unchanged streams are what an independent CUSUM
    gives on 2000 other streams (within a 99.9 % binomial interval)."""
    n = 1000
    ref = reference_alarms(0.9, n, range(10_000, 12_000))
    p = float(np.mean(ref > 0))
    got = sum(alarm_time(stream(0.9, n, s)) is not None for s in range(50))
    lo = 50 - binom_upper(50, 1 - p)  # lower 0.1 % point
    assert lo <= got <= binom_upper(50, p), (got, p)
    # and on the same stream both agree trial for trial
    for s in range(10_000, 10_020):
        a = alarm_time(stream(0.9, n, s))
        assert (a or 0) == ref[s - 10_000]


def test_simulate_monitor_reports_the_alarm_trial():
    for s in range(10):
        rng_a, seed = np.random.default_rng(s), s
        got = simulate_monitor(0.5, 0.9, 200, rng_a)
        assert got == alarm_time(np.random.default_rng(seed).random(200) < 0.5)


def test_monitor_with_a_threshold_from_the_union_bound_stays_quiet():
    """Under an unchanged rate exp(CUSUM increments) is a mean-one martingale, so a run of
    the walk from any one trial ever climbs h with probability <= exp(-h) (Ville); over the
    n possible starts P(false alarm within n) <= n exp(-h). With h = log(n / delta) the
    monitor false-alarms in at most a fraction delta of the streams."""
    n, delta = 1000, 0.05
    h = math.log(n / delta)
    alarms = sum(alarm_time(stream(0.9, n, s), threshold=h) is not None for s in range(50))
    assert alarms <= binom_upper(50, delta), alarms
    # the same threshold still detects a fall to 50 % within a bounded number of trials
    win, loss = llr(0.9, 0.2)
    mu = 0.5 * win + 0.5 * loss
    delays = [alarm_time(stream(0.5, 2000, s), threshold=h) for s in range(50)]
    assert all(d is not None for d in delays)
    assert float(np.mean(delays)) <= (h + loss) / mu + 3 * np.std(delays) / math.sqrt(50)


def test_default_monitor_stays_quiet_on_an_unchanged_world():
    """rs_p = 0.9 and a true rate of 0.9 for 1000 trials: a false alarm in at most a small
    fraction (here: a per-stream rate of 5 %, 99.9 % binomial bound) of 50 seeds."""
    alarms = sum(alarm_time(stream(0.9, 1000, s)) is not None for s in range(50))
    assert alarms <= binom_upper(50, 0.05), f"{alarms} of 50 unchanged streams raised"


# -- "around" in the state space ------------------------------------------------------------


def test_state_neighbours_in_the_default_space():
    from navlearn.adapt.monitor import state_neighbours
    from navlearn.state.quantizer import Quantizer, default_spec

    spec = default_spec()
    qz = Quantizer(spec)
    radices = spec.radices  # image 17, theta_min 12, d_min 15

    def state(img: int, theta: int, d: int) -> int:
        return (img * radices[1] + theta) * radices[2] + d

    got = state_neighbours([state(4, 0, 7)], spec, radius=1)
    # theta wraps around (bins 11, 0, 1), d_min does not need to; the camera bin stays
    assert got == {state(4, t, d) for t in (11, 0, 1) for d in (6, 7, 8)}
    edge = state_neighbours([state(16, 5, 0)], spec, radius=1)
    assert edge == {state(16, t, d) for t in (4, 5, 6) for d in (0, 1)}  # no d_min below 0
    src = qz.decode(state(4, 0, 7))
    for s in got:  # by the quantiser's own decoding: same camera bins, sonar bins close
        d = qz.decode(s)
        assert (d["g_x"], d["g_h"]) == (src["g_x"], src["g_h"])
        assert abs(d["d_min"] - src["d_min"]) <= 1 and min(d["theta_min"], 12 - d["theta_min"]) <= 1
    assert state_neighbours([state(4, 0, 7)], spec, radius=0) == {state(4, 0, 7)}
