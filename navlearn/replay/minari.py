"""Recordings as a Minari dataset: the offline-RL standard that d3rlpy and others load.

:func:`export_minari` writes the decisions of one or more recordings of one world as a
Minari dataset (``minari.load_dataset(dataset_id)`` opens it from the folder of
``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``), in Minari's ``arrow`` storage: a
folder per episode, one Arrow IPC file each, and the metadata files. Minari's own writer
(``create_dataset_from_buffers``) sums the size of the whole dataset after every episode
and writes each one through ``pyarrow.dataset``: 53 s for 1,000 short episodes here, and
quadratic. This module writes the same files from whole batches of episodes (the fast
column reader of :mod:`navlearn.replay.tables`), the spaces serialised by Minari's own
``serialize_space``; the tests read them back with Minari's reader.

One step is one decision, as the learner saw it (an action held until the state changes,
:class:`navlearn.sim.wrappers.HoldAction`, when the run held actions):

- observations: the discrete state, ``Discrete(n)`` of the recording's quantiser (the
  spec is in the metadata), or with ``raw=True`` the env's raw observation, a ``Dict`` of
  ``sonar`` (12,) and ``camera`` (4,: visible, g_x, g_h, side) as sensed; an episode has
  steps + 1 of them, the last being the reading at the end pose (the end reading is not
  on the sensor topics: it is sensed again from the end pose and the noise of the last
  period, which the episode's seed gives, as ``rebuild --offline`` does);
- actions ``Discrete(9)``, rewards, terminations, truncations;
- infos per step (and at the reset): ``mode`` (POLICY, GREEDY, EXPLORE; "" at the reset),
  ``learned`` (a Q-update was applied), ``outcome`` (the episode's at its last step, ""
  before);
- episode metadata (``dataset.storage.get_episode_metadata``): seed, world, phase, noise,
  the recording and the episode's index in it, outcome, ticks, duration;
- dataset metadata: ``navlearn`` (version, observation, quantiser spec, world, noise,
  the sources with their SHA-256), and an env spec, so that ``recover_environment()``
  builds ``navlearn/Navigation-v0`` with the recorded world, noise, sensing period and
  hold.

Recordings of different worlds, noise, quantisers or hold are refused: one dataset is
one environment. Every input is checked before anything is written; the dataset is
written into a hidden folder beside its place and renamed into it at the end.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import time
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

import navlearn
from navlearn import __version__
from navlearn.codes import N_ACTIONS
from navlearn.errors import RecordingError
from navlearn.record import messages as m
from navlearn.record.episode_file import sha256_file
from navlearn.replay.indexed import ColumnBatch
from navlearn.replay.reader import Recording, open_recording
from navlearn.replay.tables import MODE_NAMES, column_batches
from navlearn.sim.noise import episode_noise
from navlearn.sim.sensors import N_SONAR, SONAR_MAX_RANGE, SensorGeometry, sense
from navlearn.sim.world import World, load_world, world_from_dict
from navlearn.state.quantizer import default_spec

ENV_ENTRY_POINT = "navlearn.sim.env:NavigationEnv"
HOLD_ENTRY_POINT = "navlearn.sim.wrappers:HoldAction"
EPISODE_FILE = "part-0.arrow"  # the name Minari's arrow storage gives an episode's file
METADATA_FILE = "metadata.json"  # Minari's, of the dataset and of each episode


@dataclass
class MinariSource:
    """What was written of one recording."""

    file: str
    path: str
    sha256: str
    phase: str
    episodes: int = 0
    decisions: int = 0
    truncated: bool = False


@dataclass
class MinariExport:
    """What :func:`export_minari` wrote."""

    dataset_id: str
    path: str
    observation: str
    world: str
    sources: list[MinariSource] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def episodes(self) -> int:
        return sum(s.episodes for s in self.sources)

    @property
    def decisions(self) -> int:
        return sum(s.decisions for s in self.sources)


def datasets_root() -> Path:
    """Where Minari keeps its datasets: ``MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path.home() / ".minari" / "datasets"


def _check_id(dataset_id: str) -> None:
    # lazy: minari is the optional extra this command needs
    from minari.dataset.minari_dataset import parse_dataset_id  # type: ignore[import-untyped]

    try:
        parse_dataset_id(dataset_id)
    except ValueError:
        raise RecordingError(
            f"dataset id {dataset_id!r}: expected (NAMESPACE/)NAME-vVERSION, e.g. navlearn/E1-train-v0"
        ) from None
    if any(p in ("", ".", "..") for p in dataset_id.split("/")):
        raise RecordingError(f"dataset id {dataset_id!r}: empty, '.' or '..' parts")


