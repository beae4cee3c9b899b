"""The adaptation step from a recording (SPEC 4 steps 4-6, SPEC 5 invariants): a small
lineage P1 learned in E1, applied in E2, relearned around its collisions. What an
outside checker sees in the relearning recording (read here with the plain ``mcap``
library, not navlearn's reader) must hold by construction, and ``navlearn relearn`` is
honest about recordings it cannot use.
"""

from __future__ import annotations

import hashlib
import io
import json
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import cli, learned_transitions, no_traceback, one_line_error, reference_replay
from mcap.reader import make_reader
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

from navlearn.adapt.extensions.confirm import Confirm
from navlearn.adapt.extensions.consolidate import Consolidate
from navlearn.adapt.extensions.explore_again import ExploreAgain
from navlearn.adapt.extensions.fallback import Fallback
from navlearn.adapt.extensions.values import ValuesEverywhere
from navlearn.adapt.extensions.widen import Widen
from navlearn.adapt.monitor import collision_states, desired_rate
from navlearn.adapt.relearn import RELEARN_CONFIG, NothingToRelearn, RelearnConfig, relearn
from navlearn.adapt.runfile import RunFileError, resolve
from navlearn.learn.learner import Evaluation, LearnConfig
from navlearn.learn.runs import load_policy, record_application, record_training
from navlearn.replay.reader import open_recording
from navlearn.replay.rebuild import rebuild_faithful
from navlearn.sim.world import load_world

CFG = LearnConfig(eval_every=20, eval_trials=20)
REL_CFG = replace(RELEARN_CONFIG, eval_trials=20)
ALPHA, GAMMA = CFG.alpha, CFG.gamma


# -- reading recordings the way an outside checker does -------------------------------------


def enum_name(msg, field: str) -> str:
    """An enum field's value name without a common prefix (MODE_POLICY -> POLICY)."""
    name = msg.DESCRIPTOR.fields_by_name[field].enum_type.values_by_number[getattr(msg, field)].name
    return name.split("_", 1)[1] if name.startswith(("MODE_", "OUTCOME_")) else name


