"""The state quantiser: the paper's 3060 states, bijectivity, caps and specs as data."""

from __future__ import annotations

import itertools
import math
from bisect import bisect_right

import numpy as np
import pytest

from navlearn.state.features import IMAGE_FEATURES, sonar_features
from navlearn.state.quantizer import (
    FEATURE_RANGES,
    FeatureBins,
    Quantizer,
    QuantizerSpec,
    SpecError,
    auto_spec,
    default_spec,
)

IMAGE_SETS = (("g_x",), ("g_h",), ("g_x", "g_h"))
RANGE_FEATURES = ("d_min", "d_max", "d_mean", "d_diff", None)
DIRECTION_FEATURES = ("theta_min", "theta_max", "theta_mean", "theta_diff", None)
FIGURE_4 = [
    [*img, *(f for f in (d, t) if f is not None)]
    for img, d, t in itertools.product(IMAGE_SETS, RANGE_FEATURES, DIRECTION_FEATURES)
]


def _bin_centres(feature: str, edges: tuple[float, ...]) -> list[float]:
    """One value inside each bin: the midpoint of its edges, the feature's range closing the
    outermost bins."""
    lo, hi = FEATURE_RANGES[feature]
    bounds = [lo, *edges, hi]
    return [(a + b) / 2 for a, b in zip(bounds, bounds[1:], strict=False)]


def _random_readings(
    rng: np.random.Generator, n: int
) -> list[tuple[list[float], bool, float, float, int]]:
    out = []
    for _ in range(n):
        ranges = np.clip(rng.uniform(-0.5, 3.5, 12), 0.0, 3.0).tolist()
        out.append(
            (
                ranges,
                bool(rng.random() < 0.7),
                float(rng.uniform(-1, 1)),
                float(rng.uniform(0, 1)),
                int(rng.choice([-1, 1])),
            )
        )
    return out


def test_default_spec_has_3060_states() -> None:
    spec = default_spec()
    assert [f.feature for f in spec.features] == ["g_x", "g_h", "theta_min", "d_min"]
    assert [f.bins for f in spec.features] == [3, 5, 12, 15]
    assert spec.image_states == 3 * 5 + 2
    assert spec.n_states == 3060 == 17 * 12 * 15
    assert Quantizer(spec).n_states == 3060
    assert spec.max_states == 3060


def test_default_index_is_a_bijection() -> None:
    """Build a reading inside every one of the 3060 states; each maps to its own index."""
    spec = default_spec()
    q = Quantizer(spec)
    by_name = {f.feature: f.edges for f in spec.features}
    gx_values = _bin_centres("g_x", by_name["g_x"])
    gh_values = _bin_centres("g_h", by_name["g_h"])
    d_values = _bin_centres("d_min", by_name["d_min"])
    assert len(gx_values) == 3 and len(gh_values) == 5 and len(d_values) == 15
    # every sonar direction is its own theta_min bin
    assert len(by_name["theta_min"]) == 11
    image_cases: list[tuple[int, bool, float, float, int, dict]] = []
    for (bx, gx), (bh, gh) in itertools.product(enumerate(gx_values), enumerate(gh_values)):
        image_cases.append((bx * 5 + bh, True, gx, gh, 0, {"g_x": bx, "g_h": bh}))
    image_cases.append((15, False, 0.0, 0.0, 1, {"target": "lost-left"}))
    image_cases.append((16, False, 0.0, 0.0, -1, {"target": "lost-right"}))
    seen = []
    for img, visible, gx, gh, side, image_bins in image_cases:
        for sensor, (bd, d) in itertools.product(range(12), enumerate(d_values)):
            ranges = [3.0] * 12
            ranges[sensor] = d
            s = q.index(ranges, visible, gx, gh, side)
            # documented layout: image block most significant, then sonar features in spec order
            assert s == (img * 12 + sensor) * 15 + bd
            assert q.decode(s) == {**image_bins, "theta_min": sensor, "d_min": bd}
            seen.append(s)
    assert len(seen) == 3060
    assert sorted(seen) == list(range(3060))


