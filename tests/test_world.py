"""World files: the built-in worlds, every refused file, and ``navlearn worlds``."""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path

import pytest
from click.testing import CliRunner
from conftest import cli, one_line_error

from navlearn.cli.app import main
from navlearn.sim.world import (
    BUILTIN_WORLDS,
    EARLIER_WORLDS,
    NAMED_WORLDS,
    OBJECT_RADIUS,
    ROBOT_RADIUS,
    Circle,
    World,
    WorldError,
    load_world,
    parse_world,
    world_from_dict,
)

GOOD = """\
name = "T"
description = "a test world"
time_limit = 30.0

[field]
width = 6.0
height = 5.0

[target]
x = 3.0
y = 4.5

[start]
x = [1.0, 5.0]
y = [0.4, 1.0]
heading = [45.0, 135.0]

[[obstacles]]
x = 3.0
y = 2.5

[[obstacles]]
x = 1.5
y = 3.0
radius = 0.3
"""


def test_builtin_worlds_load(builtin_worlds: dict[str, World]) -> None:
    assert tuple(builtin_worlds) == BUILTIN_WORLDS == ("E1", "E2", "E3", "E4", "E5")
    for name, w in builtin_worlds.items():
        assert w.name == name
        assert w.width > 0 and w.height > 0 and w.time_limit > 0
        assert w.description
        assert all(c.radius == OBJECT_RADIUS for c in (w.target, *w.obstacles))
        # every start pose the world can draw is a free pose
        for x, y, h in w.sample_starts(seed=0, n=200):
            assert w.pose_is_free(x, y), (name, x, y)
            assert math.radians(w.start.heading[0]) <= h <= math.radians(w.start.heading[1])


def test_builtin_worlds_differ(builtin_worlds: dict[str, World]) -> None:
    counts = {name: len(w.obstacles) for name, w in builtin_worlds.items()}
    assert len(set(counts.values())) > 1, counts  # the number of obstacles changes
    assert counts["E1"] < max(counts.values())
    layouts = {(w.target, frozenset(w.obstacles)) for w in builtin_worlds.values()}
    assert len(layouts) == len(BUILTIN_WORLDS)  # no two worlds are the same layout


def test_world_round_trips_through_a_dict(builtin_worlds: dict[str, World]) -> None:
    for w in builtin_worlds.values():
        back = world_from_dict(w.to_dict())
        for attr in ("name", "width", "height", "target", "obstacles", "start", "time_limit"):
            assert getattr(back, attr) == getattr(w, attr), attr


def test_user_world_file(write_toml: Callable[..., Path]) -> None:
    path = write_toml(GOOD)
    w = load_world(path)
    assert w.source == str(path)
    assert (w.name, w.width, w.height, w.time_limit) == ("T", 6.0, 5.0, 30.0)
    assert w.target.x == 3.0 and w.target.y == 4.5 and w.target.radius == OBJECT_RADIUS
    assert [(o.x, o.y, o.radius) for o in w.obstacles] == [(3.0, 2.5, 0.2), (1.5, 3.0, 0.3)]
    assert w.start.heading == (45.0, 135.0)
    assert load_world(str(path)).obstacles == w.obstacles


def test_pose_is_free(builtin_worlds: dict[str, World]) -> None:
    w = builtin_worlds["E1"]  # target (3, 5.3), obstacle (3, 3)
    assert w.pose_is_free(3.0, 1.0)
    touch = OBJECT_RADIUS + ROBOT_RADIUS
    assert not w.pose_is_free(3.0, 3.0 - touch)  # touching the obstacle
    assert w.pose_is_free(3.0, 3.0 - touch - 1e-9)
    assert not w.pose_is_free(3.0, 5.3 - touch + 0.01)  # touching the target
    assert not w.pose_is_free(-0.01, 1.0)
    assert not w.pose_is_free(1.0, w.height + 0.01)


def _edit(old: str, new: str) -> str:
    assert old in GOOD, old
    return GOOD.replace(old, new, 1)


def _top_level(line: str, text: str) -> str:
    """``text`` with ``line`` added among the top-level keys, before any table."""
    return text.replace("[field]", f"{line}\n\n[field]", 1)


