"""Worlds as data: the field, the target, the obstacles, the start region and the time limit.

A world is a TOML file. The five built-in worlds E1..E5 (and four earlier layouts of
E2..E5, :data:`EARLIER_WORLDS`) live in ``navlearn/worlds/``; a user's world is any file in the same format::

    name = "E1"
    description = "one obstacle between the start strip and the target"
    time_limit = 60.0          # seconds per trial

    [field]                    # metres; the field spans [0, width] x [0, height]
    width = 6.0
    height = 6.0

    [target]                   # metres
    x = 3.0
    y = 5.3
    radius = 0.2               # optional, default 0.2

    [[obstacles]]              # any number, circles
    x = 3.0
    y = 3.0

    [start]                    # start poses are drawn uniformly from this box
    x = [1.5, 4.5]             # metres
    y = [0.4, 1.0]             # metres
    heading = [45.0, 135.0]    # degrees, counter-clockwise from +x (90 = facing +y)

    [noise]                    # optional: how noisy the robot is (navlearn.sim.noise);
    wheel = 0.1                # a file without it gets navlearn.sim.noise.DEFAULT, and
    sonar = 0.02               # keys left out are 0 (no noise of that kind)

A file with an error is refused with a :class:`WorldError` whose message names the file,
the field and the problem.
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any, NoReturn

import numpy as np

from navlearn.errors import NoiseError, WorldError
from navlearn.sim.noise import DEFAULT, OFF, NoiseSpec
from navlearn.tomlfile import parse_toml, read_toml

OBJECT_RADIUS = 0.2  # metres, the paper's trash cans (docs/design.md)
ROBOT_RADIUS = 0.2  # metres (docs/design.md)
BUILTIN_WORLDS = ("E1", "E2", "E3", "E4", "E5")  # the paper's sequence
# earlier layouts of E2..E5, kept by name for the noise-free runs docs/REPRODUCTION.md
# re-runs (docs/noise.md compares them)
EARLIER_WORLDS = ("E2-near", "E3-guarded", "E4-guarded", "E5-centred")
NAMED_WORLDS = BUILTIN_WORLDS + EARLIER_WORLDS  # every world loadable by name, listed so
# Caps (docs/design.md, "Hostile input"): an episode of a looping policy lasts the whole
# time limit, so an hour of simulated time (18,000 sensing periods) bounds every trial's
# time and memory; a field and an obstacle count far beyond any layout we study bound
# the sensors' work per step and a world file's size.
MAX_TIME_LIMIT = 3600.0  # seconds of simulated time per trial
MAX_OBSTACLES = 256
MAX_FIELD = 1000.0  # metres, width and height


@dataclass(frozen=True)
class Circle:
    """A round object on the field."""

    x: float  # metres
    y: float  # metres
    radius: float = OBJECT_RADIUS  # metres


@dataclass(frozen=True)
class StartRegion:
    """The box that start poses are drawn from."""

    x: tuple[float, float]  # metres
    y: tuple[float, float]  # metres
    heading: tuple[float, float]  # degrees, counter-clockwise from +x


@dataclass(frozen=True)
class World:
    """One environment: field, target, obstacles, start region and time limit."""

    name: str
    width: float  # metres
    height: float  # metres
    target: Circle
    obstacles: tuple[Circle, ...]
    start: StartRegion
    time_limit: float = 60.0  # seconds per trial
    description: str = ""
    source: str = ""  # the file the world was read from
    noise: NoiseSpec = DEFAULT  # how noisy the robot is here (navlearn.sim.noise)

    def with_noise(self, noise: NoiseSpec | None) -> World:
        """This world with another noise (None: as it is)."""
        return self if noise is None or noise == self.noise else replace(self, noise=noise)

    def sample_start(self, rng: np.random.Generator) -> tuple[float, float, float]:
        """One start pose (x m, y m, heading rad) drawn uniformly from the start region."""
        x = rng.uniform(*self.start.x)
        y = rng.uniform(*self.start.y)
        h = math.radians(rng.uniform(*self.start.heading))
        return float(x), float(y), float(h)

    def sample_starts(self, seed: int, n: int) -> list[tuple[float, float, float]]:
        """``n`` start poses from a fixed seed: the evaluation starts (docs/learning.md)."""
        rng = np.random.default_rng(seed)
        return [self.sample_start(rng) for _ in range(n)]

    def pose_is_free(self, x: float, y: float) -> bool:
        """Whether a robot centred at (x, y) touches nothing and stands inside the field."""
        if not (0.0 <= x <= self.width and 0.0 <= y <= self.height):
            return False
        for c in (self.target, *self.obstacles):
            if math.hypot(x - c.x, y - c.y) <= c.radius + ROBOT_RADIUS:
                return False
        return True

    def to_dict(self) -> dict[str, Any]:
        """The world as plain data (what a recording stores)."""
        return {
            "name": self.name,
            "description": self.description,
            "time_limit": self.time_limit,
            "field": {"width": self.width, "height": self.height},
            "target": {"x": self.target.x, "y": self.target.y, "radius": self.target.radius},
            "obstacles": [{"x": o.x, "y": o.y, "radius": o.radius} for o in self.obstacles],
            "start": {
                "x": list(self.start.x),
                "y": list(self.start.y),
                "heading": list(self.start.heading),
            },
            "noise": self.noise.to_dict(),
        }


_TOP_KEYS = {
    "name",
    "description",
    "time_limit",
    "field",
    "target",
    "obstacles",
    "start",
    "noise",
}

_Fail = Callable[[str, str], NoReturn]
"""``fail(where, problem)``: raise the parse's :class:`WorldError` for that field."""