def test_bin_edges_belong_to_the_upper_bin() -> None:
    q = Quantizer(default_spec())

    def bins(ranges: list[float], g_x: float = 0.0, g_h: float = 0.5) -> dict:
        return q.decode(q.index(ranges, True, g_x, g_h, 1))

    far = [3.0] * 12
    assert bins(far)["d_min"] == 14  # nothing in range: the farthest bin
    assert bins([0.0] + [3.0] * 11)["d_min"] == 0
    assert bins([0.2] + [3.0] * 11)["d_min"] == 1
    assert bins([0.1999] + [3.0] * 11)["d_min"] == 0
    assert bins(far, g_x=-1.0 / 3.0)["g_x"] == 1
    assert bins(far, g_x=-0.34)["g_x"] == 0
    assert bins(far, g_x=1.0)["g_x"] == 2
    assert bins(far, g_h=0.2)["g_h"] == 1
    assert bins(far, g_h=1.0)["g_h"] == 4
    assert bins(far, g_h=0.0)["g_h"] == 0


def test_lost_left_and_lost_right() -> None:
    q = Quantizer(default_spec())
    ranges = [2.0] * 12
    ranges[5] = 0.9
    left = q.index(ranges, False, 0.7, 0.9, 1)
    right = q.index(ranges, False, 0.7, 0.9, -1)
    assert q.decode(left) == {"target": "lost-left", "theta_min": 5, "d_min": 4}
    assert q.decode(right) == {"target": "lost-right", "theta_min": 5, "d_min": 4}
    # a hidden target's image features are ignored
    assert q.index(ranges, False, -0.9, 0.1, 1) == left
    assert q.index(ranges, False, -0.9, 0.1, -1) == right
    visible = {q.index(ranges, True, gx, gh, 1) for gx in (-0.9, 0, 0.9) for gh in (0.1, 0.9)}
    assert left not in visible and right not in visible


def test_general_path_agrees_with_fast_path() -> None:
    """The default spec's shortcut (d_min, theta_min only) equals binning sonar_features."""
    spec = default_spec()
    q = Quantizer(spec)
    edges = {f.feature: f.edges for f in spec.features}
    for ranges, visible, gx, gh, side in _random_readings(np.random.default_rng(3), 500):
        f = sonar_features(ranges)
        if visible:
            img = bisect_right(edges["g_x"], gx) * 5 + bisect_right(edges["g_h"], gh)
        else:
            img = 15 if side > 0 else 16
        expected = (img * 12 + bisect_right(edges["theta_min"], f["theta_min"])) * 15
        expected += bisect_right(edges["d_min"], f["d_min"])
        assert q.index(ranges, visible, gx, gh, side) == expected


def test_other_feature_combinations_index_by_hand() -> None:
    spec = QuantizerSpec(
        (
            FeatureBins("d_mean", (1.0, 2.0)),
            FeatureBins("g_h", (0.5,)),
            FeatureBins("theta_diff", (45.0, 90.0, 135.0)),
        )
    )
    q = Quantizer(spec)
    assert spec.radices == (2 + 2, 3, 4)
    assert q.n_states == 48
    r = [1.5] * 12
    r[11], r[1] = 0.5, 2.5  # d_mean 1.5, theta_diff 60
    assert q.index(r, True, 0.0, 0.7, 1) == (1 * 3 + 1) * 4 + 1
    assert q.index(r, False, 0.0, 0.7, -1) == (3 * 3 + 1) * 4 + 1
    sonar_only = Quantizer(QuantizerSpec((FeatureBins("d_max", (1.0, 2.0)),)))
    assert sonar_only.n_states == 3
    assert sonar_only.index(r, False, 0.0, 0.0, 1) == 2
    image_only = Quantizer(QuantizerSpec((FeatureBins("g_x", (0.0,)),)))
    assert image_only.n_states == 4
    assert [
        image_only.index(r, v, gx, 0.5, s)
        for v, gx, s in [(1, -0.5, 1), (1, 0.5, 1), (0, 0, 1), (0, 0, -1)]
    ] == [0, 1, 2, 3]


