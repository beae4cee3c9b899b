"""Reading recordings: episodes as NumPy columns, metadata, attachments (SPEC 5).

:func:`open_recording` checks that a file is a navlearn recording and reads its
metadata; :meth:`Recording.episodes` is a generator over its complete episodes, each
with its per-decision columns as arrays. Reading streams the file chunk by chunk, so a
recording of any size is read in bounded memory, and a file cut off at any byte (a
crash, a full disk) yields every episode that ended before the cut, with
``Recording.truncated`` set.

Speed: an episode's decision columns travel in its ``/episode`` message, which sits
alone in its own chunk (``recording.LAYOUT``), so listing episodes or rebuilding a
Q-table decompresses one small chunk per episode and skips the sensor data. With
``sensors=True`` the decision chunks are decoded too (sonar, pose, camera).
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import RecordingError
from navlearn.record import messages as m

MAGIC = b"\x89MCAP0\r\n"
# MCAP opcodes (mcap spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_ATTACHMENT, OP_METADATA, OP_DATA_END = 0x06, 0x07, 0x09, 0x0C, 0x0F
# the Header's library as navlearn's writer sets it: only such a file is trusted to keep
# LAYOUT (a file rewritten by another MCAP writer says that writer's name)
LIBRARY_PREFIX = "navlearn "
_U16, _U32, _U64 = struct.Struct("<H"), struct.Struct("<I"), struct.Struct("<Q")
_REC = struct.Struct("<BQ")  # opcode, length
_MSG = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed size, uncompressed crc


@dataclass
class Episode:
    """One recorded trial: its summary and its decisions as columns."""

    index: int
    world: str
    seed: int
    outcome: str  # REACHED, COLLIDED, TIMEOUT or OUT_OF_FIELD
    steps: int  # decisions
    ticks: int  # sensing periods
    duration: float  # seconds
    start_pose: tuple[float, float, float]
    end_pose: tuple[float, float, float]
    states: np.ndarray  # (steps,) int64, the state each decision was taken in
    actions: np.ndarray  # (steps,) int64
    modes: np.ndarray  # (steps,) int64, messages.MODE_*
    learned: np.ndarray  # (steps,) bool
    rewards: np.ndarray  # (steps,) float64
    next_states: np.ndarray  # (steps,) int64
    terminated: bool
    truncated: bool
    end_time_ns: int = 0
    # with sensors=True: per-decision sensor columns at the start of each decision
    t: np.ndarray | None = None  # (steps,) seconds on the file's clock
    pose: np.ndarray | None = None  # (steps, 3) x m, y m, heading rad
    sonar: np.ndarray | None = None  # (steps, 12) metres
    camera: np.ndarray | None = None  # (steps, 4) visible, g_x, g_h, side
    # True when some of its sensor rows were in a damaged chunk (those rows are NaN)
    sensors_lost: bool = False

    @property
    def reached(self) -> bool:
        return self.outcome == "REACHED"

    @property
    def terminals(self) -> np.ndarray:
        """(steps,) bool: which decisions ended in a terminal state (no bootstrap)."""
        out = np.zeros(self.steps, dtype=bool)
        if self.steps and self.terminated:
            out[-1] = True
        return out


@dataclass
class Recording:
    """An opened recording: metadata, attachments, and a generator of episodes."""

    path: Path
    metadata: dict[str, Any]
    result: dict[str, Any] = field(default_factory=dict)
    attachment_names: list[str] = field(default_factory=list)
    truncated: bool = False
    channel_counts: dict[str, int] = field(default_factory=dict)
    library: str = ""  # the Header's library: which program wrote the file
    # every attachment's bytes by name (the last of each name), read in one walk of the
    # file at the first look-up: a few tables of a few hundred KB
    _attachments: dict[str, bytes | None] | None = field(default=None, repr=False, compare=False)
    # False once the batch sensor decoder (replay_columns) handed a read over to the
    # message-by-message one
    fast_sensors: bool = True
    # decision chunks that failed their check (their sensor rows are lost, their
    # episodes stand: an episode's columns travel in its /episode message)
    damaged: int = 0
    # the navlearn.record.repack metadata of a file written by `navlearn repack` (its source,
    # whether that was cut off), else empty
    repack: dict[str, Any] = field(default_factory=dict)
    _spec: Any = field(default=None, repr=False, compare=False)

    @property
    def phase(self) -> str:
        return str(self.metadata.get("phase", ""))

    @property
    def world(self) -> str:
        return str(self.metadata.get("world", ""))

    @property
    def policy_name(self) -> str:
        """The attachment holding the policy this recording hands on: a relearning's
        result names it (``q_best.npy``, ``q_initial.npy``); otherwise ``q_final.npy``."""
        name = self.result.get("policy", "q_final.npy")
        return name if self.phase == "relearning" else "q_final.npy"

    @property
    def layout_known(self) -> bool:
        """Whether the metadata says the file keeps navlearn's chunk layout (LAYOUT)."""
        return self.metadata.get("layout") == "episode-chunks-v1"

    def spec(self):
        """The quantiser spec the recording was made with (checked once, at open)."""
        if self._spec is None:
            from navlearn.state.quantizer import QuantizerSpec, SpecError, default_spec

            raw = self.metadata.get("quantizer")
            try:
                self._spec = default_spec() if raw is None else QuantizerSpec.from_dict(raw)
            except SpecError as exc:
                raise RecordingError(f"{self.path}: metadata quantizer: {exc}") from None
        return self._spec

    def world_data(self) -> dict[str, Any] | None:
        return self.metadata.get("world_data")

    def attachment(self, name: str) -> np.ndarray | None:
        """A ``.npy`` attachment by name (the last one of that name), or None.

        Checked at this boundary (:mod:`navlearn.validate`): ``q_*.npy`` is a finite float
        (n_states, 9) table, ``visits_*.npy`` non-negative integer counts of that shape,
        ``*_states.npy`` states of the space; any other name is a plain numeric array."""
        from navlearn import validate

        if self._attachments is None:
            self._attachments = dict(_scan_attachments(self.path))
        if name not in self._attachments:
            return None
        found = self._attachments[name]
        where = f"{self.path}: attachment {name}"
        if found is None:
            raise RecordingError(f"{where}: damaged (its bytes do not match its CRC)")
        a = validate.load_npy(found, where)
        if name.startswith("q_"):
            return validate.q_table(a, self.spec().n_states, where)
        if name.startswith("visits_"):
            return validate.visit_table(a, self.spec().n_states, where)
        if name.endswith("_states.npy"):
            return validate.state_list(a, self.spec().n_states, where)
        return a

    def visits(self, episodes: list[Episode]) -> np.ndarray:
        """The visit counts at the end: ``visits_final.npy``, or (a file cut off before
        it) ``visits_initial.npy`` (zeros if that is cut off too) plus ``episodes``."""
        v = self.attachment("visits_final.npy")
        if v is not None:
            return v
        v = self.attachment("visits_initial.npy")
        v = np.zeros((self.spec().n_states, 9), np.int64) if v is None else v.copy()
        for e in episodes:
            np.add.at(v, (e.states, e.actions), 1)
        return v

    def episodes(
        self, sensors: bool = False, start: int = 0, stop: int | None = None, fast: bool = True
    ) -> Iterator[Episode]:
        """The complete episodes, in order (``start``..``stop`` by episode position).

        With ``sensors=True`` the sensor columns are decoded in batches with NumPy
        (:mod:`navlearn.replay.columns`); ``fast=False`` decodes them message by message.
        """
        if sensors and fast:
            from navlearn.replay.columns import episodes_with_sensors

            yield from episodes_with_sensors(self, start, stop)
        else:
            yield from _iter_episodes(self, sensors, start, stop)

    def to_arrow(self):
        """Every decision as a ``pyarrow.Table``, one row each (:mod:`navlearn.replay.export`)."""
        from navlearn.replay.export import to_arrow

        return to_arrow(self)

    def episodes_table(self):
        """Every complete episode as a ``pyarrow.Table``, one row each (:mod:`navlearn.replay.export`)."""
        from navlearn.replay.export import episodes_table

        return episodes_table(self)

    def scan(self) -> dict[str, Any]:
        """One pass over the whole file: message counts per topic, episodes, truncation."""
        counts: dict[str, int] = {}
        outcomes: dict[str, int] = {}
        n_ep = decisions = 0
        n_states = self.spec().n_states
        damaged = 0
        walk = _walk(self.path, lambda c: True, want_messages=True, layout=self.layout_known)
        for kind, payload in walk:
            if kind == "message":
                topic, t, data = payload
                counts[topic] = counts.get(topic, 0) + 1
                if topic == m.TOPIC_EPISODE:
                    e = decode_episode(data, t, n_states, (self.path, n_ep))
                    outcomes[e.outcome] = outcomes.get(e.outcome, 0) + 1
                    n_ep += 1
                    decisions += e.steps
            elif kind == "truncated":
                self.truncated = True
            elif kind == "damaged":
                damaged += 1
        self.channel_counts = counts
        self.damaged = damaged
        return {
            "channels": counts,
            "episodes": n_ep,
            "decisions": decisions,
            "outcomes": outcomes,
            "damaged_chunks": damaged,
        }


