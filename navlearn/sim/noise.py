"""Noise as data: how the simulated robot's wheels slip and its senses err (docs/noise.md).

The paper's robot was a real one (Yamabico): its wheels slip and its sonars are noisy. A
simulator without noise is a clock, and in it a greedy policy over aliased states loops
in place for ever once the world changes (docs/REPRODUCTION.md). A :class:`NoiseSpec`
says how much of each kind of noise there is; ``NoiseSpec()`` (:data:`OFF`) is the
deterministic simulator, exactly.

| key | what | unit |
|---|---|---|
| ``wheel`` | each wheel's speed is multiplied by ``1 + wheel * N(0, 1)``, drawn per wheel per sensing period (clipped at 0: a wheel does not turn backwards by slipping) | - |
| ``sonar`` | each range with an echo gets ``+ sonar * N(0, 1)``, then is clipped to 0..3 m | m |
| ``sonar_miss`` | probability that a reading comes back at maximum range (a missed echo) | - |
| ``camera_gx`` | the visible target's g_x gets ``+ camera_gx * N(0, 1)``, clipped to -1..1 | image half-widths |
| ``camera_gh`` | its g_h gets ``+ camera_gh * N(0, 1)``, clipped to 0..1 | image heights |
| ``camera_miss`` | probability that the camera misses the target for one frame | - |

Where noise comes from (so that a batched simulator can draw the same): the first draw
from the env's ``np_random`` after ``reset(seed=...)`` seeds the episode's own noise
generator (before the env draws a start pose, so the noise does not depend on how the
start was chosen); that generator draws the noise in blocks of :data:`BLOCK` sensing
periods, each block in one fixed order (:func:`draw_block`). Row ``k`` of block ``b``
holds the noise of the reading at period ``b * BLOCK + k`` and of the wheels while
driving from that period to the next. With noise off nothing is drawn. So an episode's
recorded seed, its start pose and its actions reproduce its recorded readings exactly,
and :func:`episode_noise` gives the noise of any period from the seed alone.

Noise is given by a world file's optional ``[noise]`` table (a file without one gets
:data:`DEFAULT`), by ``noise=`` on the env, and by ``--noise off|default|FILE`` on the
command line (FILE: a TOML file with a ``[noise]`` table, such as a world file).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium.utils.seeding import np_random  # what gymnasium's reset seeds with

from navlearn.errors import NoiseError
from navlearn.tomlfile import read_toml

BLOCK = 64  # sensing periods drawn at once (12.8 s at 0.2 s; short trials waste little)


@dataclass(frozen=True)
class NoiseSpec:
    """How noisy the robot is; every field 0 is the deterministic simulator."""

    wheel: float = 0.0
    """relative standard deviation of each wheel's speed, per wheel per sensing period"""
    sonar: float = 0.0
    """metres, standard deviation of a sonar range that has an echo"""
    sonar_miss: float = 0.0
    """probability that a sonar reading comes back at maximum range (a missed echo)"""
    camera_gx: float = 0.0
    """standard deviation of the target's horizontal image position g_x (-1..1)"""
    camera_gh: float = 0.0
    """standard deviation of the target's image height g_h (0..1)"""
    camera_miss: float = 0.0
    """probability that the camera misses a visible target for one frame"""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise NoiseError(f"noise.{f.name}: must be a number, got {v!r}")
            if not math.isfinite(v) or v < 0:
                raise NoiseError(f"noise.{f.name}: must be finite and >= 0, got {v!r}")
            if f.name.endswith("_miss") and v > 1:
                raise NoiseError(f"noise.{f.name}: is a probability, must be <= 1, got {v!r}")
            object.__setattr__(self, f.name, float(v))

    @property
    def enabled(self) -> bool:
        """Whether any noise is drawn at all."""
        return any(getattr(self, f.name) > 0 for f in fields(self))

    @property
    def label(self) -> str:
        """``off``, ``default`` or the values, for a line of output."""
        if self == OFF:
            return "off"
        values = ", ".join(f"{f.name} {getattr(self, f.name):g}" for f in fields(self))
        return f"default ({values})" if self == DEFAULT else values

    def to_dict(self) -> dict[str, float]:
        """The spec as plain data (what a recording's metadata stores)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str = "noise") -> NoiseSpec:
        """Validate plain data (a ``[noise]`` table) into a spec; errors name the key."""
        if not isinstance(data, dict):
            raise NoiseError(f"{where}: must be a table, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        for k in data:
            if k not in known:
                raise NoiseError(f"{where}.{k}: unknown key (expected one of {sorted(known)})")
        try:
            return cls(**data)
        except NoiseError as exc:
            raise NoiseError(str(exc).replace("noise.", f"{where}.", 1)) from None


OFF = NoiseSpec()
"""The deterministic simulator (no draw at all)."""

DEFAULT = NoiseSpec(
    wheel=0.1, sonar=0.02, sonar_miss=0.01, camera_gx=0.02, camera_gh=0.01, camera_miss=0.02
)
"""The default noise, chosen by the sweep in docs/noise.md."""


def load_noise(path: str | Path) -> NoiseSpec:
    """The ``[noise]`` table of a TOML file (a noise file or a world file)."""
    p = Path(path)
    data = read_toml(p, NoiseError, "noise file")  # bounded, as a world file is
    if "noise" not in data:
        raise NoiseError(f"{p}: has no [noise] table")
    try:
        return NoiseSpec.from_dict(data["noise"])
    except NoiseError as exc:
        raise NoiseError(f"{p}: {exc}") from None


def resolve_noise(value: str | Path | NoiseSpec | dict[str, Any] | None) -> NoiseSpec | None:
    """``--noise`` / ``noise=`` to a spec: ``off``, ``default``, a file, a dict or a spec.

    None stays None (the world's own noise applies).
    """
    if value is None or isinstance(value, NoiseSpec):
        return value
    if isinstance(value, dict):
        return NoiseSpec.from_dict(value)
    text = str(value)
    if text == "off":
        return OFF
    if text == "default":
        return DEFAULT
    if not Path(text).exists():
        raise NoiseError(f"{text}: not 'off', 'default' or a noise file")
    return load_noise(text)


def episode_generator(seed: int) -> np.random.Generator:
    """The noise generator of an episode the env was reset with ``reset(seed=seed)``."""
    return np.random.default_rng(int(np_random(seed)[0].integers(2**63)))


def episode_noise(spec: NoiseSpec, seed: int, period: int) -> tuple[list[float], list[float]]:
    """(sonar row, camera row) of sensing period ``period`` of an episode of ``seed``."""
    rng = episode_generator(seed)
    for _ in range(period // BLOCK):
        draw_block(spec, rng)
    block = draw_block(spec, rng)
    row = period % BLOCK
    return block.sonar[row], block.camera[row]


@dataclass(frozen=True)
class NoiseBlock:
    """The noise of :data:`BLOCK` sensing periods, scaled and ready to add.

    ``sonar[k][i]`` is added to sensor i's range at period k (``inf`` for a missed echo);
    ``wheel[k]`` is the [left, right] speed factor from period k to k + 1; ``camera[k]``
    is [g_x offset, g_h offset, missed (1.0) or not (0.0)]. Plain lists: the env reads
    one row per period, and a list row is several times cheaper to read than an array's.
    """

    sonar: list[list[float]]
    wheel: list[list[float]]
    camera: list[list[float]]


def draw_block(spec: NoiseSpec, rng: np.random.Generator, n: int = BLOCK) -> NoiseBlock:
    """Draw ``n`` periods of noise from ``rng`` in the fixed order of the module docstring.

    The order is: wheel normals (n, 2), sonar normals (n, 12), sonar uniforms (n, 12),
    camera normals (n, 2), camera uniforms (n,). All five are drawn whatever the spec's
    zeros, so the stream does not depend on which kinds are on.
    """
    wheel_n = rng.standard_normal((n, 2))
    sonar_n = rng.standard_normal((n, 12))
    sonar_u = rng.random((n, 12))
    cam_n = rng.standard_normal((n, 2))
    cam_u = rng.random(n)
    return scale_block(spec, wheel_n, sonar_n, sonar_u, cam_n, cam_u)


def scale_block(
    spec: NoiseSpec,
    wheel_n: np.ndarray,
    sonar_n: np.ndarray,
    sonar_u: np.ndarray,
    cam_n: np.ndarray,
    cam_u: np.ndarray,
) -> NoiseBlock:
    """Raw draws to a :class:`NoiseBlock` (the batched simulator scales the same way)."""
    factors = np.maximum(0.0, 1.0 + spec.wheel * wheel_n)
    sonar = np.where(sonar_u < spec.sonar_miss, np.inf, spec.sonar * sonar_n)
    cam = np.empty((len(cam_u), 3))
    cam[:, 0] = spec.camera_gx * cam_n[:, 0]
    cam[:, 1] = spec.camera_gh * cam_n[:, 1]
    cam[:, 2] = cam_u < spec.camera_miss
    return NoiseBlock(sonar.tolist(), factors.tolist(), cam.tolist())