def test_cap_is_enforced() -> None:
    feats = default_spec().features
    assert QuantizerSpec(feats, max_states=3060).n_states == 3060
    with pytest.raises(SpecError, match="3060 states.*cap of 3059"):
        QuantizerSpec(feats, max_states=3059)
    with pytest.raises(SpecError):
        QuantizerSpec.from_dict({**default_spec().to_dict(), "max_states": 100})


@pytest.mark.parametrize(
    "features",
    [
        (),
        (FeatureBins("speed", (1.0,)),),
        (FeatureBins("d_min", (1.0, 1.0)),),
        (FeatureBins("d_min", (2.0, 1.0)),),
        (FeatureBins("d_min", (1.0, math.inf)),),
        (FeatureBins("d_min", (1.0,)), FeatureBins("d_min", (2.0,))),
    ],
)
def test_bad_specs_are_refused(features: tuple[FeatureBins, ...]) -> None:
    with pytest.raises(SpecError):
        QuantizerSpec(features)


@pytest.mark.parametrize("text", ["not json", "{}", '{"features": [{"edges": [1]}]}'])
def test_malformed_json_is_a_spec_error(text: str) -> None:
    with pytest.raises(SpecError):
        QuantizerSpec.from_json(text)


@pytest.mark.parametrize(
    "spec",
    [
        default_spec(),
        auto_spec(["g_x", "g_h", "theta_min", "d_min"]),
        auto_spec(["g_h", "d_mean", "theta_diff"]),
        auto_spec(["g_x", "d_diff"], max_states=200),
        auto_spec(["g_x", "g_h", "theta_mean", "d_max"], max_states=1000),
    ],
    ids=lambda s: s.label,
)
def test_json_round_trip(spec: QuantizerSpec) -> None:
    back = QuantizerSpec.from_json(spec.to_json())
    assert back == spec
    assert back.n_states == spec.n_states
    qa, qb = Quantizer(spec), Quantizer(back)
    for reading in _random_readings(np.random.default_rng(11), 200):
        assert qa.index(*reading) == qb.index(*reading)


def test_auto_spec_of_the_paper_features_is_the_default() -> None:
    auto = auto_spec(["g_x", "g_h", "theta_min", "d_min"])
    assert auto.n_states == 3060
    d = default_spec()
    assert [f.feature for f in auto.features] == [f.feature for f in d.features]
    for a, b in zip(auto.features, d.features, strict=True):
        assert a.edges == pytest.approx(b.edges, abs=1e-12), a.feature


@pytest.mark.parametrize("features", FIGURE_4, ids=lambda f: "+".join(f))
def test_auto_spec_respects_the_cap_in_the_figure_4_sweep(features: list[str]) -> None:
    spec = auto_spec(features, max_states=3060)
    assert [f.feature for f in spec.features] == features
    assert spec.max_states == 3060
    image = [f.bins for f in spec.features if f.feature in IMAGE_FEATURES]
    sonar = [f.bins for f in spec.features if f.feature not in IMAGE_FEATURES]
    assert spec.n_states == (math.prod(image) + 2) * math.prod(sonar) <= 3060
    assert all(f.bins >= 2 for f in spec.features)
    q = Quantizer(spec)
    for reading in _random_readings(np.random.default_rng(5), 100):
        assert 0 <= q.index(*reading) < spec.n_states


@pytest.mark.parametrize("cap", [20, 100, 500])
def test_auto_spec_coarsens_to_a_lower_cap(cap: int) -> None:
    for features in (
        ["g_x", "g_h", "d_min", "theta_min"],
        ["g_h", "d_mean"],
        ["g_x", "theta_diff"],
    ):
        spec = auto_spec(features, max_states=cap)
        assert spec.n_states <= cap, (features, cap, spec.n_states)
        assert [f.feature for f in spec.features] == features