def _environment(rec: Recording) -> dict[str, Any]:
    """The env a recording's decisions came from, as the env spec's settings."""
    wd = rec.world_data()
    if not wd:
        raise RecordingError(f"{rec.path}: no world_data in its metadata: no environment to name")
    world = world_from_dict(wd, str(rec.path))
    try:
        bundled: World | None = load_world(world.name)
    except Exception:  # noqa: BLE001 - any failure means: not a bundled world
        bundled = None
    if bundled is None or bundled.with_noise(world.noise).to_dict() != world.to_dict():
        raise RecordingError(
            f"{rec.path}: its world {world.name!r} is not one of navlearn's bundled worlds "
            "as recorded, so recover_environment could not build it"
        )
    if rec.spec().to_dict() != default_spec().to_dict():
        raise RecordingError(
            f"{rec.path}: its quantiser is not the default one, which the env would use"
        )
    config = rec.metadata.get("config") or {}
    hold = bool(config.get("hold", True))
    return {
        "world": world.name,
        "noise": world.noise.to_dict(),
        "dt": float(config.get("dt", 0.2)),
        "hold": hold,
        "max_hold": float(config.get("max_hold", 3.0)) if hold else None,
        "world_data": world.to_dict(),
        "geom": SensorGeometry.of(world),
        "noise_spec": world.noise,
    }


def _env_spec(env: dict[str, Any], observation: str) -> Any:
    from gymnasium.envs.registration import EnvSpec, WrapperSpec  # lazy: heavy import

    wrappers: tuple[WrapperSpec, ...] = ()
    if env["hold"]:
        wrappers = (WrapperSpec("HoldAction", HOLD_ENTRY_POINT, {"max_hold": env["max_hold"]}),)
    return EnvSpec(
        id=navlearn.ENV_ID,
        entry_point=ENV_ENTRY_POINT,
        kwargs={
            "world": env["world"],
            "observation": observation,
            "noise": env["noise"],
            "dt": env["dt"],
        },
        additional_wrappers=wrappers,
    )


def _spaces(n_states: int, raw: bool) -> tuple[Any, Any]:
    from gymnasium import spaces  # lazy: heavy import

    action = spaces.Discrete(N_ACTIONS)
    if not raw:
        return spaces.Discrete(n_states), action
    obs = spaces.Dict(
        {
            "sonar": spaces.Box(0.0, SONAR_MAX_RANGE, (N_SONAR,), np.float32),
            "camera": spaces.Box(
                np.array([0, -1, 0, -1], np.float32),
                np.array([1, 1, 1, 1], np.float32),
                dtype=np.float32,
            ),
        }
    )
    return obs, action


def export_minari(
    recordings: Sequence[str | Path],
    dataset_id: str,
    *,
    raw: bool = False,
    force: bool = False,
    description: str | None = None,
) -> MinariExport:
    """Write ``recordings`` (of one world) as the Minari dataset ``dataset_id`` in
    :func:`datasets_root`; ``raw`` stores the sensed readings instead of the states."""
    t0 = time.perf_counter()
    if not recordings:
        raise RecordingError("dataset: no recording given")
    _check_id(dataset_id)
    recs = [open_recording(p) for p in recordings]
    envs = [_environment(r) for r in recs]
    keys = ("world", "noise", "dt", "hold", "max_hold")
    for r, e in zip(recs[1:], envs[1:], strict=True):
        for k in keys:
            if e[k] != envs[0][k]:
                raise RecordingError(
                    f"{r.path}: its {k} ({e[k]}) is not {recs[0].path.name}'s ({envs[0][k]}): "
                    "one dataset is one environment; export them apart"
                )
    root = datasets_root()
    final = root / dataset_id
    if final.exists() and not force:
        raise FileExistsError(f"{final} exists (use --force to overwrite)")
    for r in recs:
        if final.resolve() in r.path.resolve().parents:
            raise RecordingError(f"{r.path}: is inside the dataset's folder {final}")
    env = envs[0]
    observation = "raw" if raw else "state"
    result = MinariExport(dataset_id, str(final), observation, env["world"])
    tmp = final.with_name(f".{final.name}.export-{os.getpid()}")
    made = [d for d in [final.parent, *final.parent.parents] if not d.exists()]
    final.parent.mkdir(parents=True, exist_ok=True)
    done = False
    try:
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        _write(tmp / "data", recs, env, raw, result, description)
        if final.exists():
            shutil.rmtree(final)
        tmp.rename(final)
        done = True
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
        if not done:  # nothing written: the folders this export made go too
            for d in made:
                with contextlib.suppress(OSError):
                    d.rmdir()
    result.seconds = time.perf_counter() - t0
    return result