def plain_attachments(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        return {
            a.name: np.load(io.BytesIO(a.data), allow_pickle=False)
            for a in make_reader(f).iter_attachments()
        }


def plain_metadata(path: Path) -> dict[str, dict]:
    with open(path, "rb") as f:
        return {
            m.name: {k: _json(v) for k, v in m.metadata.items()}
            for m in make_reader(f).iter_metadata()
        }


def _json(v: str):
    try:
        return json.loads(v)
    except json.JSONDecodeError:
        return v


def plain_decisions(path: Path) -> tuple[list[dict], list[dict]]:
    """(decisions, episodes) from the per-decision topics and /episode: each decision
    with episode, step, state, action, mode, reward, next_state, terminated, learned."""
    dec: dict[tuple[int, int], dict] = defaultdict(dict)
    episodes = []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _s, ch, _m, d in reader.iter_decoded_messages(log_time_order=False):
            if ch.topic == "/state":
                dec[(d.episode, d.step)].update(episode=d.episode, step=d.step, state=d.index)
            elif ch.topic == "/action":
                dec[(d.episode, d.step)].update(action=d.index, mode=enum_name(d, "mode"))
            elif ch.topic == "/reward":
                dec[(d.episode, d.step)].update(
                    reward=d.reward,
                    next_state=d.next_state,
                    terminated=d.terminated,
                    learned=d.learned,
                )
            elif ch.topic == "/episode":
                episodes.append({"index": d.index, "outcome": enum_name(d, "outcome")})
    order = sorted(dec)
    return [dec[k] for k in order], episodes


def policy_of(q: np.ndarray) -> np.ndarray:
    """P(s) = argmax Q(s, .), lowest index on ties, computed without np.argmax."""
    return np.array([int(np.flatnonzero(row == row.max())[0]) for row in q])


# -- the lineage: train in E1 -> apply P in E2 -> relearn -----------------------------------


@pytest.fixture(scope="module")
def lineage(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("lineage")
    train, app, rel = d / "p1_e1.mcap", d / "p1_e2.mcap", d / "p2_e2.mcap"
    ts = record_training("E1", train, seed=0, trials=40, config=CFG)
    for seed in range(1, 20):  # a P that collides in E2, so that S_r is not empty
        a = record_application("E2", train, app, seed=seed, trials=30, force=True)
        if a.outcomes["COLLIDED"] >= 2:
            break
    assert a.outcomes["COLLIDED"] >= 2, "no seed gave collisions of P1 in E2"
    # the paper's rule, S_u included (the default leaves S_u out: see the test below)
    rs = relearn(app, rel, RelearnConfig(trials=40, batch=20, use_s_u=True), learn=REL_CFG, seed=2)
    dec, eps = plain_decisions(rel)
    return {
        "dir": d,
        "train": train,
        "app": app,
        "rel": rel,
        "train_summary": ts,
        "app_summary": a,
        "summary": rs,
        "att": plain_attachments(rel),
        "meta": plain_metadata(rel)["navlearn"],
        "decisions": dec,
        "episodes": eps,
    }


def test_a_writer_process_writes_the_same_relearning(lineage, tmp_path):
    from mcap.records import Attachment, Message
    from mcap.stream_reader import StreamReader

    def records(path: Path) -> list:
        with open(path, "rb") as f:
            keep = (Message, Attachment)
            return [
                (type(r).__name__, r.data) for r in StreamReader(f).records if isinstance(r, keep)
            ]

    out = tmp_path / "p2_process.mcap"
    relearn(
        lineage["app"],
        out,
        RelearnConfig(trials=40, batch=20, use_s_u=True),
        learn=REL_CFG,
        seed=2,
        writer="process",
    )
    assert records(out) == records(lineage["rel"])  # the same decisions, Q and S_r, byte for byte
    assert plain_metadata(out)["navlearn"] == lineage["meta"]


def test_the_relearning_recording_has_what_spec_5_lists(lineage):
    att, meta = lineage["att"], lineage["meta"]
    for name in (
        "q_initial.npy",
        "q_final.npy",
        "visits_initial.npy",
        "visits_final.npy",
        "relearn_states.npy",
        "unexperienced_states.npy",
    ):
        assert name in att, name
    assert meta["phase"] == "relearning"
    assert meta["world"] == "E2"
    for k in ("rs_p", "rs_c", "rs_d", "beta", "alpha", "gamma", "quantizer", "version"):
        assert k in meta, k
    assert len(lineage["episodes"]) == lineage["summary"].episodes == 40
    assert np.issubdtype(att["relearn_states.npy"].dtype, np.integer)
    assert np.issubdtype(att["unexperienced_states.npy"].dtype, np.integer)


def test_q_is_untouched_outside_s_r_and_s_u(lineage):
    att = lineage["att"]
    q0, q1 = att["q_initial.npy"], att["q_final.npy"]
    allowed = np.zeros(len(q0), dtype=bool)
    allowed[att["relearn_states.npy"]] = True
    allowed[att["unexperienced_states.npy"]] = True
    assert np.array_equal(q1[~allowed], q0[~allowed])
    assert not np.array_equal(q1, q0), "relearning changed nothing: the test is vacuous"
    assert (~allowed).sum() > 0


def test_policy_actions_are_ps_and_learning_only_in_s_r_and_s_u(lineage):
    att, dec = lineage["att"], lineage["decisions"]
    p = policy_of(att["q_initial.npy"])
    s_r = set(att["relearn_states.npy"].tolist())
    s_u = set(att["unexperienced_states.npy"].tolist())
    modes = {d["mode"] for d in dec}
    assert "POLICY" in modes and modes & {"EXPLORE", "GREEDY"}, modes
    for d in dec:
        if d["mode"] == "POLICY":
            assert d["action"] == p[d["state"]], d
            assert not d["learned"], d
        else:
            assert d["mode"] in ("EXPLORE", "GREEDY"), d
        if d["learned"]:
            assert d["state"] in s_r | s_u, d
        if d["state"] not in s_r | s_u:
            assert d["mode"] == "POLICY", d
    assert any(d["learned"] for d in dec)


def test_values_everywhere_learns_outside_s_r_but_changes_the_policy_only_in_it(lineage, tmp_path):
    # values="all": Q(s, P(s)) is updated outside S_r too (P's action still taken there),
    # the recording still replays to its q_final, and the Q handed on is the learned Q in
    # S_r and P's own Q elsewhere, so the policy changes only in S_r
    out = tmp_path / "p2_values_all.mcap"
    rs = relearn(
        lineage["app"],
        out,
        RelearnConfig(trials=40, batch=20, values_everywhere=ValuesEverywhere()),
        learn=REL_CFG,
        seed=2,
    )
    att, dec = plain_attachments(out), plain_decisions(out)[0]
    q0, q1 = att["q_initial.npy"], att["q_final.npy"]
    p = policy_of(q0)
    s_r = set(att["relearn_states.npy"].tolist())
    outside = [d for d in dec if d["state"] not in s_r]
    assert outside and all(d["mode"] == "POLICY" and d["learned"] for d in outside)
    assert all(d["action"] == p[d["state"]] for d in outside)
    mask = np.ones(len(q0), bool)
    mask[sorted(s_r)] = False
    assert not np.array_equal(q1[mask], q0[mask]), "nothing learned outside S_r"
    changed = np.argwhere(q1 != q0)
    assert all(a == p[s] for s, a in changed if s not in s_r)  # only P's actions there
    ref = reference_replay(q0, learned_transitions(dec), ALPHA, GAMMA)
    assert np.max(np.abs(ref - q1)) <= 1e-12
    rb = rebuild_faithful([out])
    assert rb.matches is True
    handed = att[rs.policy]
    assert rs.policy == "q_policy.npy"  # the relearned Q (its last evaluation) goes on
    if rs.policy != "q_initial.npy":
        assert rb.files[0]["policy_matches"] is True
        # the lineage goes on from the Q handed on: P2 applied, rebuilt after the relearning
        app2 = tmp_path / "p2_applied.mcap"
        record_application("E2", out, app2, seed=3, trials=5)
        assert np.array_equal(plain_attachments(app2)["q_initial.npy"], handed)
        assert rebuild_faithful([out, app2]).matches is True
    assert rs.policy in ("q_policy.npy", "q_best.npy", "q_initial.npy")
    assert np.array_equal(handed[mask], q0[mask])
    if rs.policy != "q_initial.npy":
        assert np.array_equal(att["q_policy.npy"][~mask], q1[~mask])
    assert plain_metadata(out)["navlearn"]["values"] == "all"
    with pytest.raises(RunFileError, match="values_everywhere.where: unknown setting"):
        resolve("relearn", overrides={"values_everywhere.where": "everywhere"})
    r = cli("relearn", lineage["app"], "-o", tmp_path / "cli.mcap", "--values-everywhere",
            "--preset", "paper-strict", "--relearn-trials", 20, "-q")  # fmt: skip
    no_traceback(r)
    assert r.exit_code == 0, r.output
    assert plain_metadata(tmp_path / "cli.mcap")["navlearn"]["values"] == "all"
    assert "--values" in one_line_error(cli("relearn", lineage["app"], "--values", "x"))


@pytest.mark.parametrize("confirm", [1, 2, 3])
def test_a_confirmed_rs_d_stops_after_that_many_evaluations_in_a_row(lineage, tmp_path, confirm):
    # RS_p = 0 and beta = 1 make RS_d = 0, which every evaluation reaches
    out = tmp_path / f"confirm{confirm}.mcap"
    rs = relearn(
        lineage["app"],
        out,
        RelearnConfig(trials=100, batch=10, beta=1.0, confirm=Confirm(confirm)),
        learn=REL_CFG,
        seed=2,
        rs_prev=0.0,
    )
    assert rs.rs_d == 0.0 and rs.reached_rs_d
    assert rs.trials == 10 * confirm and len(rs.curve) == confirm
    assert plain_metadata(out)["navlearn"]["confirm"] == confirm
    with pytest.raises(ValueError, match="confirm"):
        relearn(lineage["app"], tmp_path / "x.mcap", RelearnConfig(confirm=Confirm(0)))


def test_s_r_falls_back_to_time_outs_where_p_never_collides(lineage, tmp_path):
    # a world whose trials end after 3 sensing periods: every trial times out, so S_r
    # from collisions is empty, and fallback_on makes it from the time-outs instead
    from navlearn.sim.world import world_from_dict

    d = load_world("E2").to_dict()
    d.update(name="E2-short", time_limit=0.6)
    short = world_from_dict(d, "E2-short")
    app = tmp_path / "short.mcap"
    a = record_application(short, lineage["train"], app, seed=1, trials=10)
    assert a.outcomes["TIMEOUT"] == 10
    with pytest.raises(NothingToRelearn):
        relearn(app, tmp_path / "none.mcap", RelearnConfig(trials=20, batch=10), learn=REL_CFG)
    out = tmp_path / "fallback.mcap"
    rs = relearn(
        app,
        out,
        RelearnConfig(trials=20, batch=10, fallback=Fallback(on=("TIMEOUT",))),
        learn=REL_CFG,
    )
    eps = list(open_recording(app).episodes())
    want = set(collision_states(eps, k=3, outcomes=("TIMEOUT",)))
    assert want and rs.s_r_initial == len(want)
    assert want <= set(plain_attachments(out)["relearn_states.npy"].tolist())
    assert plain_metadata(out)["navlearn"]["s_r_from"] == ["TIMEOUT"]


def test_s_r_and_s_u_come_from_the_source_recording(lineage):
    att, app = lineage["att"], lineage["app"]
    src = plain_attachments(app)
    s_u = np.flatnonzero(src["visits_final.npy"].sum(axis=1) == 0)
    assert att["unexperienced_states.npy"].tolist() == s_u.tolist()
    eps = list(open_recording(app).episodes())
    s_r0 = set(collision_states(eps, k=3))
    assert s_r0, "no collision in the source: the test is vacuous"
    assert s_r0 <= set(att["relearn_states.npy"].tolist())
    assert lineage["summary"].s_r_initial == len(s_r0)
    assert lineage["summary"].s_r == len(att["relearn_states.npy"])
    # the states of S_r at the start and of S_u always learn, from the first trial on
    for d in lineage["decisions"]:
        if d["state"] in s_r0 or d["state"] in set(s_u.tolist()):
            assert d["learned"] and d["mode"] != "POLICY", d


def test_rates_in_the_metadata(lineage):
    meta, app = lineage["meta"], lineage["app"]
    _dec, src_eps = plain_decisions(app)
    rs_c = sum(e["outcome"] == "REACHED" for e in src_eps) / len(src_eps)
    assert meta["rs_c"] == pytest.approx(rs_c, abs=1e-12)
    assert meta["rs_p"] == pytest.approx(lineage["train_summary"].greedy_success_rate)
    assert meta["rs_p"] == pytest.approx(plain_metadata(app)["navlearn"]["rs_p"])
    assert meta["beta"] == 0.5
    assert meta["rs_d"] == pytest.approx(
        meta["rs_c"] + meta["beta"] * (meta["rs_p"] - meta["rs_c"]), abs=1e-12
    )
    s = lineage["summary"]
    assert (s.rs_p, s.rs_c, s.rs_d) == pytest.approx((meta["rs_p"], meta["rs_c"], meta["rs_d"]))


def test_relearning_starts_from_p_and_replays_to_its_q_final(lineage):
    att, app = lineage["att"], lineage["app"]
    src = plain_attachments(app)
    assert np.array_equal(att["q_initial.npy"], src["q_final.npy"])
    assert np.array_equal(att["visits_initial.npy"], src["visits_final.npy"])
    ref = reference_replay(
        att["q_initial.npy"], learned_transitions(lineage["decisions"]), ALPHA, GAMMA
    )
    assert np.max(np.abs(ref - att["q_final.npy"])) <= 1e-12
    rb = rebuild_faithful([lineage["rel"]])
    assert rb.matches is True
    assert np.max(np.abs(rb.q - att["q_final.npy"])) <= 1e-12
    assert rb.updates == sum(d["learned"] for d in lineage["decisions"]) > 0
    assert np.array_equal(rb.visits, att["visits_final.npy"])


def test_lineage_names_the_parent_and_its_sha256(lineage):
    meta, app = lineage["meta"], lineage["app"]
    assert meta["parent"] == app.name
    assert meta["parent_sha256"] == hashlib.sha256(app.read_bytes()).hexdigest()
    chain = meta.get("lineage", [])
    assert [x["file"] for x in chain] == [lineage["train"].name, app.name]
    assert chain[0]["sha256"] == hashlib.sha256(lineage["train"].read_bytes()).hexdigest()
    assert chain[-1]["phase"] == "application"


def test_relearning_does_not_write_over_a_recording(lineage):
    with pytest.raises(FileExistsError):
        relearn(lineage["app"], lineage["rel"], RelearnConfig(trials=1), learn=REL_CFG)


# -- honest cases: navlearn relearn ---------------------------------------------------------


def test_a_recording_without_collisions_has_nothing_to_relearn(lineage, tmp_path):
    # an empty field: P can reach, time out or leave the field, but never collide
    w = replace(load_world("E1"), name="E0", obstacles=(), source="")
    src = tmp_path / "empty_field.mcap"
    s = record_application(w, lineage["train"], src, seed=0, trials=3)
    assert s.outcomes["COLLIDED"] == 0
    with pytest.raises(NothingToRelearn):
        relearn(src, tmp_path / "never.mcap", RelearnConfig(trials=5), learn=REL_CFG)
    out = tmp_path / "p2.mcap"
    r = cli(
        "relearn",
        src,
        "-o",
        out,
        "--preset",
        "paper-strict",
        "--relearn-trials",
        5,
        "--json",
        "--quiet",
    )
    no_traceback(r)
    assert r.exit_code == 0, r.output + r.stderr
    j = json.loads(r.stdout)
    assert j["nothing_to_relearn"] is True
    assert "no collision" in j["reason"]
    assert not out.exists()
    r = cli("relearn", src, "-o", out, "--preset", "paper-strict", "--relearn-trials", 5, "--quiet")
    no_traceback(r)
    assert r.exit_code == 0 and "no collision" in r.output
    assert not out.exists()
    # its other failures make an S_r when asked for (--relearn-on, the paper's wording)
    failed = s.outcomes["TIMEOUT"] + s.outcomes["OUT_OF_FIELD"]
    assert failed > 0, s.outcomes
    args = [
        "--relearn-on",
        "timeout,out_of_field",
        "--preset",
        "paper-strict",
        "--relearn-trials",
        5,
        "--json",
        "--quiet",
    ]
    r = cli("relearn", src, "-o", out, *args)
    no_traceback(r)
    assert r.exit_code == 0, r.output + r.stderr
    eps = list(open_recording(src).episodes())
    expected = collision_states(eps, 3, ("TIMEOUT", "OUT_OF_FIELD"))
    assert json.loads(r.stdout)["s_r_initial"] == len(expected) > 0
    meta = open_recording(out).metadata
    assert meta["widen_on"] == ["TIMEOUT", "OUT_OF_FIELD"]


def test_a_learning_recording_is_a_one_line_error(lineage, tmp_path):
    out = tmp_path / "x.mcap"
    line = one_line_error(cli("relearn", lineage["train"], "-o", out, "--quiet"))
    assert "learning" in line
    assert not out.exists()


def test_a_foreign_mcap_is_a_one_line_error(tmp_path):
    src = tmp_path / "foreign.mcap"
    with open(src, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone else")
        sid = w.register_schema(name="chatter", encoding="jsonschema", data=b"{}")
        cid = w.register_channel(topic="/chatter", message_encoding="json", schema_id=sid)
        for i in range(3):
            w.add_message(cid, log_time=i, data=json.dumps({"i": i}).encode(), publish_time=i)
        w.finish()
    out = tmp_path / "x.mcap"
    line = one_line_error(cli("relearn", src, "-o", out, "--quiet"))
    assert "navlearn" in line
    assert not out.exists()


def test_a_missing_file_is_a_one_line_error(tmp_path):
    one_line_error(cli("relearn", tmp_path / "nope.mcap", "-o", tmp_path / "x.mcap"))


def top_level_records(path: Path) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each record after the magic (MCAP framing: op u8, len u64)."""
    data = path.read_bytes()
    out, pos = [], 8
    while pos + 9 <= len(data):
        op = data[pos]
        n = int.from_bytes(data[pos + 1 : pos + 9], "little")
        out.append((op, pos, pos + 9 + n))
        pos += 9 + n
    return out


def test_a_cut_off_application_recording_still_relearns(lineage, tmp_path):
    full = lineage["app"]
    chunks = [(s, e) for op, s, e in top_level_records(full) if op == 0x06]
    n_eps = len(list(open_recording(full).episodes()))
    # cut inside a chunk two thirds into the episodes
    s, e = chunks[(2 * len(chunks)) // 3]
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[: (s + e) // 2])
    rec = open_recording(cut)
    eps = list(rec.episodes())
    assert rec.truncated
    assert 0 < len(eps) < n_eps
    assert any(x.outcome == "COLLIDED" for x in eps), "the cut left no collision"
    out = tmp_path / "p2.mcap"
    r = cli(
        "relearn",
        cut,
        "-o",
        out,
        "--preset",
        "paper-strict",
        "--relearn-trials",
        10,
        "--seed",
        3,
        "--s-u",
        "--json",
        "--quiet",
    )
    no_traceback(r)
    assert r.exit_code == 0, r.output + r.stderr
    j = json.loads(r.stdout)
    assert j["source_truncated"] is True
    assert j["rs_c"] == pytest.approx(sum(x.reached for x in eps) / len(eps), abs=1e-12)
    assert j["s_r_initial"] == len(collision_states(eps, 3))
    meta = plain_metadata(out)["navlearn"]
    assert meta["parent_sha256"] == hashlib.sha256(cut.read_bytes()).hexdigest()
    assert meta["rs_c"] == pytest.approx(j["rs_c"])
    assert meta["rs_d"] == pytest.approx(desired_rate(meta["rs_p"], meta["rs_c"], 0.5))
    att = plain_attachments(out)
    assert np.array_equal(att["q_initial.npy"], plain_attachments(full)["q_final.npy"])
    # S_u at the start: from the initial visits plus what the salvaged episodes show
    v = np.array(plain_attachments(full)["visits_initial.npy"], dtype=np.int64)
    for x in eps:
        np.add.at(v, (x.states, x.actions), 1)
    assert att["unexperienced_states.npy"].tolist() == np.flatnonzero(v.sum(1) == 0).tolist()
    assert rebuild_faithful([out]).matches is True


# -- the policy handed on: the best evaluated Q when the last evaluation fell below it -------


def _relearn_scripted(lineage, out, monkeypatch, rates, max_trials: int) -> dict:
    """relearn in batches of 20 with every greedy evaluation's rate taken from ``rates``
    (P's own first), RS_p 0.9 so that RS_d stays out of reach."""
    import navlearn.adapt.loop as loop_module

    script = iter(rates)
    monkeypatch.setattr(loop_module, "evaluate", lambda *_a, **_k: Evaluation(next(script), 0, {}))
    try:
        return relearn(
            lineage["app"],
            out,
            RelearnConfig(trials=max_trials, batch=20),
            learn=REL_CFG,
            seed=2,
            rs_prev=0.9,
        )
    finally:
        monkeypatch.undo()


def test_an_earlier_better_evaluation_is_the_policy_handed_on(lineage, tmp_path, monkeypatch):
    from navlearn.learn.runs import load_policy

    # P itself, then after 20, 40, 60, 80 trials: the second batch is the best; RS_d not met
    out = tmp_path / "best.mcap"
    rs = _relearn_scripted(lineage, out, monkeypatch, [0.1, 0.05, 0.2, 0.04, 0.03], 80)
    assert rs.rs_d > 0.2
    assert (rs.policy, rs.policy_trials, rs.policy_episodes) == ("q_best.npy", 40, 40)
    assert rs.policy_success_rate == 0.2 and rs.final_success_rate == 0.03
    assert rs.initial_success_rate == 0.1 and rs.reached_rs_d is False
    att = plain_attachments(out)
    # q_best is the Q after the first 40 episodes: replaying them gives it
    dec, _ = plain_decisions(out)
    first = [d for d in dec if d["episode"] < 40]
    ref = reference_replay(att["q_initial.npy"], learned_transitions(first), ALPHA, GAMMA)
    assert np.max(np.abs(ref - att["q_best.npy"])) <= 1e-12
    assert not np.array_equal(att["q_best.npy"], att["q_final.npy"])  # learning went on
    # still P outside S_r and S_u
    outside = np.setdiff1d(
        np.arange(len(att["q_initial.npy"])),
        np.union1d(att["relearn_states.npy"], att["unexperienced_states.npy"]),
    )
    assert np.array_equal(att["q_best.npy"][outside], att["q_initial.npy"][outside])
    # it is what a policy load gives, and what the next phase of the lineage starts from
    pol = load_policy(out)
    assert np.array_equal(pol.q, att["q_best.npy"]) and pol.success_rate == 0.2
    nxt = tmp_path / "p2_e3.mcap"
    record_application("E3", out, nxt, seed=1, trials=5)
    assert np.array_equal(plain_attachments(nxt)["q_initial.npy"], att["q_best.npy"])
    rb = rebuild_faithful([out, nxt])
    assert rb.files[0]["matches"] is True and rb.files[0]["policy_matches"] is True
    assert np.max(np.abs(rb.q - att["q_best.npy"])) <= 1e-12


def test_p_itself_is_handed_on_when_no_evaluation_beats_it(lineage, tmp_path, monkeypatch):
    from navlearn.learn.runs import load_policy

    out = tmp_path / "p_kept.mcap"
    rs = _relearn_scripted(lineage, out, monkeypatch, [0.3, 0.1, 0.2], 40)  # P, then lower
    assert (rs.policy, rs.policy_trials, rs.policy_episodes) == ("q_initial.npy", 0, 0)
    assert rs.policy_success_rate == 0.3 and rs.trials == 40
    att = plain_attachments(out)
    assert "q_best.npy" not in att
    assert not np.array_equal(att["q_final.npy"], att["q_initial.npy"])  # it did relearn
    assert np.array_equal(load_policy(out).q, att["q_initial.npy"])
    nxt = tmp_path / "p1_again.mcap"
    record_application("E3", out, nxt, seed=1, trials=5)
    rb = rebuild_faithful([out, nxt])  # the lineage goes on from P
    assert rb.files[0]["matches"] is True and rb.files[0]["policy_matches"] is True


def test_the_policy_handed_on_is_the_best_evaluation(lineage):
    rs = lineage["summary"]
    best = max([rs.initial_success_rate] + [c["success_rate"] for c in rs.curve])
    if rs.curve[-1]["success_rate"] >= best:
        assert rs.policy == "q_final.npy" and "q_best.npy" not in lineage["att"]
    elif rs.initial_success_rate == best:
        assert rs.policy == "q_initial.npy" and "q_best.npy" not in lineage["att"]
    else:
        assert rs.policy == "q_best.npy" and "q_best.npy" in lineage["att"]
    assert rs.policy_success_rate == best


def test_by_default_relearning_stays_inside_s_r(lineage, tmp_path):
    out = tmp_path / "no_su.mcap"
    rs = relearn(lineage["app"], out, RelearnConfig(trials=40, batch=20), learn=REL_CFG, seed=2)
    att = plain_attachments(out)
    meta = plain_metadata(out)["navlearn"]
    assert rs.s_u == 0 and att["unexperienced_states.npy"].size == 0

    def value(x):
        return json.loads(x) if isinstance(x, str) else x

    assert value(meta["use_s_u"]) is False and value(meta["s_u_available"]) > 100
    s_r = set(att["relearn_states.npy"].tolist())
    dec, _ = plain_decisions(out)
    explored = {d["state"] for d in dec if d["mode"] == "EXPLORE" or d["learned"]}
    assert explored and explored <= s_r  # exploration and updates only in S_r
    outside = np.setdiff1d(np.arange(len(att["q_initial.npy"])), att["relearn_states.npy"])
    assert np.array_equal(att["q_final.npy"][outside], att["q_initial.npy"][outside])


def test_protected_states_are_never_relearned(lineage, tmp_path):
    eps = list(open_recording(lineage["app"]).episodes())
    s_r0 = sorted(collision_states(eps, k=3))
    assert len(s_r0) >= 2, "too few collision states: the test is vacuous"
    protect = set(s_r0[: len(s_r0) // 2])
    out = tmp_path / "protected.mcap"
    rs = relearn(
        lineage["app"],
        out,
        RelearnConfig(trials=60, batch=20, use_s_u=True),
        learn=REL_CFG,
        seed=2,
        protect=protect,
    )
    att = plain_attachments(out)
    s_r = set(att["relearn_states.npy"].tolist())
    assert rs.s_r_initial == len(s_r0) - len(protect)
    assert not s_r & protect and not set(att["unexperienced_states.npy"].tolist()) & protect
    dec, _ = plain_decisions(out)
    p = policy_of(att["q_initial.npy"])
    seen = [d for d in dec if d["state"] in protect]
    assert seen, "the relearning never met a protected state: the test is vacuous"
    for d in seen:  # P's action, no update
        assert d["mode"] == "POLICY" and d["action"] == p[d["state"]] and not d["learned"], d
    rows = sorted(protect)
    assert np.array_equal(att["q_final.npy"][rows], att["q_initial.npy"][rows])
    assert int(plain_metadata(out)["navlearn"]["protected"]) == len(protect)


def test_protecting_every_collision_state_leaves_nothing_to_relearn(lineage, tmp_path):
    eps = list(open_recording(lineage["app"]).episodes())
    with pytest.raises(NothingToRelearn, match="is protected: nothing to relearn"):
        relearn(
            lineage["app"],
            tmp_path / "none.mcap",
            RelearnConfig(trials=20, batch=20),
            learn=REL_CFG,
            protect=set(collision_states(eps, k=3)),
        )


def test_relearn_without_an_output_writes_beside_its_recording(lineage, tmp_path):
    """`navlearn relearn p1_e2.mcap`, the mission's command as typed: the relearning lands
    beside it as p1_e2_relearned.mcap, made from it; a second run asks for --force."""
    import shutil

    src = tmp_path / "p1_e2.mcap"
    shutil.copy(lineage["app"], src)
    r = cli("relearn", src, "--preset", "paper-strict", "--relearn-trials", 5, "--json", "--quiet")
    no_traceback(r)
    assert r.exit_code == 0, r.output
    out = tmp_path / "p1_e2_relearned.mcap"
    assert json.loads(r.stdout)["output"] == str(out)
    rec = open_recording(out)
    assert rec.phase == "relearning" and rec.metadata["parent"] == "p1_e2.mcap"
    line = one_line_error(
        cli("relearn", src, "--preset", "paper-strict", "--relearn-trials", 5, "--quiet")
    )
    assert "p1_e2_relearned.mcap exists" in line


def test_a_stuck_relearning_widens_s_r_by_every_failure(lineage, tmp_path, monkeypatch):
    """widen_stuck=2: two evaluations in a row below the best (P's 0.3) make time-outs
    (and every other failure) widen S_r from then on; without it, the same relearning never widens by them."""
    import navlearn.adapt.loop as loop_module
    from navlearn.sim.world import world_from_dict

    d = load_world("E2").to_dict()
    d.update(name="E2-short", time_limit=1.0)  # most relearning trials time out
    short = world_from_dict(d, "E2-short")

    def run(out: Path, widen_stuck: int) -> dict:
        script = iter([0.3, 0.1, 0.2, 0.1, 0.1])
        monkeypatch.setattr(
            loop_module, "evaluate", lambda *_a, **_k: Evaluation(next(script), 0, {})
        )
        try:
            return relearn(
                lineage["app"],
                out,
                RelearnConfig(trials=80, batch=20, widen=Widen(stuck=widen_stuck)),
                learn=REL_CFG,
                seed=2,
                rs_prev=0.9,
                world=short,
            )
        finally:
            monkeypatch.undo()

    stuck = run(tmp_path / "stuck.mcap", 2)
    plain = run(tmp_path / "plain.mcap", 0)
    assert stuck.stuck_at == 40 and plain.stuck_at is None
    assert plain_metadata(tmp_path / "stuck.mcap")["navlearn"]["widen_stuck"] == 2
    eps = list(open_recording(tmp_path / "stuck.mcap").episodes())
    # the widening after the evaluation at 60 took the time-outs of episodes 40..59
    timeouts = collision_states(eps[40:60], 3, ("TIMEOUT",))
    assert timeouts, "no time-out in the batch: the test shows nothing"
    s_r = set(plain_attachments(tmp_path / "stuck.mcap")["relearn_states.npy"].tolist())
    assert set(timeouts) <= s_r
    # every failure widens once stuck: leaving the field too (a room's walls)
    assert set(collision_states(eps[40:60], 3, ("TIMEOUT", "OUT_OF_FIELD"))) <= s_r
    # before it was stuck, time-outs did not widen: the same first 40 episodes, same S_r
    # growth as the relearning that never widens by them
    assert stuck.curve[:2] == plain.curve[:2]


def test_a_stalled_relearning_explores_again(lineage, tmp_path, monkeypatch):
    """explore_again=2 with epsilon decaying over 20 trials: no evaluation beats P's 0.5,
    so two evaluations after the decay ended (at 40) the schedule starts again, and again
    at 80; the episodes after a restart explore, those of the same relearning without it
    do not, and until the restart both relearnings are the same."""
    from navlearn.codes import Mode

    learn = replace(REL_CFG, epsilon_decay_trials=20)

    def run(out: Path, explore_again: int):
        _scripted(monkeypatch, {"E2": [0.5] + [0.1] * 5})
        try:
            return relearn(
                lineage["app"], out,
                RelearnConfig(trials=100, batch=20, explore_again=ExploreAgain(explore_again) if explore_again else None),
                learn=learn, seed=4, rs_prev=0.9,
            )  # fmt: skip
        finally:
            monkeypatch.undo()

    again = run(tmp_path / "again.mcap", 2)
    plain = run(tmp_path / "plain.mcap", 0)
    assert again.explore_restarts == [40, 80] and plain.explore_restarts is None
    assert plain_metadata(tmp_path / "again.mcap")["navlearn"]["explore_again"] == 2
    assert "explore_again" not in plain_metadata(tmp_path / "plain.mcap")["navlearn"]

    def explored(path: Path) -> list[int]:  # exploratory decisions per episode
        eps = open_recording(path).episodes()
        return [int(np.sum(e.modes == Mode.EXPLORE)) for e in eps]

    e_again, e_plain = explored(tmp_path / "again.mcap"), explored(tmp_path / "plain.mcap")
    assert sum(e_plain[:20]) > 0 and sum(e_plain[20:]) == 0  # epsilon is 0 from trial 20
    assert e_again[:40] == e_plain[:40]
    assert sum(e_again[40:60]) > 0 and sum(e_again[60:80]) == 0 and sum(e_again[80:]) > 0
    # the recording still rebuilds to the Q the relearning ended with
    assert rebuild_faithful([tmp_path / "again.mcap"]).matches is True
    said = cli("inspect", tmp_path / "again.mcap").output
    assert "restarts     exploration again at trials 40, 80" in said
    assert "relearned    RS_d not reached; hands on q_initial.npy (50.0% after 0 trials)" in said
    assert "restarts" not in cli("inspect", tmp_path / "plain.mcap").output


def test_each_round_of_exploration_has_its_own_consolidations(lineage, tmp_path, monkeypatch):
    """Every evaluation reaches RS_d in E2 (0.95) and drops E1 under its floor, and every
    consolidation fails: without restarts the first is tried, and the last candidate
    once more at the budget's end; with them (every 40 trials), the first candidate of
    every round is too."""
    import navlearn.adapt.extensions.consolidate as consolidate_module

    learn = replace(REL_CFG, epsilon_decay_trials=20)

    def run(out: Path, explore_again: int):
        _scripted(monkeypatch, {"E2": [0.5] + [0.95] * 10, "E1": [0.95] + [0.1] * 10})
        monkeypatch.setattr(consolidate_module, "consolidate_policy", lambda *_a, **_k: None)
        try:
            return relearn(
                lineage["app"], out,
                RelearnConfig(trials=200, batch=20, values_everywhere=ValuesEverywhere(), consolidate=Consolidate(), explore_again=ExploreAgain(explore_again) if explore_again else None),
                learn=learn, seed=4, rs_prev=0.9, judges=[("E1", 0.9)],
            )  # fmt: skip
        finally:
            monkeypatch.undo()

    plain = run(tmp_path / "plain.mcap", 0)
    again = run(tmp_path / "again.mcap", 2)
    assert plain.rs_d < 0.95 and not plain.reached_rs_d and not again.reached_rs_d
    assert [c["trials"] for c in plain.consolidations] == [20, 200]
    assert again.explore_restarts == [40, 80, 120, 160, 200]
    assert [c["trials"] for c in again.consolidations] == [20, 60, 100, 140, 180, 200]


def _scripted(monkeypatch, scripts: dict[str, list[float]]) -> None:
    """evaluate() answers from a script per world, in call order."""
    import navlearn.adapt.extensions.judges as judges_module
    import navlearn.adapt.loop as loop_module

    its = {name: iter(rates) for name, rates in scripts.items()}

    def scripted(_actions, world, *_a, **_k):
        return Evaluation(next(its[world.name]), 0, {})

    monkeypatch.setattr(loop_module, "evaluate", scripted)
    monkeypatch.setattr(judges_module, "evaluate", scripted)


def test_judges_stop_a_relearning_only_where_the_earlier_world_keeps_its_floor(
    lineage, tmp_path, monkeypatch
):
    """judges=[(E1, 0.8)]: the evaluation at 20 reaches RS_d in E2 but drops E1 to 0.5, so
    it neither stops the relearning nor ranks above P; the one at 60 does both. Without
    judges, the same E2 rates stop it at 20."""
    e2 = [0.3, 0.95, 0.4, 0.95]  # RS_d is at least 0.45 (RS_p 0.9, beta 0.5)
    _scripted(monkeypatch, {"E2": list(e2), "E1": [0.9, 0.5, 0.85, 0.82]})
    judged = relearn(
        lineage["app"],
        tmp_path / "judged.mcap",
        RelearnConfig(trials=100, batch=20),
        learn=REL_CFG,
        seed=2,
        rs_prev=0.9,
        judges=[("E1", 0.8)],
    )
    _scripted(monkeypatch, {"E2": list(e2)})
    plain = relearn(
        lineage["app"],
        tmp_path / "plain.mcap",
        RelearnConfig(trials=100, batch=20),
        learn=REL_CFG,
        seed=2,
        rs_prev=0.9,
    )
    assert 0.4 < judged.rs_d < 0.95
    assert plain.trials == 20 and plain.reached_rs_d and "judges" not in plain.to_dict()
    assert judged.trials == 60 and judged.reached_rs_d
    assert judged.policy_success_rate == 0.95 and judged.policy_trials == 60
    assert judged.judges == [{"world": "E1", "floor": 0.8, "success_rate": 0.82}]
    assert [c["judges"] for c in judged.curve] == [[0.5], [0.85], [0.82]]
    assert plain_metadata(tmp_path / "judged.mcap")["navlearn"]["judges"] == [["E1", 0.8]]
    # a relearning without judges records what it recorded before the option existed
    assert "judges" not in plain_metadata(tmp_path / "plain.mcap")["navlearn"]
    assert all("judges" not in c for c in plain.curve)


def test_judges_hand_on_the_best_policy_that_keeps_the_floors(lineage, tmp_path, monkeypatch):
    """The last evaluation beats everything in E2 but drops E1 below its floor: the
    policy handed on is the earlier one that kept it, as rebuild and load_policy read."""
    _scripted(monkeypatch, {"E2": [0.3, 0.4, 0.95], "E1": [0.9, 0.85, 0.5]})
    out = tmp_path / "judged.mcap"
    r = relearn(
        lineage["app"],
        out,
        RelearnConfig(trials=40, batch=20),
        learn=REL_CFG,
        seed=2,
        rs_prev=0.9,
        judges=[("E1", 0.8)],
    )
    assert r.final_success_rate == 0.95
    assert r.policy == "q_best.npy" and r.policy_trials == 20
    assert r.policy_success_rate == 0.4 and not r.reached_rs_d
    assert r.judges[0]["success_rate"] == 0.85
    best = plain_attachments(out)["q_best.npy"]
    assert np.array_equal(load_policy(out).q, best)


def test_a_judge_floor_outside_0_1_is_refused(lineage, tmp_path):
    with pytest.raises(ValueError, match="judge E1: floor must be in 0..1"):
        relearn(
            lineage["app"],
            tmp_path / "x.mcap",
            RelearnConfig(trials=20, batch=20),
            learn=REL_CFG,
            judges=[("E1", 1.5)],
        )
    assert not (tmp_path / "x.mcap").exists()


# -- consolidation (RelearnConfig(consolidate=Consolidate()); not the paper's method) ----------


def _fake_visits(monkeypatch, model) -> list[list[int]]:
    """evaluation_visits answered by ``model(actions, world_name)`` -> (rate, passed,
    failed); the actions of every call are kept, in order."""
    import navlearn.adapt.extensions.consolidate as consolidate_module

    calls: list[list[int]] = []

    def visits(actions, world, *_a, **_k):
        calls.append([int(a) for a in actions])
        return model(np.asarray(actions), world.name)

    monkeypatch.setattr(consolidate_module, "evaluation_visits", visits)
    return calls


def _counts(n: int, at: dict[int, int]) -> np.ndarray:
    out = np.zeros(n, np.int64)
    for s, c in at.items():
        out[s] = c
    return out


def test_consolidation_gives_back_the_states_the_judges_fail_through(monkeypatch):
    """Candidate = P with states 1-4 changed. The own world A needs 1 and 2 (and passes
    through 3); the judge world B fails through 4, 3 and 1. Scored by B's failures over
    one plus A's successes, 4 goes back first, then 3, and B keeps its floor; 1, which A
    needs, stays relearned, and 2, which no failure passes through, is never tried."""
    from types import SimpleNamespace

    from navlearn.adapt.extensions.consolidate import consolidate_policy

    def model(acts, name):
        if name == "A":
            rate = 0.9 if acts[1] == 1 and acts[2] == 1 else 0.3
            return rate, _counts(8, {1: 50, 2: 50, 3: 10}), _counts(8, {})
        rate = 0.5 + 0.2 * (acts[3] == 0) + 0.2 * (acts[4] == 0)
        fails = {1: 20, **({3: 40} if acts[3] else {}), **({4: 30} if acts[4] else {})}
        return rate, _counts(8, {}), _counts(8, fails)

    calls = _fake_visits(monkeypatch, model)
    p, cand = [0] * 8, [0, 1, 1, 1, 1, 0, 0, 0]
    a, b = SimpleNamespace(name="A"), SimpleNamespace(name="B")
    c = consolidate_policy(p, cand, a, [(b, 0.85)], 0.6, None, REL_CFG, block=1)
    assert c.reverted == (4, 3) and c.blocks == 2 and c.evaluations == 6
    assert c.rate == 0.9 and c.judges == (pytest.approx(0.9),)
    assert calls[-1] == [0, 1, 1, 0, 0, 0, 0, 0]  # the last block tried is the policy
    assert len(calls) == 6  # the candidate, then two blocks, each in A and B: no more
    # two at a time: the same two states in one block
    calls.clear()
    c2 = consolidate_policy(p, cand, a, [(b, 0.85)], 0.6, None, REL_CFG, block=2)
    assert set(c2.reverted) == {3, 4} and c2.blocks == 1 and len(calls) == 4


def test_a_block_that_drops_rs_d_or_does_not_raise_the_rank_is_not_given_back(monkeypatch):
    """B fails most through 3, but giving 3 back changes nothing in B (the rank does not
    rise), and through 1, which A needs (RS_d would fall): neither goes back, and neither
    is tried twice; 4, which B's floor needs, does."""
    from types import SimpleNamespace

    from navlearn.adapt.extensions.consolidate import consolidate_policy

    def model(acts, name):
        if name == "A":
            return (0.9 if acts[1] else 0.3), _counts(6, {1: 50}), _counts(6, {})
        fails = {3: 60, 1: 600, **({4: 10} if acts[4] else {})}  # scores 60, 11.8, 10
        return (0.9 if acts[4] == 0 else 0.5), _counts(6, {}), _counts(6, fails)

    calls = _fake_visits(monkeypatch, model)
    a, b = SimpleNamespace(name="A"), SimpleNamespace(name="B")
    cand = [0, 1, 0, 1, 1, 0]
    c = consolidate_policy([0] * 6, cand, a, [(b, 0.85)], 0.6, None, REL_CFG, block=1)
    assert c.reverted == (4,) and c.rate == 0.9 and c.rank([0.85]) == (1, 0.9)
    # the candidate (A, B); 3 (A, B: the same rank); 1 (A only: below RS_d); 4 (A, B)
    without = {s: [0 if i == s else x for i, x in enumerate(cand)] for s in (1, 3, 4)}
    assert calls == [cand, cand, without[3], without[3], without[1], without[4], without[4]]
    # nothing a failure passes through differs from P: nothing is given back
    calls.clear()
    assert consolidate_policy([0] * 6, [0, 0, 1, 0, 0, 0], a, [(b, 0.85)], 0.6, None,
                              REL_CFG) is None  # fmt: skip
    assert len(calls) == 2
    # the evaluation budget: the candidate's two, and no room for a block's two more
    calls.clear()
    assert consolidate_policy([0] * 6, cand, a, [(b, 0.85)], 0.6, None, REL_CFG,
                              evaluations=3) is None  # fmt: skip
    assert len(calls) == 2


def test_a_consolidated_policy_is_handed_on_and_rebuilds(lineage, tmp_path, monkeypatch):
    """The evaluation at 20 reaches RS_d in E2 but drops E1 below its floor; the
    consolidation gives two relearned states back to P, keeps the floor, and ends the
    relearning. The policy handed on has P's rows there and the learned ones elsewhere
    in S_r, and rebuild and the next phase of the lineage read it so."""
    import navlearn.adapt.extensions.consolidate as consolidate_module
    from navlearn.adapt.extensions.consolidate import Consolidation
    from navlearn.adapt.relearn import relearn_inputs

    _scripted(monkeypatch, {"E2": [0.3, 0.95], "E1": [0.9, 0.5]})
    s_r = sorted(relearn_inputs(lineage["app"], rs_prev=0.9).s_r)
    back = (s_r[0], s_r[-1])
    seen = []

    def fake(policy, candidate, world, judges, rs_d, *_a, **_k):
        seen.append((world.name, [(j.name, f) for j, f in judges], rs_d))
        return Consolidation(back, 0.9, (0.85,), 2, 8)

    monkeypatch.setattr(consolidate_module, "consolidate_policy", fake)
    out = tmp_path / "consolidated.mcap"
    r = relearn(
        lineage["app"],
        out,
        RelearnConfig(
            trials=100, batch=20, values_everywhere=ValuesEverywhere(), consolidate=Consolidate()
        ),
        learn=REL_CFG,
        seed=2,
        rs_prev=0.9,
        judges=[("E1", 0.8)],
    )
    monkeypatch.undo()
    assert seen == [("E2", [("E1", 0.8)], r.rs_d)]
    assert r.trials == 20 and r.reached_rs_d and r.policy == "q_best.npy"
    assert r.policy_success_rate == 0.9 and r.policy_reverted == 2
    assert r.judges == [{"world": "E1", "floor": 0.8, "success_rate": 0.85}]
    assert r.consolidations == [{"trials": 20, "from": 0.95, "from_judges": [0.5],
                                    "reverted": 2, "blocks": 2, "evaluations": 8,
                                    "success_rate": 0.9,
                                    "judges": [0.85]}]  # fmt: skip
    att = plain_attachments(out)
    assert plain_metadata(out)["navlearn"]["consolidate"] is True
    states = set(att["policy_states.npy"].tolist())
    assert not states & set(back) and set(s_r) - set(back) <= states
    q0, best = att["q_initial.npy"], att["q_best.npy"]
    assert np.array_equal(best[list(back)], q0[list(back)])
    assert not np.array_equal(best, q0)  # the other relearned rows are the learned ones
    nxt = tmp_path / "p2_e3.mcap"
    record_application("E3", out, nxt, seed=1, trials=5)
    assert np.array_equal(plain_attachments(nxt)["q_initial.npy"], best)
    rb = rebuild_faithful([out, nxt])
    assert rb.files[0]["matches"] is True and rb.files[0]["policy_matches"] is True


def test_consolidation_needs_judges_and_values_all(lineage, tmp_path):
    with pytest.raises(ValueError, match=r"consolidate: needs \[values_everywhere\]"):
        RelearnConfig(consolidate=Consolidate())
    with pytest.raises(ValueError, match="consolidate: needs judges"):
        relearn(
            lineage["app"],
            tmp_path / "x.mcap",
            RelearnConfig(
                trials=20, batch=20, values_everywhere=ValuesEverywhere(), consolidate=Consolidate()
            ),
            learn=REL_CFG,
        )
    assert not (tmp_path / "x.mcap").exists()
