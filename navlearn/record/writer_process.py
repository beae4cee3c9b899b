"""A recording's writer process: ``Recorder(writer="process")``.

The training process keeps each episode's readings as it goes (a reference a step) and,
at the episode's end, packs them into two float64 matrices
(:func:`navlearn.record.recorder.episode_rows`) and writes them to a pipe: one ``write`` of a
few kilobytes. A child process (``python -m navlearn.record.writer_process FD``) reads the
pipe and runs the :class:`navlearn.record.recorder.EpisodeFile` that the inline writer runs,
so the file is the same byte for byte; encoding, compression and the writes happen on
another core, and their memory traffic stays out of the simulation's caches.

Frames on the pipe: one byte of kind, eight of length (little-endian), then the
payload. EPISODE: the ``EpisodeEnd`` fields and the two matrices' shapes packed with
``struct``, then the matrices' bytes (a pickle cost twice as much, cold, at each
episode's end). OPEN (the EpisodeFile's arguments) and FINISH (final attachments and
result): a pickle, written by this package's own parent process (no untrusted input).

The child does not wait for data inside ``read``: on this kind of virtual machine a
``write`` to a pipe whose reader sleeps in ``read`` pays for waking it, 20-70 us (an
inter-processor interrupt), against 3-5 us when nobody waits. So the child reads
without blocking and, when the pipe is empty, sleeps 1 ms, doubling up to 16 ms while
it stays empty.

Interruption: the parent opens the file (so a bad path fails there, at once) and passes
the descriptor; the child runs in its own session and ignores SIGINT and SIGTERM, so a
Ctrl-C or a ``kill`` of the run's process group reaches only the parent, which finishes
the file through the child as the inline writer would. If the parent dies without
finishing (SIGKILL, a crash), the child reads to the end of the pipe, writes every
episode it was handed, flushes and exits: the file is cut off after the last whole
episode, as an inline recording killed between episodes is. A frame is written with
SIGINT and SIGTERM blocked, so a signal never leaves half a frame in the pipe.
"""

from __future__ import annotations

import os
import pickle
import select
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from navlearn.errors import RecordingError
from navlearn.record.episode_file import DECISION_FIELDS, READING_FIELDS, EpisodeEnd, EpisodeFile

OPEN, EPISODE, FINISH = 1, 2, 3
_FRAME = struct.Struct("<BQ")
# EPISODE: index, seed, outcome, terminated, truncated, world_time, ticks, decisions
_EPISODE = struct.Struct("<qQbBBqqq")
_SLEEP = (0.001, 0.016)  # the child's sleep on an empty pipe: first, longest
_PIPE_BYTES = 1 << 20  # the pipe's capacity (Linux: F_SETPIPE_SZ), about 100 episodes
_SIGNALS = {signal.SIGINT, signal.SIGTERM}
# A writer that takes nothing from a full pipe for this long is stuck (stopped, or
# blocked on a dead disk): it is killed and the file left as it is, cut after the last
# episode it wrote (readable like any cut-off recording). With a stop signal pending
# the wait is shorter, so a second Ctrl-C never waits on a stuck writer. Finishing
# (final tables, fsync) may take longer. NAVLEARN_WRITER_TIMEOUT overrides the first.
STUCK_AFTER = float(os.environ.get("NAVLEARN_WRITER_TIMEOUT", "10"))  # seconds
STUCK_AFTER_SIGNAL = min(2.0, STUCK_AFTER)  # seconds
FINISH_WITHIN = 3 * STUCK_AFTER  # seconds