def _write(
    data: Path,
    recs: list[Recording],
    env: dict[str, Any],
    raw: bool,
    result: MinariExport,
    description: str | None,
) -> None:
    """The dataset's files under ``data``: the episodes, then the metadata file (the keys
    ``MinariStorage.new`` and ``create_dataset_from_buffers`` write, the spaces
    serialised by Minari's own ``serialize_space``)."""
    # lazy: minari is the optional extra this command needs
    import minari  # type: ignore[import-untyped]
    from minari.serialization import serialize_space  # type: ignore[import-untyped]

    n_states = recs[0].spec().n_states
    obs_space, act_space = _spaces(n_states, raw)
    spec = _env_spec(env, result.observation)
    data.mkdir()
    episode_id = 0
    steps = 0
    pending: list[Future[tuple[int, int]]] = []
    # one thread writes a batch's files while the next batch is decoded: the file
    # system's calls and pyarrow's writers let go of the GIL, so the two overlap
    with ThreadPoolExecutor(max_workers=1) as pool:
        for rec in recs:
            src = MinariSource(rec.path.name, str(rec.path), sha256_file(rec.path), rec.phase)
            result.sources.append(src)
            for c in column_batches(rec):
                k = len(c.index)
                pending.append(pool.submit(_write_batch, data, c, episode_id, rec, env, raw))
                if len(pending) > 2:  # at most two batches in memory beside the one decoded
                    pending[-3].result()
                episode_id += k
                src.episodes += k
                src.decisions += c.decisions
                steps += c.decisions
            src.truncated = rec.truncated
        size = sum(f.result()[1] for f in pending)
    if episode_id == 0:
        raise RecordingError(
            f"{', '.join(r.path.name for r in recs)}: no complete episode to make a dataset of"
        )
    phases = sorted({r.phase for r in recs})
    metadata = {
        "total_episodes": episode_id,
        "total_steps": steps,
        "data_format": "arrow",
        "jpeg_encoding": True,
        "observation_space": serialize_space(obs_space),
        "action_space": serialize_space(act_space),
        "env_spec": spec.to_json(),
        "dataset_id": result.dataset_id,
        "minari_version": minari.__version__,
        "algorithm_name": f"navlearn tabular Q-learning ({', '.join(phases)})",
        "description": description
        or (
            f"navlearn recordings of {env['world']} ({', '.join(phases)}): "
            f"{episode_id} episodes, {steps} decisions"
        ),
        "requirements": [f"navlearn=={__version__}"],
        "navlearn": {
            "version": __version__,
            "observation": result.observation,
            "quantizer": recs[0].spec().to_dict(),
            "world": env["world_data"],
            "noise": env["noise"],
            "dt": env["dt"],
            "hold": env["hold"],
            "max_hold": env["max_hold"],
            "sources": [
                {**s.__dict__, "metadata": r.metadata, "result": r.result}
                for s, r in zip(result.sources, recs, strict=True)
            ],
        },
    }
    text = json.dumps(metadata, default=str)
    metadata["dataset_size"] = round((size + len(text) + 30) / 1e6, 1)  # MB, as Minari's
    (data / METADATA_FILE).write_text(json.dumps(metadata, default=str))


