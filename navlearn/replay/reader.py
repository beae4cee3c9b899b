"""Reading recordings: episodes as NumPy columns, metadata, attachments (docs/recording.md).

:func:`open_recording` checks that a file is a navlearn recording and reads its
metadata; :meth:`Recording.episodes` is a generator over its complete episodes, each
with its per-decision columns as arrays. Reading streams the file chunk by chunk, so a
recording of any size is read in bounded memory, and a file cut off at any byte (a
crash, a full disk) yields every episode that ended before the cut, with
``Recording.truncated`` set.

Speed: an episode's decision columns travel in its ``/episode`` message, which sits
alone in its own chunk (``episode_file.LAYOUT``), so listing episodes or rebuilding a
Q-table decompresses one small chunk per episode and skips the sensor data. With
``sensors=True`` the decision chunks are decoded too (sonar, pose, camera), in batches by
:mod:`navlearn.replay.columns`, or message by message here. The records come from the
walker of :mod:`navlearn.replay.walk`; an episode is :mod:`navlearn.replay.episode`'s.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader

from navlearn import validate
from navlearn.codes import N_ACTIONS
from navlearn.errors import FieldError, NoiseError, RecordingError
from navlearn.record import messages as m
from navlearn.replay.columns import episodes_with_sensors
from navlearn.replay.episode import (
    CHECK_BATCH,
    SENSOR_TOPICS,
    Episode,
    check_columns,
    decode_episode,
    pad_sensors,
)
from navlearn.replay.layout import MAGIC
from navlearn.replay.walk import scan_attachments, summary_items, walk
from navlearn.sim.noise import NoiseSpec
from navlearn.state.quantizer import QuantizerSpec, SpecError, default_spec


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
    # False once the batch sensor decoder (navlearn.replay.columns) handed a read over to the
    # message-by-message one
    fast_sensors: bool = True
    # decision chunks that failed their check (their sensor rows are lost, their
    # episodes stand: an episode's columns travel in its /episode message)
    damaged: int = 0
    # the navlearn.repack metadata of a file written by `navlearn repack` (its source,
    # whether that was cut off), else empty
    repack: dict[str, Any] = field(default_factory=dict)
    # the navlearn.run record: the run file (kind, TOML text) of the run that made it,
    # empty for a recording made outside a method's run (train, run)
    run: dict[str, str] = field(default_factory=dict)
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
        if self._attachments is None:
            self._attachments = dict(scan_attachments(self.path))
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
        v = np.zeros((self.spec().n_states, N_ACTIONS), np.int64) if v is None else v.copy()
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
            yield from episodes_with_sensors(self, start, stop)
        else:
            yield from _iter_episodes(self, sensors, start, stop)

    def to_arrow(self):
        """Every decision as a ``pyarrow.Table``, one row each (:mod:`navlearn.replay.tables`)."""
        from navlearn.replay.tables import to_arrow  # lazily: pyarrow is heavy

        return to_arrow(self)

    def episodes_table(self):
        """Every complete episode as a ``pyarrow.Table``, one row each (:mod:`navlearn.replay.tables`)."""
        from navlearn.replay.tables import episodes_table  # lazily: pyarrow is heavy

        return episodes_table(self)

    def scan(self) -> dict[str, Any]:
        """One pass over the whole file: message counts per topic, episodes, truncation."""
        counts: dict[str, int] = {}
        outcomes: dict[str, int] = {}
        n_ep = decisions = 0
        n_states = self.spec().n_states
        damaged = 0
        records = walk(self.path, lambda c: True, want_messages=True, layout=self.layout_known)
        for kind, payload in records:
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
    p = validate.regular_file(path, "recording")
    size = p.stat().st_size
    if size == 0:
        raise RecordingError(f"{p}: empty file, not an MCAP recording")
    with open(p, "rb") as f:
        head = f.read(len(MAGIC))
    if head != MAGIC[: len(head)] or len(head) < len(MAGIC):
        raise RecordingError(f"{p}: not an MCAP file")
    metas: list[dict[str, str]] = []
    result: dict[str, Any] = {}
    names: list[str] = []
    truncated = False
    library = ""
    repack: dict[str, str] = {}
    run: dict[str, str] = {}
    # a complete file lists its metadata and attachments in its summary: a few reads
    # instead of a walk over every record (with message indexes, nine an episode)
    for kind, payload in summary_items(p, size) or walk(p, lambda c: False, want_messages=False):
        if kind == "metadata":
            name, data = payload
            if name == m.METADATA_NAME:
                metas.append(data)
            elif name == m.METADATA_NAME + ".result":
                result = data
            elif name == m.METADATA_NAME + ".repack":
                repack = data
            elif name == m.METADATA_NAME + ".run":
                run = data
        elif kind == "attachment":
            names.append(payload[0])
        elif kind == "truncated":
            truncated = True
        elif kind == "header":
            library = payload[1]
    if not metas:
        raise RecordingError(
            f"{p}: an MCAP file but not a navlearn recording (no 'navlearn' metadata)"
            + _what_it_holds(p)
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
        raise FieldError(
            f"{p}: result: policy must be one of {', '.join(validate.POLICY_NAMES)}, "
            f"got {rec.policy_name!r}"
        )
    rec.spec()  # a bad quantiser spec fails here, named
    if "noise" in meta:  # one check of the recorded noise for every command that reads
        try:
            NoiseSpec.from_dict(meta["noise"], "noise")
        except NoiseError as exc:
            raise FieldError(f"{p}: metadata: {exc}") from None
    rec.repack = dict(repack)
    if run and (set(run) != {"kind", "toml"} or len(run["toml"]) > MAX_METADATA_VALUE):
        raise FieldError(f"{p}: navlearn.run: not a run file's record (kind, toml)")
    rec.run = dict(run)
    return rec


def _what_it_holds(p: Path) -> str:
    """What a foreign MCAP file holds, from its summary: its channels and message counts
    (nothing when it has no readable summary)."""
    try:
        with open(p, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - a foreign file's summary may be anything
        return ""
    if summary is None or summary.statistics is None:
        return ""
    counts = summary.statistics.channel_message_counts
    channels = [
        f"{validate.printable(c.topic)[:40]} ({counts.get(i, 0)})"
        for i, c in summary.channels.items()
    ][:8]
    more = " ..." if len(summary.channels) > 8 else ""
    return f"; it holds {len(summary.channels)} channel(s): {', '.join(channels)}{more}"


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
    pending: dict[str, Any] = _new_pending() if sensors else {}
    pos = 0
    n_states = rec.spec().n_states
    channels: dict[int, str] = {}
    damaged = 0
    records = walk(rec.path, want, True, layout=rec.layout_known, channels=channels)
    batch: list[Episode] = []  # decoded, not yet checked (check_columns) nor yielded
    first = 0  # the position of batch[0]

    def checked() -> list[Episode]:
        check_columns(batch, n_states, lambda i: f"{rec.path}: /episode {first + i}")
        return batch

    for kind, payload in records:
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
        elif sensors and topic in SENSOR_TOPICS and pos >= start:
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


def _new_pending() -> dict[str, Any]:
    return {"t": [], "pose": [], "sonar": [], "camera": [], "lost": False}


_FOX: dict[str, Any] = {}


def _foxglove_classes() -> dict[str, Any]:
    """LaserScan and FrameTransform, imported lazily and once (they pull in every Foxglove
    schema)."""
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
