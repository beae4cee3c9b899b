"""Recording: a Gymnasium wrapper that writes every decision to MCAP (docs/recording.md).

Like Minari's DataCollector and Gymnasium's RecordVideo, :class:`Recorder` sees each
``reset`` and ``step`` of whatever acts on the environment. One ``step`` of the wrapped
env is one decision (with :class:`navlearn.sim.wrappers.HoldAction` below it, one held
action). A learner's own fields, the action mode and whether a Q-update was applied,
reach the recorder through :meth:`Recorder.note`, so the environment knows nothing of
learning.

Durability: an episode's messages are buffered and written as one chunk when the episode
ends, then flushed to the operating system (and ``fsync``-ed when ``durable=True``), so
a killed process loses at most the episode in progress. With ``writer="process"`` the
episode is handed to a writer process at its end instead, which writes it even if the
training process is then killed (:mod:`navlearn.record.writer_process`). ``q_initial.npy`` and
``visits_initial.npy`` are attached at the start, so even a cut-off file can be replayed.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np

from navlearn import __version__
from navlearn.codes import Mode, Outcome
from navlearn.errors import RecordingError
from navlearn.record.decision_codec import (  # re-exported here
    DECISION_TOPICS,
    FLOAT_COLUMNS,
    INT_COLUMNS,
    decision_template,
)
from navlearn.record.episode_file import (  # the file side; its public names are re-exported here
    _STOP_SIGNALS,
    DECISION_FIELDS,
    LAYOUT,
    NS,
    READING_FIELDS,
    EpisodeEnd,
    EpisodeFile,
    decision_columns,
    episode_message,
    episode_rows,
    npy_bytes,
    scene_update,
    sha256_file,
)
from navlearn.record.writer_process import WriterProcess
from navlearn.validate import writable_path

__all__ = [
    "DECISION_FIELDS", "DECISION_TOPICS", "FLOAT_COLUMNS", "INT_COLUMNS", "LAYOUT", "NS",
    "READING_FIELDS", "WRITERS", "EpisodeEnd", "EpisodeFile", "Recorder", "decision_columns",
    "decision_template", "episode_message", "episode_rows", "npy_bytes", "scene_update",
    "sha256_file", "usable_cpus",
]  # fmt: skip

WRITERS = ("auto", "inline", "process")

# the run file of the run this process is making (``navlearn.run``: kind and TOML text),
# written into every recording it makes; set by :func:`recording_run`
RUN_RECORD: ContextVar[dict[str, str] | None] = ContextVar("RUN_RECORD", default=None)


@contextmanager
def recording_run(kind: str, toml: str) -> Iterator[None]:
    """Every recording made inside carries this run file (unless an outer run set one:
    a relearning inside ``adapt`` carries ``adapt``'s)."""
    if RUN_RECORD.get() is not None:
        yield
        return
    token = RUN_RECORD.set({"kind": kind, "toml": toml})
    try:
        yield
    finally:
        RUN_RECORD.reset(token)


def usable_cpus() -> int:
    """CPUs this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _strings(values: dict[str, Any]) -> dict[str, str]:
    return {k: v if isinstance(v, str) else json.dumps(v) for k, v in values.items()}


class Recorder(gym.Wrapper):
    """Records each decision of the wrapped environment to an MCAP file.

    The wrapped env's ``info`` must carry ``reading`` (a :class:`navlearn.sim.env.Reading`)
    and ``state``, as :class:`navlearn.sim.env.NavigationEnv` and its wrappers do.

    ``writer`` says where episodes are encoded, compressed and written:

    - ``"inline"``: in this process, at the end of each episode (:class:`EpisodeFile`).
    - ``"process"``: in a writer process beside this one
      (:mod:`navlearn.record.writer_process`); this process only packs each episode into two
      matrices and hands them over a pipe, so on a machine with a spare core recording
      costs a fraction of what it costs inline. An episode handed over is written even
      if this process is then killed (the writer drains the pipe, then stops; a file
      cut off that way reads as any other). Not with ``durable`` (an fsync per episode
      needs the episode on disk before the next starts).
    - ``"auto"``: ``"process"`` on a POSIX system where this process may use two CPUs
      or more and the recording is not durable, else ``"inline"``.

    ``message_indexes=False`` writes the compact layout: no MCAP message indexes, about
    half the bytes, but MCAP's indexed readers (``@mcap/core``, so Foxglove; the C++
    library's) refuse it; navlearn, the ``mcap`` Python library and rerun's importer read
    it (docs/recording.md). ``navlearn repack`` converts between the two.

    ``codec`` names how the decisions' records are encoded
    (:func:`navlearn.record.decision_codec.decision_codec`): ``"columns"``, column-wise for a
    whole episode, or ``"protobuf"``, the protobuf runtime's ``SerializeToString``, the
    reference; both write the same bytes (docs/design.md has what each costs).

    The file holds an exclusive ``flock`` for as long as it is being written (in either
    writer), so ``fcntl.flock(f, LOCK_SH)`` waits for a recording to be settled.
    """

    def __init__(
        self,
        env: gym.Env,
        path: str | Path,
        *,
        metadata: dict[str, Any],
        attachments: dict[str, np.ndarray] | None = None,
        force: bool = False,
        durable: bool = False,
        compression: str = "zstd",
        writer: str = "inline",
        message_indexes: bool = True,
        codec: str = "columns",
    ) -> None:
        super().__init__(env)
        if writer not in WRITERS:
            raise ValueError(f"writer must be one of {', '.join(WRITERS)}, not {writer!r}")
        if writer == "auto":
            spare = os.name == "posix" and usable_cpus() >= 2
            writer = "process" if spare and not durable else "inline"
        if writer == "process" and durable:
            raise ValueError("a durable recording is written inline (writer='inline')")
        if writer == "process" and os.name != "posix":
            raise ValueError("a writer process needs a POSIX system (writer='inline')")
        self.path = Path(path)
        writable_path(self.path)  # never onto a device, a FIFO or a socket
        if self.path.exists() and not force:
            raise FileExistsError(f"{self.path} exists (use --force to overwrite)")
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.durable = durable
        self.writer = writer
        self._run = RUN_RECORD.get()
        meta = _strings(metadata)
        meta.setdefault("version", __version__)
        meta["layout"] = LAYOUT
        world = cast(Any, self.env.unwrapped).world  # a NavigationEnv at the bottom
        init = {
            "metadata": meta,
            "attachments": {k: npy_bytes(v) for k, v in (attachments or {}).items()},
            "scene": scene_update(world).SerializeToString(),
            "world": world.name,
            "compression": compression,
            "durable": durable,
            "message_indexes": message_indexes,
            "codec": codec,
        }
        # opened without truncating, locked, then emptied: a second run aimed at a file
        # being written is refused before it can cut the first one's episodes away
        fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o666)
        file = os.fdopen(fd, "wb")  # noqa: SIM115 - closed by the EpisodeFile
        if hasattr(os, "fork"):  # POSIX: held while the file is being written
            # lazily: fcntl is POSIX-only
            import fcntl

            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                file.close()
                raise RecordingError(
                    f"{self.path}: another process is writing this recording; "
                    "wait for it or write somewhere else"
                ) from None
        os.ftruncate(fd, 0)
        if writer == "process":
            self._sink: Any = WriterProcess(file, init)
        else:
            self._sink = EpisodeFile(file, **init)
        self._dt = cast(Any, self.env.unwrapped).dt
        self._world_time = 0  # ns, start of the current episode on the file's clock
        self._clock_ns = 0  # ns, last log time written
        self._episode_index = -1
        self._episode_seed = 0
        self._readings: list = []  # the episode's readings, one more than decisions
        self._decisions: list[tuple] = []  # (action, mode, learned, ticks, reward)
        self._mode = int(Mode.GREEDY)  # a plain int, as the learner notes it
        self._learned = False
        self.episodes_written = 0
        self.decisions_written = 0
        self.last_step: tuple[float, int, bool] = (0.0, 0, False)  # reward, s', terminated
        self.finished = False

    @property
    def writer_pid(self) -> int | None:
        """The writer process's pid (``writer="process"``), else None."""
        return getattr(self._sink, "pid", None)

    # -- the learner's side channel ------------------------------------------------------
    def note(self, mode: int, learned: bool) -> None:
        """Set the action mode (a ``codes.Mode``) and the learned flag of the next step."""
        self._mode = mode
        self._learned = learned

    @property
    def episode_decisions(self) -> int:
        """Decisions of the episode in progress (not yet written)."""
        return len(self._decisions)

    # -- Gymnasium -----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        # an episode abandoned by a reset is not recorded
        self._readings = [info["reading"]]
        self._decisions = []
        self._episode_index += 1
        self._episode_seed = int(seed or 0)
        self._world_time = self._clock_ns + (NS // 5 if self._clock_ns else 0)
        return obs, info

    def step(self, action: Any):
        # the hot path only keeps references; the messages are encoded at the episode's end
        out = self.env.step(action)  # obs, reward, terminated, truncated, info
        info = out[4]
        self._readings.append(info["reading"])
        self._decisions.append((action, self._mode, self._learned, info.get("ticks", 1), out[1]))
        if out[2] or out[3]:
            # what the learner needs of the last decision should the writing be interrupted
            self.last_step = (float(out[1]), info["state"], bool(out[2]))
            self._end_episode(info["outcome"], out[2], out[3])
        return out

    def _end_episode(self, outcome: Outcome, terminated: bool, truncated: bool) -> None:
        # a second Ctrl-C (runs.graceful_stop) waits until the episode is written and
        # counted: it must neither cut a chunk nor roll back an episode the file holds
        masked = hasattr(signal, "pthread_sigmask")
        if masked:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, _STOP_SIGNALS)
        try:
            self._write_episode(outcome, terminated, truncated)
        finally:
            if masked:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)

    def _write_episode(self, outcome: Outcome, terminated: bool, truncated: bool) -> None:
        r, d = episode_rows(self._readings, self._decisions)
        self._decisions = []
        self._write(r, d, outcome, terminated, truncated)

    def _write(
        self, r: np.ndarray, d: np.ndarray, outcome: Outcome, terminated: bool, truncated: bool
    ) -> None:
        last_t = float(r[-1, 0])  # seconds from the episode's start to its end
        end = EpisodeEnd(
            index=self._episode_index,
            seed=self._episode_seed,
            outcome=int(outcome),
            terminated=bool(terminated),
            truncated=bool(truncated),
            world_time=self._world_time,
            ticks=int(round(last_t / self._dt)),
        )
        self._sink.episode(r, d, end)
        # from here the episode is part of the file: an interrupt must not undo it in Q
        self.episodes_written += 1
        self.decisions_written += len(d)
        # the file's clock: the episode's last log time (its reward's, decision_columns' t1)
        self._clock_ns = self._world_time + round(last_t * NS)
        self._flush()

    def write_episode(self, seed: int, r: np.ndarray, d: np.ndarray, outcome: Outcome) -> None:
        """Record a whole episode that was simulated without this env (``navlearn.sim.batch``).

        ``r`` and ``d`` are :func:`episode_rows`' matrices of its readings and decisions;
        the records are those that ``reset(seed=seed)`` and a ``step`` per decision write.
        """
        self._episode_index += 1
        self._episode_seed = int(seed or 0)
        self._world_time = self._clock_ns + (NS // 5 if self._clock_ns else 0)
        self._readings, self._decisions = [], []
        terminated = outcome in (Outcome.REACHED, Outcome.COLLIDED, Outcome.OUT_OF_FIELD)
        truncated = outcome == Outcome.TIMEOUT
        self.last_step = (float(d[-1, 4]), int(r[-1, 3]), terminated)
        self._write(r, d, outcome, terminated, truncated)

    def _flush(self) -> None:
        self._sink.flush()

    def finish(
        self, attachments: dict[str, np.ndarray] | None = None, result: dict[str, Any] | None = None
    ) -> None:
        """Write the final attachments and the result metadata, and close the file."""
        if self.finished:
            return
        self.finished = True
        self._sink.finish(
            {k: npy_bytes(v) for k, v in (attachments or {}).items()},
            _strings(result) if result else None,
            self._clock_ns,
            self._run,
        )

    def close(self) -> None:
        if not self.finished:
            self.finish()
        super().close()
