"""Rebuilding Q-tables from recordings alone (SPEC 5 invariant, issue 4): the faithful
replay of every phase, lineages in order, a tampered recording, the offline batch mode
(a Bellman fixed point of the recorded experience, also under another quantiser) and
``navlearn rebuild`` / ``navlearn states`` as users meet them.
"""

from __future__ import annotations

import io
import json
from collections import Counter, defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, no_traceback, one_line_error, reference_replay
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, IndexType, Writer

from navlearn.adapt.extensions.values import ValuesEverywhere
from navlearn.adapt.monitor import collision_states
from navlearn.adapt.relearn import RELEARN_CONFIG, RelearnConfig, relearn
from navlearn.errors import RecordingError
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_application, record_training
from navlearn.record import messages as m
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful, rebuild_offline
from navlearn.state.quantizer import auto_spec

CFG = LearnConfig(eval_every=20, eval_trials=20)
TRAIN = ["--trials", 40, "--eval-every", 20, "--eval-trials", 20, "--quiet"]


def ok(result):
    no_traceback(result)
    assert result.exit_code == 0, result.output + result.stderr
    return result


def attachments(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        return {
            a.name: np.load(io.BytesIO(a.data), allow_pickle=False)
            for a in make_reader(f).iter_attachments()
        }


def copy_recording(src: Path, dst: Path, edit_episode=None, edit_attachment=None) -> None:
    """Copy a recording record by record with the plain mcap library, keeping navlearn's
    layout (each /episode message alone in its own chunk), optionally editing the
    /episode messages (a parsed messages.Episode, changed in place) or an attachment."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(
            g,
            chunk_size=1 << 22,
            compression=CompressionType.ZSTD,
            index_types=IndexType.CHUNK | IndexType.ATTACHMENT | IndexType.METADATA,
        )
        schemas: dict[int, int] = {}
        channels: dict[int, int] = {}
        topics: dict[int, str] = {}
        for rec in StreamReader(f).records:
            if isinstance(rec, Header):
                w.start(profile=rec.profile, library=rec.library)
            elif isinstance(rec, Schema) and rec.id not in schemas:
                schemas[rec.id] = w.register_schema(rec.name, rec.encoding, rec.data)
            elif isinstance(rec, Channel) and rec.id not in channels:
                channels[rec.id] = w.register_channel(
                    rec.topic, rec.message_encoding, schemas.get(rec.schema_id, 0), rec.metadata
                )
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                topic, data = topics[rec.channel_id], rec.data
                alone = topic in (m.TOPIC_EPISODE, m.TOPIC_WORLD)
                if topic == m.TOPIC_EPISODE and edit_episode is not None:
                    e = m.Episode.FromString(data)
                    edit_episode(e)
                    data = e.SerializeToString()
                if alone:
                    w.flush()
                w.add_message(
                    channels[rec.channel_id], rec.log_time, data, rec.publish_time, rec.sequence
                )
                if alone:
                    w.flush()
            elif isinstance(rec, Attachment):
                data = rec.data
                if edit_attachment is not None:
                    data = edit_attachment(rec.name, data)
                w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, data)
            elif isinstance(rec, Metadata):
                w.add_metadata(rec.name, rec.metadata)
        w.finish()


def npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a, allow_pickle=False)
    return buf.getvalue()


def replay_episodes(q0, episodes, rewards=None):
    """reference_replay through every learned decision of ``episodes`` (``rewards`` replaces
    the reward of some (episode, step)); also the (episode, step) of each update per (s, a)."""
    transitions = []
    when: dict[tuple[int, int], list[tuple[int, int]]] = defaultdict(list)
    for e in episodes:
        for i in range(e.steps):
            if not e.learned[i]:
                continue
            s, a, s2 = int(e.states[i]), int(e.actions[i]), int(e.next_states[i])
            r = float(e.rewards[i]) if rewards is None else rewards.get((e.index, i), e.rewards[i])
            transitions.append((s, a, r, s2, e.terminated and i == e.steps - 1))
            when[(s, a)].append((e.index, i))
    return reference_replay(q0, transitions, 0.25, 0.9), when


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """A learning, an application and a relearning recording of one lineage, and a second
    learning run that continues the first (``train --init``)."""
    d = tmp_path_factory.mktemp("rebuild")
    train, app, rel, second = (d / n for n in ("t1.mcap", "a.mcap", "r.mcap", "t2.mcap"))
    record_training("E1", train, seed=0, trials=40, config=CFG)
    for seed in range(1, 20):
        a = record_application("E2", train, app, seed=seed, trials=30, force=True)
        if a.outcomes["COLLIDED"]:
            break
    assert a.outcomes["COLLIDED"], "no collision of P1 in E2"
    relearn(
        app,
        rel,
        RelearnConfig(trials=40, batch=20),
        learn=replace(RELEARN_CONFIG, eval_trials=20),
    )
    ok(cli("train", "--world", "E1", "--init", train, "-o", second, "--seed", 5, *TRAIN))
    return {"learning": train, "application": app, "relearning": rel, "second": second, "dir": d}


# -- faithful replay -------------------------------------------------------------------------


@pytest.mark.parametrize("phase", ["learning", "application", "relearning"])
def test_faithful_rebuild_equals_q_final(runs, phase):
    path = runs[phase]
    rec = open_recording(path)
    assert rec.phase == phase
    att = attachments(path)
    r = rebuild_faithful([path])
    assert r.matches is True
    assert np.max(np.abs(r.q - att["q_final.npy"])) <= 1e-12
    assert r.files[0]["max_error"] <= 1e-12
    eps = list(rec.episodes())
    ref, _ = replay_episodes(att["q_initial.npy"], eps)
    assert np.max(np.abs(ref - att["q_final.npy"])) <= 1e-12
    n_learned = sum(int(e.learned.sum()) for e in eps)
    assert r.updates == n_learned
    assert r.episodes == len(eps) and r.decisions == sum(e.steps for e in eps)
    if phase == "application":
        assert n_learned == 0
        assert np.array_equal(att["q_final.npy"], att["q_initial.npy"])
    else:
        assert n_learned > 0 and not np.array_equal(att["q_final.npy"], att["q_initial.npy"])
    assert np.array_equal(r.visits, att["visits_final.npy"])


def test_a_lineage_replays_in_order(runs):
    first, second = runs["learning"], runs["second"]
    a1, a2 = attachments(first), attachments(second)
    assert np.array_equal(a2["q_initial.npy"], a1["q_final.npy"])  # --init took P1
    r = rebuild_faithful([first, second])
    assert r.matches is True and [f["matches"] for f in r.files] == [True, True]
    assert np.max(np.abs(r.q - a2["q_final.npy"])) <= 1e-12
    assert np.array_equal(r.visits, a2["visits_final.npy"])
    assert r.episodes == len(list(open_recording(first).episodes())) + len(
        list(open_recording(second).episodes())
    )
    # the whole adaptation lineage too: learn E1 -> apply E2 -> relearn E2
    chain = [runs["learning"], runs["application"], runs["relearning"]]
    r = rebuild_faithful(chain)
    assert r.matches is True
    assert np.max(np.abs(r.q - attachments(runs["relearning"])["q_final.npy"])) <= 1e-12


def test_a_lineage_in_the_wrong_order_raises(runs):
    with pytest.raises(RecordingError, match="lineage"):
        rebuild_faithful([runs["second"], runs["learning"]])
    with pytest.raises(RecordingError, match="lineage"):
        rebuild_faithful([runs["relearning"], runs["application"]])
    line = one_line_error(
        cli("rebuild", runs["second"], runs["learning"], "-o", runs["dir"] / "wrong.npy")
    )
    assert "lineage" in line


def test_rebuild_without_recordings_raises():
    with pytest.raises(RecordingError):
        rebuild_faithful([])


def test_a_plain_copy_still_matches(runs, tmp_path):
    """The copying helper itself keeps the recording intact (so the tampering below is
    what the rebuild reports, not the copy)."""
    dst = tmp_path / "copy.mcap"
    copy_recording(runs["learning"], dst)
    r = rebuild_faithful([dst])
    assert r.matches is True
    assert r.episodes == len(list(open_recording(runs["learning"]).episodes()))


def _tamper_reward(at: tuple[int, int], delta: float = 0.5):
    def edit(e) -> None:
        if e.index == at[0]:
            e.rewards[at[1]] += delta

    return edit


def test_a_tampered_reward_is_a_mismatch_at_the_first_divergence(runs, tmp_path):
    """A learned reward changed in the first learned decision: nothing before it, so the
    first divergence is that decision; `navlearn rebuild` exits non-zero naming it."""
    src = runs["learning"]
    eps = list(open_recording(src).episodes())
    at = next((e.index, i) for e in eps for i in range(e.steps) if e.learned[i])
    bad = tmp_path / "tampered.mcap"
    copy_recording(src, bad, edit_episode=_tamper_reward(at))
    q0, qf = attachments(src)["q_initial.npy"], attachments(src)["q_final.npy"]
    e0 = next(e for e in eps if e.index == at[0])
    s, a = int(e0.states[at[1]]), int(e0.actions[at[1]])
    ref, _ = replay_episodes(q0, eps, rewards={at: float(e0.rewards[at[1]]) + 0.5})
    assert abs(ref[s, a] - qf[s, a]) > 1e-9  # the change reaches the final table
    r = rebuild_faithful([bad])
    assert r.matches is False
    div = r.files[0]["first_divergence"]
    assert (div["episode"], div["step"]) == at
    assert r.files[0]["max_error"] == pytest.approx(np.max(np.abs(ref - qf)), rel=1e-9)
    out = tmp_path / "q.npy"
    res = cli("rebuild", bad, "-o", out)
    line = one_line_error(res)
    assert "differs" in line.lower()
    assert f"'episode': {at[0]}" in line and f"'step': {at[1]}" in line
    assert "DIFFERS" in res.stdout


def test_a_tampered_reward_later_on_is_reported_no_later_than_it_happened(runs, tmp_path):
    """A learned reward changed in a late episode: the replay before it is exact, so the
    reported first divergence is never after the changed decision, and it names a
    decision whose (s, a) ends up wrong."""
    src = runs["learning"]
    eps = list(open_recording(src).episodes())
    late = [(e.index, i) for e in eps[len(eps) // 2 :] for i in range(e.steps) if e.learned[i]]
    at = late[len(late) // 2]
    bad = tmp_path / "tampered_late.mcap"
    copy_recording(src, bad, edit_episode=_tamper_reward(at, 1.0))
    att = attachments(src)
    e0 = next(e for e in eps if e.index == at[0])
    ref, when = replay_episodes(
        att["q_initial.npy"], eps, rewards={at: float(e0.rewards[at[1]]) + 1.0}
    )
    wrong = {tuple(x) for x in np.argwhere(np.abs(ref - att["q_final.npy"]) > 1e-12)}
    assert wrong
    r = rebuild_faithful([bad])
    assert r.matches is False
    fd = r.files[0]["first_divergence"]
    where = (fd["episode"], fd["step"])
    assert where <= at
    assert any(where in when[sa] for sa in wrong)


def test_a_tampered_q_final_is_a_mismatch(runs, tmp_path):
    src = runs["learning"]
    q = attachments(src)["q_final.npy"]
    never = [int(s) for s in np.flatnonzero(attachments(src)["visits_final.npy"].sum(1) == 0)]
    bad = tmp_path / "bad_final.mcap"

    def edit(name: str, data: bytes) -> bytes:
        if name != "q_final.npy":
            return data
        p = q.copy()
        p[never[0], 4] += 0.125  # an entry no transition ever updated
        return npy(p)

    copy_recording(src, bad, edit_attachment=edit)
    r = rebuild_faithful([bad])
    assert r.matches is False
    assert r.files[0]["max_error"] == pytest.approx(0.125)
    assert r.files[0]["first_divergence"] == "an entry never updated"
    line = one_line_error(cli("rebuild", bad, "-o", tmp_path / "q.npy"))
    assert "never updated" in line


def test_rebuild_cli_writes_the_q_table(runs, tmp_path):
    out = tmp_path / "q.npy"
    r = ok(cli("rebuild", runs["relearning"], "-o", out, "--json"))
    j = json.loads(r.stdout)
    assert j["matches"] is True and j["mode"] == "faithful"
    q = np.load(out, allow_pickle=False)
    assert np.max(np.abs(q - attachments(runs["relearning"])["q_final.npy"])) <= 1e-12
    one_line_error(cli("rebuild", runs["relearning"], "-o", out))  # exists, no --force
    ok(cli("rebuild", runs["learning"], "-o", out, "--force"))
    assert np.max(np.abs(np.load(out) - attachments(runs["learning"])["q_final.npy"])) <= 1e-12


@pytest.fixture(scope="module")
def values_all(runs) -> Path:
    """A --values all relearning of the lineage: it hands on another table than its
    final Q (q_policy.npy, or an earlier one), made of policy_states.npy's rows."""
    out = runs["dir"] / "r_all.mcap"
    relearn(
        runs["application"],
        out,
        RelearnConfig(trials=40, batch=20, values_everywhere=ValuesEverywhere()),
        learn=replace(RELEARN_CONFIG, eval_trials=20),
    )
    assert open_recording(out).policy_name != "q_final.npy"
    return out


def test_rebuild_says_it_wrote_the_final_q_and_what_a_relearning_hands_on(values_all, tmp_path):
    out = tmp_path / "q.npy"
    policy = open_recording(values_all).policy_name
    r = ok(cli("rebuild", values_all, "-o", out, "--json"))
    j = json.loads(r.stdout)
    assert (j["which"], j["wrote"], j["hands_on"]) == ("final", "q_final.npy", policy)
    assert np.max(np.abs(np.load(out) - attachments(values_all)["q_final.npy"])) <= 1e-12
    line = ok(cli("rebuild", values_all, "-o", out, "--force")).stdout.splitlines()[-1]
    assert line == (
        f"  wrote {out}: the rebuilt q_final.npy of {values_all} "
        f"(it hands on {policy}: --which policy rebuilds that)"
    )


def test_rebuild_which_policy_writes_the_policy_handed_on(values_all, tmp_path):
    out = tmp_path / "p.npy"
    att = attachments(values_all)
    policy = open_recording(values_all).policy_name
    j = json.loads(ok(cli("rebuild", values_all, "-o", out, "--which", "policy", "--json")).stdout)
    assert (j["which"], j["wrote"]) == ("policy", policy) and j["files"][-1]["policy_matches"]
    q = np.load(out)
    assert np.max(np.abs(q - att[policy])) <= 1e-12
    if policy == "q_policy.npy":  # the learned rows of its states, P's elsewhere
        assert not np.array_equal(q, att["q_final.npy"])
        states = att["policy_states.npy"]
        assert np.array_equal(q[states], att[policy][states])
    line = ok(cli("rebuild", values_all, "-o", out, "--which", "policy", "--force"))
    assert line.stdout.splitlines()[-1] == (
        f"  wrote {out}: the rebuilt {policy} of {values_all}, the policy it hands on"
    )
    # the same, from the recording's library call
    r = rebuild_faithful([values_all])
    assert r.policy == policy and np.array_equal(r.q_policy, q)


def test_rebuild_which_policy_of_a_relearning_that_hands_on_q_final(runs, tmp_path):
    rel = runs["relearning"]
    if open_recording(rel).policy_name != "q_final.npy":
        pytest.skip("this relearning handed on an earlier Q")
    j = json.loads(
        ok(cli("rebuild", rel, "-o", tmp_path / "p", "--which", "policy", "--json")).stdout
    )
    assert j["wrote"] == "q_final.npy" == j["hands_on"]


@pytest.mark.parametrize("phase", ["learning", "application"])
def test_rebuild_which_policy_of_a_recording_with_none_is_one_line(runs, phase, tmp_path):
    out = tmp_path / "p.npy"
    line = one_line_error(cli("rebuild", runs[phase], "-o", out, "--which", "policy"))
    assert line == (
        f"navlearn: error: {runs[phase]}: hands on no policy but its final Q (not a "
        "relearning, or one cut off before its result): use --which final"
    )
    assert not out.exists()


def test_rebuild_which_goes_with_a_faithful_rebuild(runs, tmp_path):
    line = one_line_error(
        cli("rebuild", runs["relearning"], "-o", tmp_path / "q", "--offline", "--which", "policy")
    )
    assert "--which goes with a faithful rebuild" in line
    line = one_line_error(
        cli("rebuild", runs["relearning"], "-o", tmp_path / "q", "--which", "best")
    )
    assert "Invalid value for '--which'" in line


# -- offline batch mode ------------------------------------------------------------------------


def empirical_bellman(q: np.ndarray, transitions, gamma: float) -> dict:
    """For each recorded (s, a): the mean of r + gamma max Q(s') (0 past a terminal)."""
    sums: dict[tuple[int, int], list[float]] = defaultdict(lambda: [0.0, 0])
    for s, a, r, s2, term in transitions:
        t = r if term else r + gamma * float(q[s2].max())
        sums[(s, a)][0] += t
        sums[(s, a)][1] += 1
    return {k: v[0] / v[1] for k, v in sums.items()}


def recorded_transitions(path: Path):
    out = []
    for e in open_recording(path).episodes():
        for i in range(e.steps):
            out.append(
                (
                    int(e.states[i]),
                    int(e.actions[i]),
                    float(e.rewards[i]),
                    int(e.next_states[i]),
                    bool(e.terminated and i == e.steps - 1),
                )
            )
    return out


@pytest.mark.parametrize("tol", [1e-6, 1e-9])
def test_offline_converges_to_the_bellman_fixed_point(runs, tol):
    paths = [runs["learning"], runs["second"]]
    r = rebuild_offline(paths, tol=tol)
    assert r["converged"] is True and r["last_change"] <= tol
    assert r["sweeps"] > 1
    trans = [t for p in paths for t in recorded_transitions(p)]
    assert r["transitions"] == len(trans)
    assert any(t[2] > 0 for t in trans), "no reward in the experience: the test is vacuous"
    q = r["q"]
    assert q.shape == (open_recording(paths[0]).spec().n_states, 9)
    target = empirical_bellman(q, trans, 0.9)
    # a sweep moves Q(s,a) by alpha (T Q - Q), so a last change <= tol means |T Q - Q| <=
    # tol / alpha; the fixed point itself is then within that / (1 - gamma)
    resid = max(abs(q[s, a] - v) for (s, a), v in target.items())
    assert resid <= tol / 0.25 * (1 + 1e-6) + 1e-15
    seen = np.zeros(q.shape, dtype=bool)
    for s, a in target:
        seen[s, a] = True
    assert np.all(q[~seen] == 0.0)
    assert q.max() > 0
    # the batch Q is a function of the experience, not of its order
    rev = rebuild_offline(paths[::-1], tol=tol)
    assert np.max(np.abs(rev["q"] - q)) <= 2 * tol / 0.25 / (1 - 0.9)


def test_offline_with_the_recordings_own_spec_re_quantises_to_the_same_states(runs):
    """Re-quantising the raw sensor channels with the spec the recording was made with
    gives back the recorded states, so the batch Q is the same."""
    path = runs["learning"]
    plain = rebuild_offline([path])
    again = rebuild_offline([path], spec=open_recording(path).spec())
    assert again["transitions"] == plain["transitions"]
    assert np.array_equal(again["q"], plain["q"])


def test_offline_with_another_quantiser(runs, tmp_path):
    spec = auto_spec(["g_x", "theta_min"])
    assert spec.n_states != open_recording(runs["learning"]).spec().n_states
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(spec.to_json())
    out = tmp_path / "q_other.npy"
    r = ok(cli("rebuild", runs["learning"], "-o", out, "--offline", "--spec", spec_file, "--json"))
    j = json.loads(r.stdout)
    assert j["states"] == spec.n_states
    assert j["converged"] is True
    q = np.load(out, allow_pickle=False)
    assert q.shape == (spec.n_states, 9)
    api = rebuild_offline([runs["learning"]], spec=spec)
    assert np.array_equal(api["q"], q)
    assert api["transitions"] == len(recorded_transitions(runs["learning"]))
    assert q.max() > 0


def test_offline_flags_belong_to_offline(runs, tmp_path):
    line = one_line_error(
        cli("rebuild", runs["learning"], "-o", tmp_path / "q.npy", "--alpha", "0.5")
    )
    assert "--offline" in line


# -- navlearn states ---------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3])
def test_states_lists_s_r_and_s_u(runs, k):
    path = runs["application"]
    r = ok(cli("states", path, "--k", k, "--json"))
    j = json.loads(r.stdout)
    eps = list(open_recording(path).episodes())
    expected = collision_states(eps, k)
    assert expected
    assert {x["state"]: x["count"] for x in j["s_r"]} == dict(expected)
    assert j["n_s_r"] == len(expected)
    assert j["collisions"] == sum(e.outcome == "COLLIDED" for e in eps) > 0
    visits = attachments(path)["visits_final.npy"]
    never = np.flatnonzero(visits.sum(axis=1) == 0)
    assert j["s_u"] == never.tolist() and j["n_s_u"] == len(never)
    visited = {int(s) for e in eps for s in e.states}
    assert not visited & set(j["s_u"])
    assert j["n_states"] == visits.shape[0]
    counts = [x["count"] for x in j["s_r"]]
    assert counts == sorted(counts, reverse=True)
    text = ok(cli("states", path, "--k", k)).stdout
    assert f"S_r: {len(expected)} states" in text
    assert f"S_u: {len(never)} of {visits.shape[0]}" in text


def test_states_counts_agree_with_the_plain_outcomes(runs):
    """The counts are per collision: no state counts more often than there were
    collisions, and the k-window states sum to at most k per collision."""
    r = ok(cli("states", runs["application"], "--json"))
    j = json.loads(r.stdout)
    total = sum(x["count"] for x in j["s_r"])
    assert max(x["count"] for x in j["s_r"]) <= j["collisions"]
    assert j["collisions"] <= total <= 3 * j["collisions"]
    assert Counter(type(x["state"]) for x in j["s_r"]) == Counter({int: len(j["s_r"])})
