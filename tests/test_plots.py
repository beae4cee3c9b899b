"""The figures: valid PNGs of the expected size and panel count, and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import cli, one_line_error

from navlearn.cli.app import main
from navlearn.learn.learner import LearnConfig
from navlearn.learn.runs import record_application, record_training
from navlearn.replay.reader import open_recording
from navlearn.view import plots

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
TABLE = {
    "policies": ["P1", "P2", "P3"],
    "worlds": ["E1", "E2", "E3", "E4"],
    "success": [[0.909, 0.61, None, None], [0.9, 0.92, 0.4, None], [0.88, 0.9, 0.91, 0.5]],
    "s_r": [None, 61, 75],
}


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("plots")
    train = d / "p1_e1.mcap"
    record_training(
        world="E1", out=train, trials=30, config=LearnConfig(eval_every=15, eval_trials=10)
    )
    app = d / "p1_e2.mcap"
    record_application("E2", train, app, trials=10)
    return {"train": train, "app": app}


def read_png(path: Path) -> np.ndarray:
    """The PNG's pixels, after checking its signature; matplotlib must read it back."""
    import matplotlib.image as mpimg  # lazy: matplotlib is heavy

    assert path.read_bytes()[:8] == PNG_SIGNATURE
    return mpimg.imread(path)


def test_grid_shape() -> None:
    assert plots.grid_shape(1) == (1, 1)
    assert plots.grid_shape(2) == (1, 2)
    assert plots.grid_shape(5) == (2, 3)


@pytest.mark.parametrize("n", [1, 2, 4])
def test_trajectories_one_panel_per_recording(
    runs: dict[str, Path], tmp_path: Path, n: int
) -> None:
    paths = [runs["train"], runs["app"], runs["train"], runs["app"]][:n]
    out = tmp_path / "fig6.png"
    s = plots.plot_trajectories(paths, out)
    rows, cols = plots.grid_shape(n)
    assert s["panels"] == n and s["grid"] == (rows, cols)
    assert s["episodes"] == sum(len(list(open_recording(p).episodes())) for p in paths)
    img = read_png(out)
    h, w = img.shape[:2]
    assert w == round(plots.PANEL_INCHES * cols * plots.DPI)
    assert h == round((plots.PANEL_INCHES * rows + 0.4) * plots.DPI)


def test_trajectories_of_some_episodes(runs: dict[str, Path], tmp_path: Path) -> None:
    s = plots.plot_trajectories([runs["train"]], tmp_path / "some.png", episodes=slice(2, 7))
    assert s["episodes"] == 5
    read_png(tmp_path / "some.png")


def test_learning_curves(runs: dict[str, Path], tmp_path: Path) -> None:
    curves = plots.curves_from_recordings([runs["train"]])
    (label,) = curves
    assert "p1_e1" in label and curves[label] == open_recording(runs["train"]).result["curve"]
    curves["by hand"] = [{"trials": 10, "success_rate": 0.2}, {"trials": 30, "success_rate": 0.8}]
    s = plots.plot_learning_curves(curves, tmp_path / "curve.png")
    assert s == {"panels": 1, "lines": 2}
    assert read_png(tmp_path / "curve.png").shape[:2] == (400, 700)


def test_learning_curves_refuse(runs: dict[str, Path], tmp_path: Path) -> None:
    with pytest.raises(plots.PlotError, match="no learning curve"):
        plots.curves_from_recordings([runs["app"]])
    with pytest.raises(plots.PlotError, match="success_rate"):
        plots.plot_learning_curves({"x": [{"trials": 1}]}, tmp_path / "c.png")
    with pytest.raises(plots.PlotError, match="no curves"):
        plots.plot_learning_curves({}, tmp_path / "c.png")


def test_table2_heat_map(tmp_path: Path) -> None:
    policies, worlds, rate, _ = plots.table_matrix(TABLE)
    assert rate.shape == (3, 4) and np.isnan(rate[0, 2]) and rate[2, 3] == 0.5
    s = plots.plot_table2(TABLE, tmp_path / "t2.png")
    assert s == {"panels": 1, "rows": 3, "columns": 4}
    h, w = read_png(tmp_path / "t2.png").shape[:2]
    assert (h, w) == (round((0.6 * 3 + 1.5) * 100), round((1.2 * 4 + 2.5) * 100))


