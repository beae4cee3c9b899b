"""The state quantiser as data: a spec names features and their bin edges (docs/design.md).

A spec lists features of paper Table 1 with the edges of their bins (``n`` edges make
``n + 1`` bins; a value ``v`` falls in bin ``i`` when ``edges[i-1] <= v < edges[i]``).
Image features (g_x, g_h) only exist while the target is visible, so they form one block
with two extra states, "lost to the left" and "lost to the right". The state index is
mixed-radix: the image block is the most significant digit, then the sonar features in
the order the spec lists them.

The default spec is the paper's x = (g_x, g_h, theta_min, d_min):
(3 x 5 + 2) x 12 x 15 = 3060 states.
"""

from __future__ import annotations

import json
import math
from bisect import bisect_right
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from navlearn.errors import SpecError
from navlearn.state.features import FEATURES, IMAGE_FEATURES, SONAR_FEATURES, sonar_features

# where each feature's values live, for specs built automatically (Figure 4)
FEATURE_RANGES: dict[str, tuple[float, float]] = {
    "g_x": (-1.0, 1.0),
    "g_h": (0.0, 1.0),
    "d_min": (0.0, 3.0),
    "d_max": (0.0, 3.0),
    "d_mean": (0.0, 3.0),
    "d_diff": (0.0, 3.0),
    "theta_min": (0.0, 360.0),
    "theta_max": (0.0, 360.0),
    "theta_mean": (0.0, 360.0),
    "theta_diff": (0.0, 180.0),
}
# the resolution a feature gets when the cap allows it
DEFAULT_BINS: dict[str, int] = {
    "g_x": 3,
    "g_h": 5,
    "d_min": 15,
    "d_max": 15,
    "d_mean": 15,
    "d_diff": 15,
    "theta_min": 12,
    "theta_max": 12,
    "theta_mean": 12,
    "theta_diff": 7,
}
LOST_STATES = 2  # "lost to the left", "lost to the right"


@dataclass(frozen=True)
class FeatureBins:
    """One feature and the edges of its bins."""

    feature: str
    edges: tuple[float, ...]

    @property
    def bins(self) -> int:
        return len(self.edges) + 1


@dataclass(frozen=True)
class QuantizerSpec:
    """Which features make the state, and how each is binned."""

    features: tuple[FeatureBins, ...]
    max_states: int | None = None  # a cap on the number of states, checked
    name: str = ""

    def __post_init__(self) -> None:
        names = [f.feature for f in self.features]
        if not names:
            raise SpecError("a quantiser spec needs at least one feature")
        for f in self.features:
            if f.feature not in FEATURES:
                raise SpecError(f"unknown feature {f.feature!r} (known: {', '.join(FEATURES)})")
            if any(b <= a for a, b in zip(f.edges, f.edges[1:], strict=False)):
                raise SpecError(f"edges of {f.feature} must increase strictly")
            if any(not math.isfinite(e) for e in f.edges):
                raise SpecError(f"edges of {f.feature} must be finite")
        if len(set(names)) != len(names):
            raise SpecError(f"a feature appears twice in {names}")
        if self.max_states is not None and self.n_states > self.max_states:
            raise SpecError(f"spec has {self.n_states} states, above its cap of {self.max_states}")

    @property
    def image(self) -> tuple[FeatureBins, ...]:
        """The image features, in spec order."""
        return tuple(f for f in self.features if f.feature in IMAGE_FEATURES)

    @property
    def sonar(self) -> tuple[FeatureBins, ...]:
        """The sonar features, in spec order."""
        return tuple(f for f in self.features if f.feature in SONAR_FEATURES)

    @property
    def image_states(self) -> int:
        """Size of the image block: visible combinations plus the two lost states (or 1)."""
        if not self.image:
            return 1
        return math.prod(f.bins for f in self.image) + LOST_STATES

    @property
    def radices(self) -> tuple[int, ...]:
        """Digit sizes of the mixed-radix index, most significant first."""
        return (self.image_states, *(f.bins for f in self.sonar))

    @property
    def n_states(self) -> int:
        return math.prod(self.radices)

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "max_states": self.max_states,
            "features": [{"feature": f.feature, "edges": list(f.edges)} for f in self.features],
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> QuantizerSpec:
        try:
            feats = tuple(
                FeatureBins(str(f["feature"]), tuple(float(e) for e in f["edges"]))
                for f in data["features"]
            )
            cap = data.get("max_states")
            return cls(feats, None if cap is None else int(cap), str(data.get("name", "")))
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, SpecError):
                raise
            raise SpecError(f"malformed quantiser spec: {exc!r}") from None

    @classmethod
    def from_json(cls, text: str) -> QuantizerSpec:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SpecError(f"quantiser spec is not JSON: {exc}") from None
        return cls.from_dict(data)

    @property
    def label(self) -> str:
        """A short name such as ``g_x+g_h+theta_min+d_min``."""
        return self.name or "+".join(f.feature for f in self.features)


def uniform_edges(feature: str, bins: int) -> tuple[float, ...]:
    """Edges that split a feature's range into ``bins`` equal bins.

    Direction features are centred on the sonar directions: with 12 bins every sensor
    has its own bin, as theta_min has in the paper's space.
    """
    lo, hi = FEATURE_RANGES[feature]
    if bins <= 1:
        return ()
    if feature in ("theta_min", "theta_max", "theta_mean"):
        w = (hi - lo) / bins
        return tuple(lo + (k + 0.5) * w for k in range(bins - 1))
    w = (hi - lo) / bins
    return tuple(lo + k * w for k in range(1, bins))