def _number(where: str, value: Any, fail: _Fail) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        fail(where, f"must be a number, got {value!r}")
    if not math.isfinite(value):
        fail(where, f"must be finite, got {value!r}")
    return float(value)


def _table(
    where: str, value: Any, keys: set[str], required: set[str], fail: _Fail
) -> dict[str, Any]:
    if not isinstance(value, dict):
        fail(where, f"must be a table, got {type(value).__name__}")
    for k in value:
        if k not in keys:
            fail(f"{where}.{k}" if where else k, f"unknown key (expected one of {sorted(keys)})")
    for k in sorted(required):
        if k not in value:
            fail(f"{where}.{k}" if where else k, "is missing")
    return value


def _circle(where: str, value: Any, fail: _Fail) -> Circle:
    t = _table(where, value, {"x", "y", "radius"}, {"x", "y"}, fail)
    r = _number(f"{where}.radius", t.get("radius", OBJECT_RADIUS), fail)
    if r <= 0:
        fail(f"{where}.radius", f"must be positive, got {r}")
    return Circle(_number(f"{where}.x", t["x"], fail), _number(f"{where}.y", t["y"], fail), r)


def _interval(where: str, value: Any, fail: _Fail) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        fail(where, f"must be [low, high], got {value!r}")
    lo, hi = (_number(where, v, fail) for v in value)
    if lo > hi:
        fail(where, f"low {lo} is above high {hi}")
    return lo, hi