def open_recording(path: str | Path) -> Recording:
    """Open a navlearn recording; :class:`RecordingError` if it is not one."""
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: no such file")
    if p.is_dir():
        raise RecordingError(f"{p}: is a directory, not a recording")
    size = p.stat().st_size
    if size == 0:
        raise RecordingError(f"{p}: empty file, not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
        raise RecordingError(f"{p}: not an MCAP file")
    from navlearn import validate

    metas: list[dict[str, str]] = []
    result: dict[str, Any] = {}
    names: list[str] = []
    truncated = False
    library = ""
    repack: dict[str, str] = {}
    # a complete file lists its metadata and attachments in its summary: a few reads
    # instead of a walk over every record (with message indexes, nine an episode)
    for kind, payload in _summary_items(p, size) or _walk(p, lambda c: False, want_messages=False):
        if kind == "metadata":
            name, data = payload
            if name == m.METADATA_NAME:
                metas.append(data)
            elif name == m.METADATA_NAME + ".result":
                result = data
            elif name == m.METADATA_NAME + ".repack":
                repack = data
        elif kind == "attachment":
            names.append(payload[0])
        elif kind == "truncated":
            truncated = True
        elif kind == "header":
            library = payload[1]
    if not metas:
        raise RecordingError(
            f"{p}: an MCAP file but not a navlearn recording (no 'navlearn' metadata)"
        )
    if len(metas) > 1:  # e.g. `mcap merge` of two recordings: their episodes interleave
        raise RecordingError(
            f"{p}: holds {len(metas)} 'navlearn' metadata records, so it merges several "
            "recordings; navlearn reads one recording per file (split it by time first)"
        )
    meta, res = _decode_meta(metas[0], p, "metadata"), _decode_meta(result, p, "result")
    validate.metadata(meta, validate.METADATA_TYPES, f"{p}: metadata")
    validate.metadata(res, validate.RESULT_TYPES, f"{p}: result")
    rec = Recording(p, meta, res, names, truncated, library=library)
    if rec.policy_name not in validate.POLICY_NAMES:
        raise RecordingError(
            f"{p}: result: policy must be one of {', '.join(validate.POLICY_NAMES)}, "
            f"got {rec.policy_name!r}"
        )
    rec.spec()  # a bad quantiser spec fails here, named
    rec.repack = dict(repack)
    return rec


MAX_METADATA_VALUE = 1 << 20  # bytes of one metadata value's JSON; ours are a few KB


def _decode_meta(data: dict[str, str], path: Path, what: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in data.items():
        if len(v) > MAX_METADATA_VALUE:
            raise RecordingError(f"{path}: {what} {k}: {len(v)} bytes, more than any it holds")
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
        except RecursionError:
            raise RecordingError(f"{path}: {what} {k}: JSON nested too deeply") from None
    return out


def _iter_episodes(
    rec: Recording, sensors: bool, start: int, stop: int | None
) -> Iterator[Episode]:
    if sensors:
        want = lambda c: True  # noqa: E731 - every chunk
    else:
        want = lambda c: c[0] == c[1]  # noqa: E731 - single-instant chunks: episodes, world
    pending: dict[str, list] = _new_pending() if sensors else {}
    pos = 0
    n_states = rec.spec().n_states
    channels: dict[int, str] = {}
    damaged = 0
    walk = _walk(rec.path, want, True, layout=rec.layout_known, channels=channels)
    batch: list[Episode] = []  # decoded, not yet checked (check_columns) nor yielded
    first = 0  # the position of batch[0]

    def checked() -> list[Episode]:
        check_columns(batch, n_states, lambda i: f"{rec.path}: /episode {first + i}")
        return batch

    for kind, payload in walk:
        if kind != "message":
            if kind == "truncated":
                rec.truncated = True
            elif kind == "damaged":
                damaged += 1
                rec.damaged = max(rec.damaged, damaged)
                if sensors:
                    pending["lost"] = True
            continue
        topic, t, data = payload
        if topic == m.TOPIC_EPISODE:
            if pos >= start and (stop is None or pos < stop):
                ep = decode_episode(data, t, n_states, (rec.path, pos))
                if sensors:
                    _attach_sensors(ep, pending, rec, channels)
                if not batch:
                    first = pos
                batch.append(ep)
                if len(batch) >= CHECK_BATCH or sensors:
                    yield from checked()
                    batch = []
            pos += 1
            if sensors:
                pending = _new_pending()
            if stop is not None and pos >= stop:
                break
        elif sensors and topic in _SENSOR_TOPICS and pos >= start:
            _collect_sensor(pending, topic, t, data, rec.path)
    yield from checked()
    if pos == 0 and m.TOPIC_EPISODE not in channels.values():
        _no_episode_topic(rec, channels)


def _no_episode_topic(rec: Recording, channels: dict[int, str]) -> None:
    """A file whose decisions are there but not its /episode messages: filtered."""
    if set(channels.values()) & {m.TOPIC_STATE, m.TOPIC_ACTION, m.TOPIC_REWARD}:
        raise RecordingError(
            f"{rec.path}: no /episode channel (filtered out by another tool?): navlearn "
            "reads episodes from their /episode messages"
        )


def check_columns(eps: list[Episode], n_states: int, where: Any) -> None:
    """States of the space, actions 0..8 and finite rewards in every episode of ``eps``
    (:class:`RecordingError` naming the first bad one, ``where(i)``).

    One reduction a column over the whole batch, as uint64 so that a negative value is a
    huge one: per episode, three small reductions cost a rebuild 4-8 % (docs/design.md)."""
    if not eps:
        return
    s = np.concatenate([e.states for e in eps]).view(_U64_VIEW)
    a = np.concatenate([e.actions for e in eps]).view(_U64_VIEW)
    r = np.concatenate([e.rewards for e in eps])
    if s.size and (
        np.maximum.reduce(s) >= n_states
        or np.maximum.reduce(a) >= 9
        or not math.isfinite(np.add.reduce(r))
    ):
        for i, e in enumerate(eps):
            if e.steps and (
                e.states.view(_U64_VIEW).max() >= n_states
                or e.actions.view(_U64_VIEW).max() >= 9
                or not np.isfinite(e.rewards).all()
            ):
                raise RecordingError(f"{where(i)}: a state, action or reward out of range")


CHECK_BATCH = 64  # episodes checked at once by check_columns


def decode_episode(data: bytes, t: int, n_states: int, where: Any) -> Episode:
    """An /episode message's bytes as an :class:`Episode` (:class:`RecordingError` naming
    the record): navlearn's protobuf, an outcome, columns of ``steps`` values and a final
    state of the space; :func:`check_columns` checks its columns' values."""
    try:
        e = m.Episode.FromString(data)
    except Exception as exc:  # noqa: BLE001 - protobuf's DecodeError and friends
        raise RecordingError(f"{_where(where)}: not a navlearn Episode message ({exc})") from None
    return episode_from_message(e, t, n_states, where)


def _where(where: Any) -> str:
    """A record's name: given as text, or as (path, position) of an /episode message,
    formatted only for an error (it is passed once an episode)."""
    return where if isinstance(where, str) else f"{where[0]}: /episode {where[1]}"


_U64_VIEW = np.dtype(np.uint64)


def episode_from_message(e: Any, t: int, n_states: int | None = None, where: Any = "") -> Episode:
    """An Episode from a decoded ``/episode`` message logged at ``t`` (ns); with
    ``n_states``, its columns are checked against the space (:func:`decode_episode`)."""
    states = np.array(e.states, dtype=np.int64)
    actions = np.array(e.actions, dtype=np.int64)
    rewards = np.array(e.rewards, dtype=np.float64)
    n = e.steps
    if n_states is not None:  # the scalar checks; check_columns checks the arrays
        if not 0 < e.outcome < len(m.OUTCOMES):
            raise RecordingError(f"{_where(where)}: outcome {e.outcome} is not one of navlearn's")
        if not (len(states) == len(actions) == len(e.modes) == len(e.learned) == len(rewards) == n):
            raise RecordingError(f"{_where(where)}: decision columns do not hold {n} values each")
        if not 0 <= e.final_state < n_states:
            raise RecordingError(f"{_where(where)}: final state {e.final_state} out of range")
    nxt = np.empty_like(states)
    if len(states):
        nxt[:-1] = states[1:]
        nxt[-1] = e.final_state
    return Episode(
        index=e.index,
        world=e.world,
        seed=e.seed,
        outcome=m.OUTCOMES[e.outcome] if 0 <= e.outcome < len(m.OUTCOMES) else "?",
        steps=n,
        ticks=e.ticks,
        duration=e.duration,
        start_pose=(e.start_x, e.start_y, e.start_heading),
        end_pose=(e.end_x, e.end_y, e.end_heading),
        states=states,
        actions=actions,
        modes=np.array(e.modes, dtype=np.int64),
        learned=np.array(e.learned, dtype=bool),
        rewards=rewards,
        next_states=nxt,
        terminated=e.terminated,
        truncated=e.truncated,
        end_time_ns=t,
    )


def _new_pending() -> dict[str, Any]:
    return {"t": [], "pose": [], "sonar": [], "camera": [], "lost": False}


_SENSOR_TOPICS = frozenset((m.TOPIC_SONAR, m.TOPIC_POSE, m.TOPIC_CAMERA))
_FOX: dict[str, Any] = {}


def _foxglove_classes() -> dict[str, Any]:
    """LaserScan and FrameTransform, imported once (they pull in every Foxglove schema)."""
    if not _FOX:
        from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
        from foxglove_schemas_protobuf.LaserScan_pb2 import LaserScan

        _FOX.update(LaserScan=LaserScan, FrameTransform=FrameTransform)
    return _FOX


def _collect_sensor(pending: dict[str, Any], topic: str, t: int, data: bytes, path: Any) -> None:
    try:
        _collect(pending, topic, t, data)
    except Exception as exc:  # noqa: BLE001 - protobuf's DecodeError and friends
        raise RecordingError(
            f"{path}: a {topic} message at {t} ns does not decode ({exc})"
        ) from None


def _collect(pending: dict[str, Any], topic: str, t: int, data: bytes) -> None:
    if topic == m.TOPIC_SONAR:
        pending["sonar"].append(list(_foxglove_classes()["LaserScan"].FromString(data).ranges))
        pending["t"].append(t)
    elif topic == m.TOPIC_POSE:
        tf = _foxglove_classes()["FrameTransform"].FromString(data)
        heading = 2.0 * np.arctan2(tf.rotation.z, tf.rotation.w)
        pending["pose"].append((tf.translation.x, tf.translation.y, heading))
    elif topic == m.TOPIC_CAMERA:
        c = m.Camera.FromString(data)
        pending["camera"].append((float(c.visible), c.g_x, c.g_h, float(c.side)))


def _attach_sensors(
    ep: Episode, pending: dict[str, Any], rec: Recording, channels: dict[int, str]
) -> None:
    n = ep.steps
    if n and m.TOPIC_SONAR not in channels.values():
        raise RecordingError(
            f"{rec.path}: no {m.TOPIC_SONAR} channel (filtered out by another tool?): "
            "this command needs the sensor topics"
        )
    # the episode's decisions are the last n of what its chunks held (n may be 0)
    take = slice(max(len(pending["t"]) - n, 0), None)
    ep.t = np.array(pending["t"][take], dtype=np.float64) / 1e9
    ep.pose = np.array(pending["pose"][take], dtype=np.float64).reshape(-1, 3)
    ep.sonar = np.array(pending["sonar"][take], dtype=np.float64).reshape(-1, 12)
    ep.camera = np.array(pending["camera"][take], dtype=np.float64).reshape(-1, 4)
    pad_sensors(ep, pending["lost"])


def pad_sensors(ep: Episode, lost: bool) -> None:
    """Give every sensor column ``steps`` rows: rows lost with a damaged chunk (or missing
    from a filtered file) become NaN at the front, their times the episode's end."""
    n = ep.steps
    cols = {"pose": 3, "sonar": 12, "camera": 4}
    short = lost or len(ep.t) != n or any(len(getattr(ep, c)) != n for c in cols)
    if not short:
        return
    ep.sensors_lost = True
    end = ep.end_time_ns / 1e9
    t = ep.t[max(len(ep.t) - n, 0) :]
    ep.t = np.concatenate([np.full(n - len(t), end), t])
    for c, w in cols.items():
        a = getattr(ep, c)[max(len(getattr(ep, c)) - n, 0) :]
        setattr(ep, c, np.concatenate([np.full((n - len(a), w), np.nan), a]))


# -- a minimal streaming MCAP record walker --------------------------------------------
# The mcap library's StreamReader parses every record of every chunk into objects; this
# walker reads record headers only and decodes just the chunks and messages asked for,
# which is what makes reading a million decisions fast. It stops cleanly at a cut.


class _Layout:
    """What the walk knows of the chunk layout (LAYOUT): trusted only when the metadata
    claims it and navlearn's writer wrote the file (its Header's library); then every
    decision chunk (spanning time) must be followed by a single-instant chunk at its end
    time that holds the episode's /episode message. A file where that fails is walked
    again from the chunk in question as any MCAP file (every chunk read)."""

    def __init__(self, claimed: bool) -> None:
        self.claimed = claimed
        self.trusted = False
        self.header_seen = False
        # after a decision chunk: (its end time, its offset, whether it was skipped)
        self.expect: tuple[int, int, bool] | None = None

    def broken(self, f: Any) -> list[tuple[str, Any]]:
        """Stop trusting; go back to a skipped decision chunk (it may hold episodes)."""
        _t, offset, skipped = self.expect or (0, 0, False)
        self.trusted = False
        self.expect = None
        if skipped:
            f.seek(offset)
            return [("layout", None)]
        return []


def _walk(
    path: Path,
    want_chunk,
    want_messages: bool,
    layout: bool = False,
    channels: dict[int, str] | None = None,
) -> Iterator[tuple[str, Any]]:
    """Yield ("metadata", (name, dict)), ("attachment", (name, bytes)),
    ("message", (topic, log_time, data)), ("damaged", offset) for a decision chunk that
    failed its check (the walk goes on: its episode's columns are in the next chunk),
    ("layout", None) where the walk stopped trusting the layout and, at a cut or a
    damaged record that may hold episodes, ("truncated", None).

    ``want_chunk((start, end))`` says which chunks a trusted layout needs decoded; with
    an untrusted one every chunk is (any may hold /episode messages)."""
    channels = {} if channels is None else channels
    size = path.stat().st_size
    state = _Layout(layout)
    with open(path, "rb") as f:
        if f.read(8) != MAGIC:
            yield "truncated", None
            return
        complete = False
        while True:
            try:
                items, done = _next_record(f, size, channels, want_chunk, want_messages, state)
            except RecordingError:
                raise
            except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError):
                break  # a damaged record: everything from here on is lost
            yield from items
            if done is not None:
                complete = done
                break
        if not complete:
            yield "truncated", None


def _next_record(
    f: Any,
    size: int,
    channels: dict[int, str],
    want_chunk: Any,
    want_messages: bool,
    layout: _Layout,
) -> tuple[list[tuple[str, Any]], bool | None]:
    """Read one record: what it yields, and None to go on, True at an intact end of
    file (footer and closing magic), False at a cut."""
    head = f.read(9)
    if len(head) < 9:
        return [], False
    op, length = _REC.unpack(head)
    at = f.tell()
    if at + length > size:
        return [], False
    if layout.expect is not None and op not in (OP_CHUNK, OP_MESSAGE_INDEX):
        return layout.broken(f), None  # something else after a decision chunk
    if op == OP_CHUNK:
        t0, t1, usize, crc = _CHUNK_HEAD.unpack(f.read(28))
        expect = layout.expect
        if expect is not None:
            if t0 != t1 or t0 != expect[0]:
                out = layout.broken(f)
                if out:
                    return out, None
            else:
                layout.expect = None
        decision = layout.trusted and t0 != t1
        wanted = want_messages and (want_chunk((t0, t1)) or not layout.trusted)
        if decision:
            layout.expect = (t1, at - 9, not wanted)
        if not wanted:
            f.seek(at + length)
            return [], None
        messages = _read_chunk(f, at, length, usize, crc, channels)
        if messages is None:  # damaged: a decision chunk's sensors are lost, else the cut
            f.seek(at + length)
            return ([("damaged", at - 9)], None) if decision else ([], False)
        if expect is not None and layout.expect is None and layout.trusted:
            # its first message must be the episode's (in our layout it is the only one)
            first = messages[0][1] if messages else None
            if first is None or first[0] != m.TOPIC_EPISODE or first[1] != t0:
                layout.expect = expect
                return layout.broken(f), None
        return messages, None
    body = f.read(length)
    if op == OP_HEADER and not layout.header_seen:
        layout.header_seen = True
        profile, end = _string(body, 0)
        library, _ = _string(body, end)
        layout.trusted = layout.claimed and library.startswith(LIBRARY_PREFIX)
        return [("header", (profile, library))], None
    elif op == OP_CHANNEL:
        _register_channel(body, channels)
    elif op == OP_MESSAGE and want_messages:
        cid, _seq, t, _pt = _MSG.unpack_from(body, 0)
        if cid in channels:
            return [("message", (channels[cid], t, body[22:]))], None
    elif op in (OP_METADATA, OP_ATTACHMENT):
        # a damaged metadata or attachment record inside an intact frame is lost alone:
        # the episodes after it still read (and a command that needs it says it is missing)
        try:
            if op == OP_METADATA:
                return [("metadata", _parse_metadata(body))], None
            return [("attachment", _parse_attachment(body))], None
        except (struct.error, UnicodeDecodeError, ValueError):
            if op == OP_ATTACHMENT:
                try:  # its name, if that much is intact: the attachment reads as damaged
                    return [("attachment", (_string(body, 16)[0], None))], None
                except (struct.error, UnicodeDecodeError, ValueError):
                    pass
            return [], None
    elif op == OP_FOOTER:
        return [], f.read(8) == MAGIC
    return [], None


def _read_chunk(
    f: Any, at: int, length: int, usize: int, crc: int, channels: dict[int, str]
) -> list[tuple[str, Any]] | None:
    """The messages of the chunk whose body starts at ``at``; None if it is damaged."""
    try:
        rest = f.read(length - 28)
        clen = _U32.unpack_from(rest, 0)[0]
        compression = rest[4 : 4 + clen].decode()
        (rlen,) = _U64.unpack_from(rest, 4 + clen)
        if 12 + clen + rlen > len(rest):
            return None
        if compression not in ("", "zstd") and not _have_lz4(compression):
            raise RecordingError(
                f"{f.name}: a chunk compressed with {compression!r}; install the lz4 "
                "package (pip install lz4) to read it"
                if compression == "lz4"
                else f"{f.name}: a chunk compressed with {compression!r}, which navlearn "
                "does not read (zstd, lz4 or none)"
            )
        data = _decompress(compression, rest[12 + clen : 12 + clen + rlen], usize)
        if data is None or (crc and zlib.crc32(data) != crc):
            return None
        return list(_chunk_messages(data, channels))
    except (struct.error, UnicodeDecodeError, ValueError, OverflowError, MemoryError) as exc:
        if isinstance(exc, RecordingError):
            raise
        return None


def _have_lz4(compression: str) -> bool:
    if compression != "lz4":
        return False
    try:
        import lz4.frame  # noqa: F401
    except ImportError:
        return False
    return True


_ZSTD: list[Any] = []


def _zstd() -> Any:
    """One zstd decompressor, reused for every chunk."""
    if not _ZSTD:
        import zstandard

        _ZSTD.extend((zstandard.ZstdDecompressor(), zstandard.frame_content_size))
    return _ZSTD[0]


# A chunk may not claim to grow more than this when decompressed, nor beyond a size
# no writer uses (navlearn's are tens of KB, the mcap library's default 1 MB): a
# "compression bomb" is a damaged chunk, not gigabytes of memory (docs/design.md).
MAX_CHUNK_BYTES = 256 << 20
MAX_CHUNK_RATIO = 1000


def _decompress(compression: str, raw: bytes, usize: int) -> bytes | None:
    if usize > MAX_CHUNK_BYTES or usize > MAX_CHUNK_RATIO * len(raw) + 4096:
        return None
    try:
        if compression == "zstd":
            zstd = _zstd()
            if _ZSTD[1](raw) not in (usize, -1):
                return None  # the frame claims another size than the chunk
            return zstd.decompress(raw, max_output_size=usize)
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.LZ4FrameDecompressor().decompress(raw, max_length=usize)
        if compression == "":
            return raw
    except Exception:  # noqa: BLE001 - any decoder failure is a damaged chunk
        return None
    return None


def _chunk_messages(data: bytes, channels: dict[int, str]) -> Iterator[tuple[str, Any]]:
    pos, end = 0, len(data)
    unpack_rec, unpack_msg = _REC.unpack_from, _MSG.unpack_from
    while pos + 9 <= end:
        op, length = unpack_rec(data, pos)
        body_at = pos + 9
        pos = body_at + length
        if op == OP_MESSAGE:
            cid, _seq, t, _pt = unpack_msg(data, body_at)
            topic = channels.get(cid)
            if topic is not None:
                yield "message", (topic, t, data[body_at + 22 : pos])
        elif op == OP_CHANNEL:
            _register_channel(data[body_at:pos], channels)


def _string(buf: bytes, at: int) -> tuple[str, int]:
    (n,) = _U32.unpack_from(buf, at)
    return buf[at + 4 : at + 4 + n].decode(), at + 4 + n


def _register_channel(body: bytes, channels: dict[int, str]) -> None:
    (cid,) = _U16.unpack_from(body, 0)
    topic, _ = _string(body, 4)  # after id (2) and schema id (2)
    channels[cid] = topic


def _parse_metadata(body: bytes) -> tuple[str, dict[str, str]]:
    name, at = _string(body, 0)
    (nbytes,) = _U32.unpack_from(body, at)
    if nbytes > 16 << 20:  # navlearn's are a few KB: millions of pairs would be GBs of dict
        raise ValueError("a metadata record too large")
    at += 4
    stop = at + nbytes
    out: dict[str, str] = {}
    while at < stop:
        k, at = _string(body, at)
        v, at = _string(body, at)
        out[k] = v
    return name, out


def _parse_attachment(body: bytes) -> tuple[str, bytes]:
    """(name, data) of an attachment record's body; ValueError if it is damaged (its
    fields overrun the record, or its CRC, when written, does not match)."""
    at = 16  # log_time, create_time
    name, at = _string(body, at)
    _media, at = _string(body, at)
    (n,) = _U64.unpack_from(body, at)
    end = at + 8 + n
    if end + 4 > len(body):
        raise ValueError("an attachment that overruns its record")
    (crc,) = _U32.unpack_from(body, end)
    if crc and zlib.crc32(body[:end]) != crc:
        raise ValueError(f"attachment {name!r}: CRC mismatch")
    return name, body[at + 8 : end]


def _scan_attachments(path: Path) -> Iterator[tuple[str, bytes | None]]:
    items = _summary_items(path, path.stat().st_size, attachments=True)
    for kind, payload in items or _walk(path, lambda c: False, want_messages=False):
        if kind == "attachment":
            yield payload


OP_ATTACHMENT_INDEX, OP_METADATA_INDEX = 0x0A, 0x0D
_FOOTER = struct.Struct("<BQQQI")  # opcode, length, summary start, summary offset start, crc


def _summary_items(
    path: Path, size: int, attachments: bool = False
) -> list[tuple[str, Any]] | None:
    """("metadata", (name, dict)) and ("attachment", (name, bytes or b"")) of a complete
    file, found through its summary's metadata and attachment indexes (an attachment's
    bytes only with ``attachments``); None where there is no usable summary (a cut-off
    file, or one written without those indexes): then the caller walks the file."""
    tail = _FOOTER.size + len(MAGIC)
    if size < len(MAGIC) + tail:
        return None
    try:
        with open(path, "rb") as f:
            f.seek(size - tail)
            end = f.read(tail)
            op, length, start, _offsets, _crc = _FOOTER.unpack_from(end, 0)
            if op != OP_FOOTER or length != 20 or end[_FOOTER.size :] != MAGIC:
                return None
            if not len(MAGIC) <= start < size - tail:
                return None
            f.seek(start)
            summary = f.read(size - tail - start)
            found: list[tuple[int, int, str]] = []  # (offset, length, kind)
            at = 0
            while at + 9 <= len(summary):
                rop, rlen = _REC.unpack_from(summary, at)
                body = summary[at + 9 : at + 9 + rlen]
                if len(body) < rlen:
                    return None
                if rop in (OP_ATTACHMENT_INDEX, OP_METADATA_INDEX):
                    off, ln = struct.unpack_from("<QQ", body, 0)
                    if off + ln > start or ln < 9:
                        return None
                    found.append(
                        (off, ln, "attachment" if rop == OP_ATTACHMENT_INDEX else "metadata")
                    )
                at += 9 + rlen
            if not any(k == "metadata" for *_, k in found):
                return None
            out: list[tuple[str, Any]] = []
            f.seek(len(MAGIC))  # the Header record: who wrote the file
            head = f.read(9)
            hop, hlen = _REC.unpack_from(head, 0)
            if hop == OP_HEADER:
                body = f.read(hlen)
                profile, end = _string(body, 0)
                out.append(("header", (profile, _string(body, end)[0])))
            for off, ln, kind in sorted(found):
                f.seek(off)
                rec = f.read(ln)
                want = OP_ATTACHMENT if kind == "attachment" else OP_METADATA
                if len(rec) < ln or rec[0] != want:
                    return None
                if kind == "metadata":
                    out.append(("metadata", _parse_metadata(rec[9:])))
                elif attachments:
                    out.append(("attachment", _parse_attachment(rec[9:])))
                else:
                    name, _ = _string(rec, 9 + 16)
                    out.append(("attachment", (name, b"")))
            return out
    except (OSError, struct.error, UnicodeDecodeError, ValueError):
        return None