def test_table2_of_means_over_seeds(tmp_path: Path) -> None:
    cell = {"n": 3, "mean": 0.8, "std": 0.05, "min": 0.75, "max": 0.85}
    empty = {"n": 0, "mean": None, "std": None, "min": None, "max": None}
    table = {
        "policies": ["P1", "P2"],
        "worlds": ["E1", "E2"],
        "success": [[cell, empty], [cell, cell]],
        "s_r": [None, {"n": 3, "mean": 60.7, "std": 4.0}],
    }
    _, _, rate, spread = plots.table_matrix(table)
    assert rate[0, 0] == 0.8 and np.isnan(rate[0, 1]) and spread[1, 1] == 0.05
    assert plots._policy_label("P2", table["s_r"][1]) == "P2 (|S_r| 61)"
    assert plots.plot_table2(table, tmp_path / "m.png")["rows"] == 2
    read_png(tmp_path / "m.png")


@pytest.mark.parametrize(
    "table, message",
    [
        ({"policies": ["P1"], "worlds": ["E1"]}, "missing 'success'"),
        ({"policies": ["P1"], "worlds": ["E1"], "success": [[0.5], [0.2]]}, "1 rows"),
        ({"policies": ["P1"], "worlds": ["E1", "E2"], "success": [[0.5]]}, "2 values"),
        ({"policies": ["P1"], "worlds": ["E1"], "success": [[90.9]]}, "not a rate"),
        ({"policies": ["P1"], "worlds": ["E1"], "success": [["x"]]}, "not a rate"),
        ([1, 2], "expected an object"),
    ],
)
def test_table2_refuses(table: object, message: str, tmp_path: Path) -> None:
    with pytest.raises(plots.PlotError, match=message):
        plots.plot_table2(table, tmp_path / "t.png")  # type: ignore[arg-type]
    assert not (tmp_path / "t.png").exists()


def test_cli_plots(runs: dict[str, Path], tmp_path: Path) -> None:
    cli = CliRunner()
    fig = tmp_path / "fig6.png"
    res = cli.invoke(
        main, ["plot", "trajectories", str(runs["train"]), str(runs["app"]), "-o", str(fig)]
    )
    assert res.exit_code == 0, res.output
    assert "2 panels" in res.output
    read_png(fig)
    res = cli.invoke(main, ["plot", "curve", str(runs["train"]), "-o", str(tmp_path / "c.png")])
    assert res.exit_code == 0, res.output
    read_png(tmp_path / "c.png")
    table = tmp_path / "table2.json"
    table.write_text(json.dumps(TABLE))
    res = cli.invoke(main, ["plot", "table2", str(table), "-o", str(tmp_path / "t2.png")])
    assert res.exit_code == 0 and "3 policies x 4 worlds" in res.output
    read_png(tmp_path / "t2.png")


@pytest.mark.parametrize(
    "args, message",
    [
        (["plot", "curve", "{app}", "-o", "{out}"], "no learning curve"),
        (["plot", "table2", "{bad}", "-o", "{out}"], "not a JSON table"),
        (["plot", "table2", "/nonexistent/t.json", "-o", "{out}"], "no such file"),
        (["plot", "trajectories", "/nonexistent/r.mcap", "-o", "{out}"], "no such file"),
        (["plot", "trajectories", "{app}", "--episodes", "4:1", "-o", "{out}"], "--episodes"),
    ],
)
def test_cli_plot_errors_are_one_line(
    runs: dict[str, Path], tmp_path: Path, args: list[str], message: str
) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    out = tmp_path / "o.png"
    args = [a.format(app=runs["app"], bad=bad, out=out) for a in args]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1
    assert message in res.output and len(res.output.strip().splitlines()) == 1
    assert not out.exists()


def test_inputs_a_figure_cannot_take_are_refused_in_one_line(tmp_path):
    """Bounded inputs: a huge Table 2 (it once grew to 24 GB) and curves with NaN,
    infinite, negative or out-of-range figures are refused, nothing is drawn."""
    import json

    from navlearn.view.plots import MAX_TABLE_SIDE, PlotError, plot_learning_curves, table_matrix

    n = MAX_TABLE_SIDE + 1
    big = {"policies": [f"P{i}" for i in range(n)], "worlds": ["E1"], "success": [[0.5]] * n}
    with pytest.raises(PlotError, match=f"{n} policies x 1 worlds"):
        table_matrix(big)
    f = tmp_path / "big.json"
    f.write_text(json.dumps(big))
    assert "a figure takes 1 to" in one_line_error(
        cli("plot", "table2", f, "-o", tmp_path / "b.png")
    )
    for bad in (float("nan"), float("inf"), -0.1, 1.5):
        with pytest.raises(PlotError, match="not trials >= 0 and a rate in 0..1"):
            plot_learning_curves({"a": [{"trials": 1, "success_rate": bad}]}, tmp_path / "c.png")
    with pytest.raises(PlotError, match="not trials >= 0"):
        plot_learning_curves({"a": [{"trials": -5, "success_rate": 0.5}]}, tmp_path / "c.png")
    assert not list(tmp_path.glob("*.png"))
