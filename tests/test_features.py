"""Primitive features of paper Table 1 against hand-computed values."""

from __future__ import annotations

import itertools

import pytest

from navlearn.state.features import (
    FEATURES,
    IMAGE_FEATURES,
    SONAR_FEATURES,
    all_features,
    sonar_features,
)


def _profile(nearest: int, farthest: int, near: float = 0.5, far: float = 2.5) -> list[float]:
    """Twelve readings, 1.5 m everywhere except ``near`` at one index, ``far`` at another."""
    r = [1.5] * 12
    r[nearest] = near
    r[farthest] = far
    return r


def test_feature_names_are_table_1() -> None:
    assert set(IMAGE_FEATURES) == {"g_x", "g_h"}
    assert set(SONAR_FEATURES) == {
        "d_min",
        "d_max",
        "d_mean",
        "d_diff",
        "theta_min",
        "theta_max",
        "theta_mean",
        "theta_diff",
    }
    assert set(FEATURES) == set(IMAGE_FEATURES) | set(SONAR_FEATURES)
    assert len(FEATURES) == 10


def test_hand_computed_profile() -> None:
    r = [2.0, 3.0, 1.0, 2.5, 0.5, 2.8, 2.9, 1.5, 2.2, 3.0, 0.7, 1.1]
    f = sonar_features(r)
    assert f["d_min"] == 0.5
    assert f["d_max"] == 3.0
    assert f["d_mean"] == pytest.approx(23.2 / 12, rel=1e-12)
    assert f["d_diff"] == pytest.approx(2.5, rel=1e-12)
    assert f["theta_min"] == 120.0  # sensor 4
    assert f["theta_max"] == 30.0  # sensors 1 and 9 tie: the lowest index wins
    assert f["theta_diff"] == 90.0
    assert f["theta_mean"] == 75.0


def test_ties_go_to_the_lowest_index() -> None:
    r = [2.0, 1.0, 2.0, 1.0, 3.0, 2.0, 3.0, 2.0, 2.0, 2.0, 2.0, 2.0]
    f = sonar_features(r)
    assert (f["theta_min"], f["theta_max"]) == (30.0, 120.0)
    flat = sonar_features([1.25] * 12)
    assert flat == {
        "d_min": 1.25,
        "d_max": 1.25,
        "d_mean": 1.25,
        "d_diff": 0.0,
        "theta_min": 0.0,
        "theta_max": 0.0,
        "theta_mean": 0.0,
        "theta_diff": 0.0,
    }


@pytest.mark.parametrize(
    ("nearest", "farthest", "width", "mean"),
    [
        (11, 1, 60.0, 0.0),  # 330 and 30 deg: across zero
        (1, 11, 60.0, 0.0),  # the same, swapped
        (10, 2, 120.0, 0.0),  # 300 and 60
        (9, 1, 120.0, 330.0),  # 270 and 30: the short arc runs through 0
        (0, 11, 30.0, 345.0),  # 0 and 330
        (11, 0, 30.0, 345.0),
        (2, 5, 90.0, 105.0),  # 60 and 150, no wrap
        (8, 3, 150.0, 165.0),  # 240 and 90
        (4, 10, 180.0, None),  # 120 and 300: opposite, either midpoint
    ],
)
def test_direction_features_wrap_around(
    nearest: int, farthest: int, width: float, mean: float | None
) -> None:
    f = sonar_features(_profile(nearest, farthest))
    assert f["theta_min"] == 30.0 * nearest
    assert f["theta_max"] == 30.0 * farthest
    assert f["theta_diff"] == pytest.approx(width, abs=1e-9)
    if mean is None:
        assert f["theta_mean"] in (pytest.approx(30.0), pytest.approx(210.0))
    else:
        assert f["theta_mean"] == pytest.approx(mean, abs=1e-9)
    assert 0.0 <= f["theta_mean"] < 360.0


def test_direction_features_every_pair() -> None:
    """theta_mean +- theta_diff / 2 lands on theta_min and theta_max, along the short arc."""
    for i, j in itertools.permutations(range(12), 2):
        f = sonar_features(_profile(i, j))
        ti, tj = 30.0 * i, 30.0 * j
        gap = abs(ti - tj) % 360.0
        short = min(gap, 360.0 - gap)
        assert f["theta_diff"] == pytest.approx(short), (i, j)
        ends = sorted(
            round((f["theta_mean"] + s * f["theta_diff"] / 2) % 360.0, 9) for s in (-1, 1)
        )
        assert ends == sorted((ti, tj)), (i, j, f)


def test_range_features() -> None:
    r = [0.3 + 0.2 * k for k in range(12)]  # 0.3 .. 2.5
    f = sonar_features(r)
    assert f["d_min"] == pytest.approx(0.3)
    assert f["d_max"] == pytest.approx(2.5)
    assert f["d_mean"] == pytest.approx((0.3 + 2.5) / 2)
    assert f["d_diff"] == pytest.approx(2.2)
    assert (f["theta_min"], f["theta_max"]) == (0.0, 330.0)
    assert f["theta_diff"] == 30.0 and f["theta_mean"] == 345.0


def test_all_features_adds_the_image() -> None:
    r = _profile(3, 7)
    f = all_features(r, -0.4, 0.35)
    assert set(f) == set(FEATURES)
    assert f["g_x"] == -0.4 and f["g_h"] == 0.35
    assert {k: f[k] for k in SONAR_FEATURES} == sonar_features(r)