BAD_WORLDS = {
    "unknown top-level key": (
        _edit('name = "T"\n', 'name = "T"\ncolour = "red"\n'),
        "colour",
        "unknown key",
    ),
    "unknown key in a table": (
        _edit("x = 3.0\ny = 4.5\n", "x = 3.0\ny = 4.5\nz = 1.0\n"),
        "target.z",
        "unknown key",
    ),
    "unknown key in an obstacle": (
        _edit("radius = 0.3\n", "radius = 0.3\nkind = 'can'\n"),
        "obstacles[1].kind",
        "unknown key",
    ),
    "overlapping obstacles": (
        _edit("x = 1.5\ny = 3.0\n", "x = 3.2\ny = 2.8\n"),
        "obstacles[1]",
        "overlaps obstacles[0]",
    ),
    "obstacle overlapping the target": (
        _edit("x = 3.0\ny = 2.5\n", "x = 3.1\ny = 4.2\n"),
        "obstacles[0]",
        "overlaps target",
    ),
    "start region inside an obstacle": (
        _edit("x = 3.0\ny = 2.5\n", "x = 3.0\ny = 0.9\n"),
        "start",
        "inside obstacles[0]",
    ),
    "start region next to an obstacle": (
        _edit("x = 3.0\ny = 2.5\n", "x = 3.0\ny = 1.35\n"),
        "start",
        "inside obstacles[0]",
    ),
    "start region outside the field": (
        _edit("y = [0.4, 1.0]", "y = [-0.5, 1.0]"),
        "start",
        "not inside the field",
    ),
    "target outside the field": (
        _edit("x = 3.0\ny = 4.5\n", "x = 3.0\ny = 5.5\n"),
        "target",
        "outside the 6.0 x 5.0 field",
    ),
    "target poking over the edge": (
        _edit("x = 3.0\ny = 4.5\n", "x = 5.9\ny = 4.5\n"),
        "target",
        "outside",
    ),
    "malformed TOML": (_edit("width = 6.0", "width = "), "syntax", "line"),
    "missing table": (_edit("[target]\nx = 3.0\ny = 4.5\n", ""), "target", "is missing"),
    "missing field": (_edit("width = 6.0\n", ""), "field.width", "is missing"),
    "missing field in an obstacle": (_edit("x = 1.5\n", ""), "obstacles[1].x", "is missing"),
    "non-number width": (_edit("width = 6.0", 'width = "six"'), "field.width", "must be a number"),
    "boolean coordinate": (_edit("x = 1.5", "x = true"), "obstacles[1].x", "must be a number"),
    "non-number interval": (
        _edit("x = [1.0, 5.0]", 'x = [1.0, "far"]'),
        "start.x",
        "must be a number",
    ),
    "interval of three": (_edit("x = [1.0, 5.0]", "x = [1.0, 2.0, 5.0]"), "start.x", "[low, high]"),
    "reversed interval": (
        _edit("heading = [45.0, 135.0]", "heading = [135.0, 45.0]"),
        "start.heading",
        "above high",
    ),
    "negative radius": (
        _edit("radius = 0.3", "radius = -0.3"),
        "obstacles[1].radius",
        "must be positive",
    ),
    "zero time limit": (
        _edit("time_limit = 30.0", "time_limit = 0"),
        "time_limit",
        "must be positive",
    ),
    "infinite height": (_edit("height = 5.0", "height = inf"), "field.height", "must be finite"),
    "obstacles not an array": (
        _top_level("obstacles = 3", GOOD[: GOOD.index("[[obstacles]]")]),
        "obstacles",
        "array of tables",
    ),
    "target not a table": (
        _top_level("target = 4", _edit("[target]\nx = 3.0\ny = 4.5\n", "")),
        "target",
        "must be a table",
    ),
}


@pytest.mark.parametrize("case", list(BAD_WORLDS), ids=lambda c: c.replace(" ", "-"))
def test_bad_world_files_are_refused(case: str, write_toml: Callable[..., Path]) -> None:
    text, where, problem = BAD_WORLDS[case]
    path = write_toml(text, "bad_world.toml")
    with pytest.raises(WorldError) as info:
        load_world(path)
    msg = str(info.value)
    assert msg.startswith(f"{path}: "), msg  # names the file
    assert f": {where}" in msg, msg  # names the field
    assert problem in msg, msg  # says what is wrong
    assert "\n" not in msg


