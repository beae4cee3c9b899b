"""The batched noise: each episode's noise drawn block by block, as the scalar env draws it.

:class:`NoiseStream` holds the noise of a set of episodes for :func:`navlearn.sim.batch.simulate`;
:func:`noise_stream` keeps the streams of recent seed sets, so that an evaluation that runs
the same starts with the same seeds again reads the noise instead of drawing it again.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from navlearn.sim.noise import BLOCK, NoiseSpec, episode_generator
from navlearn.sim.sensors import N_SONAR


class NoiseStream:
    """The noise of a set of episodes, block by block (:data:`BLOCK` periods each).

    Block b of episode i is drawn from the episode's own generator
    (:func:`navlearn.sim.noise.episode_generator`) when period b * BLOCK is first reached, in
    :func:`navlearn.sim.noise.draw_block`'s order, and scaled by
    :func:`navlearn.sim.noise.scale_block`'s formulas, for all the episodes that reach it at
    once. The first ``keep`` blocks are kept: an evaluation runs the same starts with
    the same seeds every time (docs/learning.md), so a later evaluation of another policy reads the
    noise its episodes meet instead of drawing it again (:func:`noise_stream` caches one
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
_NOISE_CACHE: dict[tuple[NoiseSpec, tuple[int, ...]], NoiseStream] = {}
_NOISE_KEEP_BYTES = 64 * 2**20
_BLOCK_BYTES = BLOCK * (2 + N_SONAR + 3) * 8  # one episode's block of noise


def noise_stream(spec: NoiseSpec, seeds: Sequence[int], max_steps: int) -> NoiseStream:
    """The noise stream of ``seeds`` under ``spec``: kept from an earlier simulation of
    the same seeds where there was one."""
    key = (spec, tuple(int(s) for s in seeds))
    stream = _NOISE_CACHE.pop(key, None)
    if stream is None:
        per_block = max(len(key[1]), 1) * _BLOCK_BYTES
        keep = min(-(-(max_steps + 1) // BLOCK), _NOISE_KEEP_BYTES // per_block)
        stream = NoiseStream(spec, key[1], keep)
        if keep == 0:  # too many episodes to keep any of their noise
            return stream
    _NOISE_CACHE[key] = stream
    kept = sum(len(v.seeds) * v.keep * _BLOCK_BYTES for v in _NOISE_CACHE.values())
    while kept > _NOISE_KEEP_BYTES:  # the oldest out first
        old = _NOISE_CACHE.pop(next(iter(_NOISE_CACHE)))
        kept -= len(old.seeds) * old.keep * _BLOCK_BYTES
    return stream