def parse_world(
    data: dict[str, Any], source: str = "<world>", default_noise: NoiseSpec = DEFAULT
) -> World:
    """Validate plain data (a parsed TOML file) and build the :class:`World`.

    A world without a ``noise`` table gets ``default_noise``.
    """

    def fail(where: str, problem: str) -> NoReturn:
        raise WorldError(f"{source}: {where}: {problem}")

    _table("", data, _TOP_KEYS, {"field", "target", "start"}, fail)
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str) or not name:
        fail("name", "must be a non-empty string")
    time_limit = _number("time_limit", data.get("time_limit", 60.0), fail)
    if time_limit <= 0:
        fail("time_limit", f"must be positive, got {time_limit}")
    if time_limit > MAX_TIME_LIMIT:
        fail("time_limit", f"at most {MAX_TIME_LIMIT:g} s of simulated time, got {time_limit:g}")
    field = _table("field", data["field"], {"width", "height"}, {"width", "height"}, fail)
    width, height = (_number(f"field.{k}", field[k], fail) for k in ("width", "height"))
    if width <= 0 or height <= 0:
        fail("field", f"width and height must be positive, got {width} x {height}")
    if width > MAX_FIELD or height > MAX_FIELD:
        fail("field", f"at most {MAX_FIELD:g} m a side, got {width:g} x {height:g}")
    target = _circle("target", data["target"], fail)
    raw_obstacles = data.get("obstacles", [])
    if not isinstance(raw_obstacles, list):
        fail("obstacles", "must be an array of tables ([[obstacles]])")
    if len(raw_obstacles) > MAX_OBSTACLES:
        fail("obstacles", f"at most {MAX_OBSTACLES}, got {len(raw_obstacles)}")
    obstacles = tuple(_circle(f"obstacles[{i}]", o, fail) for i, o in enumerate(raw_obstacles))
    st = _table("start", data["start"], {"x", "y", "heading"}, {"x", "y", "heading"}, fail)
    start = StartRegion(
        _interval("start.x", st["x"], fail),
        _interval("start.y", st["y"], fail),
        _interval("start.heading", st["heading"], fail),
    )

    named = [("target", target)] + [(f"obstacles[{i}]", o) for i, o in enumerate(obstacles)]
    for where, c in named:
        if not (c.radius <= c.x <= width - c.radius and c.radius <= c.y <= height - c.radius):
            fail(where, f"({c.x}, {c.y}) r={c.radius} lies outside the {width} x {height} field")
    for i, (wa, a) in enumerate(named):
        for wb, b in named[i + 1 :]:
            if math.hypot(a.x - b.x, a.y - b.y) < a.radius + b.radius:
                fail(wb, f"overlaps {wa}")
    (x0, x1), (y0, y1) = start.x, start.y
    if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
        fail("start", f"region x {start.x}, y {start.y} is not inside the field")
    for where, c in named:
        # nearest point of the start box to the circle centre
        nx, ny = min(max(c.x, x0), x1), min(max(c.y, y0), y1)
        if math.hypot(nx - c.x, ny - c.y) <= c.radius + ROBOT_RADIUS:
            fail("start", f"region x {start.x}, y {start.y} puts the robot inside {where}")
    description = data.get("description", "")
    if not isinstance(description, str):
        fail("description", "must be a string")
    noise = default_noise
    if "noise" in data:
        try:
            noise = NoiseSpec.from_dict(data["noise"])
        except NoiseError as exc:  # its message names the key: "noise.KEY: problem"
            raise WorldError(f"{source}: {exc}") from None
    return World(
        name, width, height, target, obstacles, start, time_limit, description, source, noise
    )


def load_world(name_or_path: str | Path) -> World:
    """A built-in world by name (one of :data:`NAMED_WORLDS`: ``"E1"``..``"E5"`` and the
    earlier layouts) or a world file by path."""
    text_name = str(name_or_path)
    if text_name in NAMED_WORLDS:
        ref = resources.files("navlearn") / "worlds" / f"{text_name}.toml"
        return _from_text(ref.read_text(encoding="utf-8"), f"{text_name}.toml")
    path = Path(name_or_path)
    if not path.exists():
        hint = closest_world(text_name)
        raise WorldError(
            f"{text_name}: no such world{f', did you mean {hint}?' if hint else ''} "
            f"(built-in worlds: {', '.join(NAMED_WORLDS)})"
        )
    return parse_world(read_toml(path, WorldError, "world file"), str(path))


def closest_world(name: str) -> str | None:
    """The built-in world a mistyped ``name`` most likely means (``e2``, ``E22``: E2), or
    None when none is close."""
    folded = {n.casefold(): n for n in NAMED_WORLDS}
    close = difflib.get_close_matches(name.casefold(), folded, n=1, cutoff=0.5)
    return folded[close[0]] if close else None


def _from_text(text: str, source: str) -> World:
    return parse_world(parse_toml(text, source, WorldError), source)


def world_from_dict(data: dict[str, Any], source: str = "<recording>") -> World:
    """Rebuild a world from :meth:`World.to_dict` output (as stored in a recording).

    A stored world without ``noise`` was recorded before noise existed: it had none.
    """
    if not isinstance(data, dict):
        raise WorldError(f"{source}: world_data must be a table, got {type(data).__name__}")
    d = dict(data)
    d.pop("source", None)
    return parse_world(d, source, default_noise=OFF)