def test_unknown_or_unreadable_world(tmp_path: Path) -> None:
    with pytest.raises(WorldError, match="E9: no such world"):
        load_world("E9")
    with pytest.raises(WorldError, match="no such world"):
        load_world(tmp_path / "missing.toml")
    (tmp_path / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(WorldError, match="latin1.toml: cannot read"):
        load_world(tmp_path / "latin1.toml")


def test_parse_world_names_its_source() -> None:
    with pytest.raises(WorldError, match=r"^recording\.mcap: field: is missing"):
        parse_world({"target": {"x": 1, "y": 1}, "start": {}}, "recording.mcap")


# --- navlearn worlds ----------------------------------------------------------------


def test_cli_lists_builtin_worlds(builtin_worlds: dict[str, World]) -> None:
    result = CliRunner().invoke(main, ["worlds"])
    assert result.exit_code == 0, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 + len(NAMED_WORLDS)
    listed = {**builtin_worlds, **{n: load_world(n) for n in EARLIER_WORLDS}}
    for line, (name, w) in zip(lines[1:], listed.items(), strict=True):
        assert line.split()[:2] == [name, str(len(w.obstacles))]
    as_json = json.loads(CliRunner().invoke(main, ["worlds", "--json"]).output)
    assert [(d["name"], d["obstacles"]) for d in as_json] == [
        (n, len(w.obstacles)) for n, w in listed.items()
    ]


def test_the_earlier_layouts_load_by_name() -> None:
    """E3 and E4 as they were before issue 7's recalibration: every earlier figure can
    be re-run (with --noise off) by naming them."""
    for name in EARLIER_WORLDS:
        w = load_world(name)
        assert w.name == name and "kept to re-run earlier figures" in w.description
    assert load_world("E3-guarded").target == Circle(2.3, 5.2)
    assert Circle(2.3, 4.1) in load_world("E3-guarded").obstacles
    assert load_world("E4-guarded").target == Circle(3.8, 5.2)
    assert len(load_world("E4-guarded").obstacles) == 4
    # E2 until the second calibration: its guard just in front of the target
    assert load_world("E2-near").obstacles[1] == Circle(3.0, 4.3)
    assert load_world("E2").obstacles[1] == Circle(3.0, 4.0)
    assert Circle(3.0, 4.3) in load_world("E5-centred").obstacles


def test_cli_describes_one_world(builtin_worlds: dict[str, World]) -> None:
    result = CliRunner().invoke(main, ["worlds", "E3"])
    assert result.exit_code == 0, result.output
    w = builtin_worlds["E3"]
    assert result.output.startswith("world E3:")
    assert f"obstacles  {len(w.obstacles)}" in result.output
    assert f"({w.target.x}, {w.target.y})" in result.output
    for o in w.obstacles:
        assert f"({o.x}, {o.y})" in result.output
    as_json = json.loads(CliRunner().invoke(main, ["worlds", "E3", "--json"]).output)
    assert as_json == w.to_dict()


def test_cli_describes_a_world_file(write_toml: Callable[..., Path]) -> None:
    result = CliRunner().invoke(main, ["worlds", str(write_toml(GOOD))])
    assert result.exit_code == 0, result.output
    assert result.output.startswith("world T: a test world")


@pytest.mark.parametrize(
    "case", ["non-number width", "malformed TOML", "overlapping obstacles", "missing table"]
)
def test_cli_bad_world_file_is_one_line(case: str, write_toml: Callable[..., Path]) -> None:
    text, where, problem = BAD_WORLDS[case]
    path = write_toml(text, "bad.toml")
    result = CliRunner().invoke(main, ["worlds", str(path)])
    assert result.exit_code == 1
    assert isinstance(result.exception, SystemExit)  # not an uncaught error
    assert result.stdout == ""
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"navlearn: error: {path}: {where}")
    assert problem in lines[0]
    assert "Traceback" not in result.output


def test_cli_unknown_world() -> None:
    result = CliRunner().invoke(main, ["worlds", "nowhere"])
    assert result.exit_code == 1
    assert result.stderr.strip() == (
        "navlearn: error: nowhere: no such world (built-in worlds: E1, E2, E3, E4, E5, "
        "E2-near, E3-guarded, E4-guarded, E5-centred)"
    )


@pytest.mark.parametrize(
    ("typed", "meant"),
    [("E6", "E5"), ("e2", "E2"), ("E22", "E2"), ("e3-gaurded", "E3-guarded")],
)
def test_a_mistyped_world_gets_a_suggestion(typed: str, meant: str) -> None:
    line = one_line_error(cli("worlds", typed))
    assert line.startswith(f"navlearn: error: {typed}: no such world, did you mean {meant}? ")
    with pytest.raises(WorldError, match=f"did you mean {meant}\\?"):
        load_world(typed)


def test_the_listed_worlds_are_the_named_ones_the_errors_give_and_the_package_holds() -> None:
    """One list: ``navlearn worlds``, the error for an unknown name and the files."""
    listed = [d["name"] for d in json.loads(cli("worlds", "--json").stdout)]
    assert listed == list(NAMED_WORLDS) == [*BUILTIN_WORLDS, *EARLIER_WORLDS]
    line = one_line_error(cli("worlds", "nowhere"))
    assert line.endswith(f"(built-in worlds: {', '.join(listed)})")
    files = Path(__file__).parent.parent / "navlearn" / "worlds"
    assert sorted(p.stem for p in files.glob("*.toml")) == sorted(NAMED_WORLDS)


def test_an_unknown_command_names_navlearn_once() -> None:
    line = one_line_error(cli("foo"))
    assert line == "navlearn: error: No such command 'foo'. (see navlearn --help)"
    line = one_line_error(cli("worlds", "--no-such-flag"))  # a command's error names it
    assert line.startswith("navlearn: error: navlearn worlds: No such option")