def _end_readings(c: ColumnBatch, env: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The reading at each episode's end pose, as sensed (the last period's noise)."""
    noise = env["noise_spec"]
    k = len(c.index)
    sonar = np.zeros((k, N_SONAR), np.float32)
    camera = np.zeros((k, 4), np.float32)
    for i in range(k):
        rows = (
            episode_noise(noise, int(c.seed[i]), int(c.ticks[i])) if noise.enabled else (None, None)
        )
        ranges, vis, g_x, g_h, side = sense(env["geom"], *c.end_pose[i].tolist(), *rows)
        sonar[i] = ranges
        camera[i] = (float(vis), g_x, g_h, float(side))
    return sonar, camera


def _write_batch(
    data: Path, c: ColumnBatch, first_id: int, rec: Recording, env: dict[str, Any], raw: bool
) -> tuple[int, int]:
    """The episodes of one batch, each as Minari's arrow storage holds one; their count
    and the bytes written."""
    import pyarrow as pa  # lazy: heavy import

    k = len(c.index)
    if k == 0:
        return 0, 0
    if int(c.steps.min()) < 1:
        raise RecordingError(f"{rec.path}: an episode without a decision")
    n = c.decisions
    length = c.steps + 1  # rows of an episode: its observations
    start = np.cumsum(length) - length
    last = start + c.steps  # the row of each episode's final observation
    pos = np.arange(n) + c.episode_row  # the row of each decision
    rows = n + k

    def ext(values: np.ndarray, final: Any, dtype: Any) -> np.ndarray:
        out = np.zeros((rows, *values.shape[1:]), dtype)
        out[pos] = values
        out[last] = final
        return out

    end_state = c.next_state[np.cumsum(c.steps) - 1]
    if raw:
        end_sonar, end_camera = _end_readings(c, env)
        sonar = ext(c.sonar.astype(np.float32), end_sonar, np.float32)
        camera = ext(c.camera.astype(np.float32), end_camera, np.float32)
        observations: Any = pa.StructArray.from_arrays(
            [
                pa.FixedSizeListArray.from_arrays(camera.reshape(-1), 4),
                pa.FixedSizeListArray.from_arrays(sonar.reshape(-1), N_SONAR),
            ],
            names=["camera", "sonar"],
        )
    else:
        observations = pa.array(ext(c.state, end_state, np.int64))
    term = np.zeros(rows, bool)
    trunc = np.zeros(rows, bool)
    term[last - 1] = c.terminated
    trunc[last - 1] = c.truncated
    modes = np.array(["", *MODE_NAMES[1:]], dtype=object)
    mode = np.full(rows, "", dtype=object)
    mode[pos + 1] = modes[np.clip(c.mode, 0, len(modes) - 1)]
    learned = np.zeros(rows, bool)
    learned[pos + 1] = c.learned
    outcome = np.full(rows, "", dtype=object)
    names = np.array(m.OUTCOMES, dtype=object)
    outcome[last] = names[np.clip(c.outcome, 0, len(names) - 1)]
    infos = pa.StructArray.from_arrays(
        [pa.array(mode, pa.string()), pa.array(learned), pa.array(outcome, pa.string())],
        names=["mode", "learned", "outcome"],
    )
    batch = pa.RecordBatch.from_arrays(
        [
            observations,
            pa.array(ext(c.action, 0, np.int64)),
            pa.array(ext(c.reward, 0.0, np.float64)),
            pa.array(term),
            pa.array(trunc),
            infos,
        ],
        names=["observations", "actions", "rewards", "terminations", "truncations", "infos"],
    )
    sink_schema = batch.schema
    doc = {"world": env["world"], "phase": rec.phase, "noise": env["noise"]}
    outcome_names = names[np.clip(c.outcome, 0, len(names) - 1)].tolist()
    cols = zip(
        c.steps.tolist(),
        c.seed.tolist(),
        c.index.tolist(),
        c.ticks.tolist(),
        c.duration.tolist(),
        outcome_names,
        start.tolist(),
        length.tolist(),
        strict=True,
    )
    base = os.fspath(data)
    nbytes = 0
    for i, (n_i, seed, index, ticks, duration, outcome_i, a, rows_i) in enumerate(cols):
        eid = first_id + i
        folder = f"{base}/{eid}"
        os.mkdir(folder)
        sink = pa.BufferOutputStream()
        with pa.ipc.new_file(sink, sink_schema) as w:
            w.write_batch(batch.slice(a, rows_i))
        buf = sink.getvalue()
        with open(f"{folder}/{EPISODE_FILE}", "wb") as out:
            out.write(buf)
        text = json.dumps(
            {
                "id": eid,
                "total_steps": n_i,
                "seed": seed,
                "recording": rec.path.name,
                "index": index,
                **doc,
                "outcome": outcome_i,
                "ticks": ticks,
                "duration": duration,
            }
        )
        with open(f"{folder}/{METADATA_FILE}", "w") as doc_file:
            doc_file.write(text)
        # as Minari's get_size counts: every file and every folder's own entry
        nbytes += buf.size + len(text) + os.stat(folder).st_size
    return k, nbytes