class WriterProcess:
    """The parent's end: the same methods as :class:`navlearn.record.recorder.EpisodeFile`."""

    def __init__(self, file: BinaryIO, init: dict[str, Any]) -> None:
        self.path = getattr(file, "name", "?")
        fd = file.fileno()
        package_root = str(Path(__file__).resolve().parents[2])
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [package_root, env.get("PYTHONPATH")]))
        env.setdefault("OPENBLAS_NUM_THREADS", "1")  # the encoder's products are tiny
        # the child's stderr goes to a file, not a pipe: a child that wrote more than a
        # pipe holds while the parent is blocked writing to it would wait for ever
        self._err = tempfile.TemporaryFile()
        self._err_text = ""  # its text, once read
        self._proc = subprocess.Popen(
            [sys.executable, "-m", "navlearn.record.writer_process", str(fd)],
            stdin=subprocess.PIPE,
            stdout=subprocess.DEVNULL,
            stderr=self._err,
            pass_fds=(fd,),
            start_new_session=True,
            env=env,
        )
        # the child holds the file (and its lock) from here; the parent's copy goes
        file.close()
        assert self._proc.stdin is not None
        self._pipe = self._proc.stdin
        self._fd = self._pipe.fileno()
        os.set_blocking(self._fd, False)  # a full pipe is waited on with a time limit
        try:  # lazily: fcntl is POSIX-only, and so is F_SETPIPE_SZ (Linux)
            import fcntl

            fcntl.fcntl(self._fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)
        except (ImportError, AttributeError, OSError):
            pass  # not Linux, or the system's limit is lower: the default pipe works
        self._send(OPEN, init)

    @property
    def pid(self) -> int:
        return self._proc.pid

    def episode(self, r: np.ndarray, d: np.ndarray, end: Any) -> None:
        head = _EPISODE.pack(  # by name: EpisodeEnd may gain or reorder fields
            end.index, end.seed, end.outcome, end.terminated, end.truncated, end.world_time,
            end.ticks, len(d),
        )  # fmt: skip
        self._write(EPISODE, b"".join((head, r.tobytes(), d.tobytes())))

    def flush(self) -> None:
        """Nothing to do here: the child flushes after every episode."""

    def finish(
        self,
        attachments: dict[str, bytes],
        result: dict[str, str] | None,
        log_time: int,
        run: dict[str, str] | None = None,
    ) -> None:
        payload = {"attachments": attachments, "result": result, "log_time": log_time, "run": run}
        self._send(FINISH, payload)
        self._pipe.close()
        try:
            rc = self._proc.wait(timeout=FINISH_WITHIN)
        except subprocess.TimeoutExpired:
            self._stop_stuck(f"did not finish the file within {FINISH_WITHIN:g} s")
        if rc != 0:
            raise RecordingError(self._failure())
        self._err.close()

    def _stop_stuck(self, why: str) -> None:
        """Kill a writer that stopped answering; the file stays as it wrote it."""
        self._proc.kill()
        self._proc.wait()
        raise RecordingError(
            f"{self.path}: the recording's writer process {why}; stopped it (the file "
            "holds the episodes it wrote, cut off after the last)"
        )

    def _failure(self) -> str:
        """The child's last stderr line, or how it ended (read once: the file is closed)."""
        if not self._err.closed:
            self._err.seek(0)
            self._err_text = self._err.read().decode(errors="replace")
            self._err.close()
        lines = self._err_text.strip().splitlines()
        rc = self._proc.returncode
        if lines:
            why = lines[-1]
        elif rc is not None and rc < 0:
            why = f"killed by {signal.Signals(-rc).name}"
        else:
            why = f"exit code {rc}"
        return f"{self.path}: the recording's writer process failed: {why}"

    def _send(self, kind: int, obj: Any) -> None:
        self._write(kind, pickle.dumps(obj, protocol=5))

    def _write(self, kind: int, data: bytes) -> None:
        view = memoryview(_FRAME.pack(kind, len(data)) + data)
        blocked = hasattr(signal, "pthread_sigmask")
        if blocked:
            old = signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
        try:
            since = time.monotonic()  # the last progress
            while view:
                try:
                    view = view[os.write(self._fd, view) :]
                    since = time.monotonic()
                except BlockingIOError:
                    waited = time.monotonic() - since
                    pending = blocked and bool(signal.sigpending() & _SIGNALS)
                    if waited > (STUCK_AFTER_SIGNAL if pending else STUCK_AFTER):
                        self._stop_stuck(f"took nothing from its pipe for {waited:.0f} s")
                    select.select([], [self._fd], [], 0.25)
        except BrokenPipeError:
            self._proc.wait()
            raise RecordingError(self._failure()) from None
        finally:
            if blocked:
                signal.pthread_sigmask(signal.SIG_SETMASK, old)


class PolledPipe:
    """The read end of a pipe, read without blocking (see the module's docstring)."""

    def __init__(self, fd: int) -> None:
        os.set_blocking(fd, False)
        self._fd = fd
        self._buf = bytearray()
        self._at = 0  # where the unread bytes of _buf start
        self._eof = False

    def read(self, n: int) -> bytes:
        """``n`` bytes, or fewer at the end of the pipe."""
        sleep = _SLEEP[0]
        while len(self._buf) - self._at < n and not self._eof:
            try:
                data = os.read(self._fd, 1 << 20)
            except BlockingIOError:
                time.sleep(sleep)
                sleep = min(2 * sleep, _SLEEP[1])
                continue
            if not data:
                self._eof = True
            if self._at > (1 << 20):  # drop what was read
                del self._buf[: self._at]
                self._at = 0
            self._buf += data
            sleep = _SLEEP[0]
        out = bytes(self._buf[self._at : self._at + n])
        self._at += len(out)
        return out


def serve(fd: int, pipe: Any) -> None:
    """The child's loop: frames from ``pipe`` (``read(n)``) into the file open on ``fd``."""
    out = None
    with os.fdopen(fd, "wb") as file:
        while True:
            head = pipe.read(_FRAME.size)
            if len(head) < _FRAME.size:
                break  # the parent went away between frames
            kind, size = _FRAME.unpack(head)
            payload = pipe.read(size)
            if len(payload) < size:
                break  # ... or in the middle of one (it cannot, with signals blocked)
            if kind == OPEN:
                out = EpisodeFile(file, **pickle.loads(payload))
            elif out is None:
                raise RecordingError("the writer's pipe does not start with OPEN")
            elif kind == EPISODE:
                index, seed, outcome, term, trunc, world_time, ticks, n = _EPISODE.unpack_from(
                    payload
                )
                values = np.frombuffer(payload, np.float64, offset=_EPISODE.size)
                split = READING_FIELDS * (n + 1)
                r = values[:split].reshape(n + 1, READING_FIELDS)
                d = values[split:].reshape(n, DECISION_FIELDS)
                end = EpisodeEnd(
                    index=index, seed=seed, outcome=outcome, terminated=bool(term),
                    truncated=bool(trunc), world_time=world_time, ticks=ticks,
                )  # fmt: skip
                out.episode(r, d, end)
                out.flush()
            elif kind == FINISH:
                out.finish(**pickle.loads(payload))
                return
        if out is not None:
            out.flush()  # cut off after the last whole episode, like a killed inline run


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    for s in _SIGNALS:  # the parent decides when the file ends
        signal.signal(s, signal.SIG_IGN)
    try:
        serve(int(args[0]), PolledPipe(sys.stdin.fileno()))
    except Exception as e:  # one line for the parent to report
        print(f"{type(e).__name__}: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    rc = main()
    sys.stderr.flush()
    os._exit(rc)  # the file is closed and synced: skip the interpreter's teardown