def auto_spec(features: Sequence[str], max_states: int = 3060) -> QuantizerSpec:
    """A spec of the given features at their default resolution, coarsened to the cap.

    While the state count exceeds ``max_states``, the feature with the most bins loses
    one, so every space in a sweep respects the same memory constraint (paper 3.3).
    """
    unknown = [f for f in features if f not in DEFAULT_BINS]
    if unknown:
        raise SpecError(f"unknown feature {unknown[0]!r} (known: {', '.join(FEATURES)})")
    bins = {f: DEFAULT_BINS[f] for f in features}

    def count() -> int:
        img = [bins[f] for f in features if f in IMAGE_FEATURES]
        son = [bins[f] for f in features if f in SONAR_FEATURES]
        return (math.prod(img) + LOST_STATES if img else 1) * math.prod(son)

    while count() > max_states:
        widest = max(bins, key=lambda f: bins[f])
        if bins[widest] <= 1:
            break
        bins[widest] -= 1
    feats = tuple(FeatureBins(f, _edges_for(f, bins[f])) for f in features)
    return QuantizerSpec(feats, max_states, "+".join(features))


def _edges_for(feature: str, bins: int) -> tuple[float, ...]:
    if feature == "g_x" and bins == 3:
        return (-1.0 / 3.0, 1.0 / 3.0)
    if feature == "g_h" and bins == 5:
        return DEFAULT_G_H_EDGES
    return uniform_edges(feature, bins)


# g_h bins: an image height of 0.2, 0.3, 0.45, 0.7 is a target about 3.5, 2.3, 1.5, 1.0 m away
DEFAULT_G_H_EDGES = (0.2, 0.3, 0.45, 0.7)


def default_spec() -> QuantizerSpec:
    """The paper's x = (g_x, g_h, theta_min, d_min), 3060 states (docs/design.md)."""
    return QuantizerSpec(
        (
            FeatureBins("g_x", (-1.0 / 3.0, 1.0 / 3.0)),
            FeatureBins("g_h", DEFAULT_G_H_EDGES),
            FeatureBins("theta_min", uniform_edges("theta_min", 12)),
            FeatureBins("d_min", tuple(k / 5 for k in range(1, 15))),  # 20 cm bins
        ),
        max_states=3060,
        name="paper",
    )


@dataclass
class Quantizer:
    """A spec compiled for the hot path: sensor readings in, state index out."""

    spec: QuantizerSpec
    _image: list[tuple[str, list[float]]] = field(init=False)
    _sonar: list[tuple[str, list[float]]] = field(init=False)
    _radices: tuple[int, ...] = field(init=False)

    def __post_init__(self) -> None:
        self._image = [(f.feature, list(f.edges)) for f in self.spec.image]
        self._sonar = [(f.feature, list(f.edges)) for f in self.spec.sonar]
        self._radices = self.spec.radices
        self._fast = {f for f, _ in self._sonar} <= {"d_min", "theta_min"}
        self.n_states = self.spec.n_states

    def index(
        self, ranges: Sequence[float], visible: bool, g_x: float, g_h: float, side: int
    ) -> int:
        """The discrete state of one reading (sonar ranges in metres, camera features)."""
        idx = 0
        if self._image:
            if visible:
                img = 0
                for name, edges in self._image:
                    img = img * (len(edges) + 1) + bisect_right(
                        edges, g_x if name == "g_x" else g_h
                    )
            else:
                n_vis = self._radices[0] - LOST_STATES
                img = n_vis if side > 0 else n_vis + 1
            idx = img
        if self._sonar:
            if self._fast:  # d_min and theta_min without a features dict (the hot path)
                d = min(ranges)
                seq = ranges if isinstance(ranges, tuple | list) else list(ranges)
                theta = seq.index(d) * 30.0
                for name, edges in self._sonar:
                    idx = idx * (len(edges) + 1) + bisect_right(
                        edges, d if name == "d_min" else theta
                    )
                return idx
            feats = sonar_features(ranges)
            for name, edges in self._sonar:
                idx = idx * (len(edges) + 1) + bisect_right(edges, feats[name])
        return idx

    def decode(self, index: int) -> dict[str, int | str]:
        """The per-feature bins of a state index (image block: bin pair or 'lost-left/right')."""
        if not 0 <= index < self.n_states:
            raise ValueError(f"state {index} outside 0..{self.n_states - 1}")
        digits = []
        for radix in reversed(self._radices):
            digits.append(index % radix)
            index //= radix
        digits.reverse()
        out: dict[str, int | str] = {}
        if self._image:
            img = digits[0]
            n_vis = self._radices[0] - LOST_STATES
            if img >= n_vis:
                out["target"] = "lost-left" if img == n_vis else "lost-right"
            else:
                for name, edges in reversed(self._image):
                    out[name] = img % (len(edges) + 1)
                    img //= len(edges) + 1
        for (name, _), d in zip(self._sonar, digits[1:], strict=True):
            out[name] = d
        return out
