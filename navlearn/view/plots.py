"""Figures for the paper's results, drawn from recordings with matplotlib (PNG).

- :func:`plot_trajectories`: a policy's trajectories in each world, one panel per
  recording, coloured by outcome (paper Figure 6).
- :func:`plot_learning_curves`: greedy success rate against trials (a training run's
  result metadata holds its ``curve``).
- :func:`plot_table2`: success rates of policies P_i (rows) on worlds E_j (columns) as an
  annotated heat map (paper Table 2).
- :func:`plot_features`: the feature-space sweep's final success rates as grouped bars
  (paper Figure 4).

matplotlib is imported inside the functions and only through its Agg canvas (no pyplot,
no global backend switch), so importing this module is cheap and drawing never opens a
window.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from navlearn.errors import (
    PlotError,  # noqa: F401 - raised here, caught by the CLI
    RecordingError,
)
from navlearn.replay.reader import open_recording
from navlearn.sim.world import world_from_dict
from navlearn.validate import regular_file

PANEL_INCHES = 4.0  # width and height of one trajectory panel
DPI = 100
FEATURES_DPI = 110  # plot_features' resolution, as the feature sweep has always drawn it
OUTCOME_COLORS = {  # as navlearn.view.scene.OUTCOME_COLORS, as matplotlib colours
    "REACHED": "#28aa3c",
    "COLLIDED": "#dc2828",
    "TIMEOUT": "#969696",
    "OUT_OF_FIELD": "#f58c14",
}


# bounds of what a figure takes, so that no input makes it take gigabytes: Table 2 has a
# handful of policies and worlds, a learning curve a point per evaluation
MAX_TABLE_SIDE = 50
MAX_TABLE_BYTES = 1 << 20
MAX_CURVE_POINTS = 100_000


def _figure(width: float, height: float, dpi: int = DPI) -> Any:
    """A matplotlib Figure on an Agg canvas (no pyplot state)."""
    # lazy: matplotlib is heavy, and only drawing needs it
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=dpi)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, out_png: str | Path, dpi: int = DPI) -> Path:
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, format="png", dpi=dpi)
    return out


def grid_shape(n: int, max_cols: int = 3) -> tuple[int, int]:
    """(rows, columns) of a grid of ``n`` panels, at most ``max_cols`` wide."""
    cols = max(1, min(n, max_cols))
    return math.ceil(n / cols), cols


def _draw_world(ax: Any, world: Any) -> None:
    """The field, the start region, the target and the obstacles, in metres."""
    from matplotlib.patches import Circle, Rectangle  # lazy: matplotlib is heavy

    ax.add_patch(Rectangle((0, 0), world.width, world.height, fill=False, color="0.35", lw=1.0))
    s = world.start
    ax.add_patch(
        Rectangle(
            (s.x[0], s.y[0]), s.x[1] - s.x[0], s.y[1] - s.y[0], color="#4682e6", alpha=0.15, lw=0
        )
    )
    for o in world.obstacles:
        ax.add_patch(Circle((o.x, o.y), o.radius, color="0.45", zorder=3))
    t = world.target
    ax.add_patch(Circle((t.x, t.y), t.radius, color=OUTCOME_COLORS["REACHED"], zorder=3))
    ax.set_xlim(-0.1, world.width + 0.1)
    ax.set_ylim(-0.1, world.height + 0.1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_trajectories(
    recordings: Sequence[str | Path], out_png: str | Path, episodes: slice | None = None
) -> dict[str, Any]:
    """One panel per recording: its world from the metadata, every episode's path
    (decision poses, then the end pose) coloured by outcome. Returns a summary."""
    if not recordings:
        raise PlotError("plot trajectories: no recording given")
    recs = [open_recording(p) for p in recordings]
    rows, cols = grid_shape(len(recs))
    fig = _figure(PANEL_INCHES * cols, PANEL_INCHES * rows + 0.4)
    start = (episodes.start or 0) if episodes is not None else 0
    stop = episodes.stop if episodes is not None else None
    total = 0
    for k, rec in enumerate(recs):
        data = rec.world_data()
        if data is None:
            raise RecordingError(f"{rec.path}: no world_data in its metadata")
        world = world_from_dict(data, str(rec.path))
        ax = fig.add_subplot(rows, cols, k + 1)
        _draw_world(ax, world)
        counts = dict.fromkeys(OUTCOME_COLORS, 0)
        for ep in rec.episodes(sensors=True, start=start, stop=stop):
            assert ep.pose is not None  # read with its sensors
            xy = np.vstack([ep.pose[:, :2], [ep.end_pose[:2]]])
            color = OUTCOME_COLORS.get(ep.outcome, "k")
            ax.plot(xy[:, 0], xy[:, 1], color=color, lw=0.7, alpha=0.6, zorder=2)
            counts[ep.outcome] = counts.get(ep.outcome, 0) + 1
        n = sum(counts.values())
        total += n
        rate = counts["REACHED"] / n if n else 0.0
        ax.set_title(f"{rec.world}: {rec.path.stem}\n{n} episodes, success {rate:.1%}", fontsize=9)
        for name, color in OUTCOME_COLORS.items():
            ax.plot([], [], color=color, label=f"{name.lower()} {counts[name]}")
        ax.legend(loc="lower right", fontsize=6, framealpha=0.7)
    fig.tight_layout()
    _save(fig, out_png)
    return {"panels": len(recs), "episodes": total, "grid": (rows, cols)}


def curves_from_recordings(paths: Sequence[str | Path]) -> dict[str, list[dict[str, Any]]]:
    """The learning curves in recordings' results, labelled by file stem and world."""
    out: dict[str, list[dict[str, Any]]] = {}
    for p in paths:
        rec = open_recording(p)
        curve = rec.result.get("curve")
        if not curve:
            raise PlotError(
                f"{rec.path}: no learning curve in its result (only a finished training run "
                "has one)"
            )
        out[f"{rec.path.stem} ({rec.world})"] = list(curve)
    return out


def plot_learning_curves(
    curves: Mapping[str, Sequence[Mapping[str, Any]]],
    out_png: str | Path,
    target: float | None = 0.9,
) -> dict[str, Any]:
    """Greedy success rate (%) against trials, one line per label; ``target`` dashed."""
    if not curves:
        raise PlotError("plot curve: no curves")
    fig = _figure(7.0, 4.0)
    ax = fig.add_subplot(1, 1, 1)
    for label, points in curves.items():
        if len(points) > MAX_CURVE_POINTS:
            raise PlotError(f"curve {label!r}: {len(points)} points, at most {MAX_CURVE_POINTS}")
        try:
            trials = np.array([float(p["trials"]) for p in points])
            rate = np.array([float(p["success_rate"]) for p in points])
        except (KeyError, TypeError, ValueError) as exc:
            raise PlotError(
                f"curve {label!r}: points need 'trials' and 'success_rate' ({exc})"
            ) from None
        bad = ~np.isfinite(trials) | (trials < 0) | ~np.isfinite(rate) | (rate < 0) | (rate > 1)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise PlotError(
                f"curve {label!r}: point {i} (trials {trials[i]}, success_rate {rate[i]}) is "
                "not trials >= 0 and a rate in 0..1"
            )
        ax.plot(trials, 100 * rate, marker="o", ms=3, lw=1.2, label=label)
    if target is not None:
        ax.axhline(100 * target, color="0.4", ls="--", lw=0.8, label=f"RS = {target:.0%}")
    ax.set_xlabel("trials")
    ax.set_ylabel("greedy success rate (%)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, out_png)
    return {"panels": 1, "lines": len(curves)}


def load_table(path: str | Path) -> dict[str, Any]:
    """A Table 2 JSON file: {"policies": [...], "worlds": [...], "success": [[...]]}."""
    p = regular_file(path, "Table 2 (JSON)", PlotError)
    if p.stat().st_size > MAX_TABLE_BYTES:
        raise PlotError(f"{p}: over {MAX_TABLE_BYTES} bytes; not a Table 2")
    try:
        return json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise PlotError(f"{p}: not a JSON table ({exc})") from None


def _rate(v: Any, where: str) -> tuple[float, float]:
    """A cell: a rate in 0..1, None, or a mean over seeds {"mean", "std", ...}: (rate, std)."""
    std = float("nan")
    if isinstance(v, Mapping):
        std = float("nan") if v.get("std") is None else float(v["std"])
        v = v.get("mean")
    if v is None:
        return float("nan"), std
    if isinstance(v, bool) or not isinstance(v, int | float) or not 0 <= v <= 1:
        raise PlotError(f"table2: {where} = {v!r} is not a rate in 0..1")
    return float(v), std


def table_matrix(table: Mapping[str, Any]) -> tuple[list[str], list[str], np.ndarray, np.ndarray]:
    """The policies, the worlds, the success rates and their spread over seeds (NaN where
    missing), checked. Cells are rates, None, or ``{"mean", "std"}`` over seeds."""
    if not isinstance(table, Mapping):
        raise PlotError("table2: expected an object with policies, worlds and success")
    for key in ("policies", "worlds", "success"):
        if key not in table:
            raise PlotError(f"table2: missing {key!r}")
    policies = [str(x) for x in table["policies"]]
    worlds = [str(x) for x in table["worlds"]]
    if not 0 < len(policies) <= MAX_TABLE_SIDE or not 0 < len(worlds) <= MAX_TABLE_SIDE:
        raise PlotError(
            f"table2: {len(policies)} policies x {len(worlds)} worlds; a figure takes 1 to "
            f"{MAX_TABLE_SIDE} of each"
        )
    rows = table["success"]
    if not isinstance(rows, list) or len(rows) != len(policies):
        raise PlotError(f"table2: success needs {len(policies)} rows, one per policy")
    rate = np.full((len(policies), len(worlds)), np.nan)
    spread = np.full_like(rate, np.nan)
    for i, row in enumerate(rows):
        if not isinstance(row, list) or len(row) != len(worlds):
            raise PlotError(f"table2: success row {i} needs {len(worlds)} values, one per world")
        for j, v in enumerate(row):
            rate[i, j], spread[i, j] = _rate(v, f"success[{i}][{j}]")
    return policies, worlds, rate, spread


def plot_table2(table: Mapping[str, Any], out_png: str | Path) -> dict[str, Any]:
    """A heat map of success rates, policies P_i (rows) on worlds E_j (columns), in %.

    ``table`` is what ``navlearn adapt`` writes (table2.json) or ``experiment table2``
    aggregates (cells ``{"mean", "std"}``, shown as mean +- std); it may add "s_r", the
    |S_r| of each policy (None for the first), shown with it.
    """
    policies, worlds, rate, spread = table_matrix(table)
    sizes = table.get("s_r") if isinstance(table, Mapping) else None
    labels = list(policies)
    if isinstance(sizes, list) and len(sizes) == len(policies):
        labels = [_policy_label(p, s) for p, s in zip(policies, sizes, strict=True)]
    fig = _figure(1.2 * len(worlds) + 2.5, 0.6 * len(policies) + 1.5)
    ax = fig.add_subplot(1, 1, 1)
    im = ax.imshow(np.ma.masked_invalid(rate), vmin=0.0, vmax=1.0, cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(worlds)), worlds)
    ax.set_yticks(range(len(policies)), labels)
    ax.set_xlabel("world")
    ax.set_ylabel("policy")
    for i in range(len(policies)):
        for j in range(len(worlds)):
            v, sd = rate[i, j], spread[i, j]
            text = "-" if np.isnan(v) else f"{100 * v:.1f}%"
            if not np.isnan(v) and not np.isnan(sd):
                text += f"\n\u00b1{100 * sd:.1f}"
            ax.text(j, i, text, ha="center", va="center", fontsize=9, color="w" if v < 0.6 else "k")
    fig.colorbar(im, ax=ax, label="success rate")
    ax.set_title("success rate of each policy in each world")
    fig.tight_layout()
    _save(fig, out_png)
    return {"panels": 1, "rows": len(policies), "columns": len(worlds)}


def _policy_label(policy: str, size: Any) -> str:
    """``P2 (|S_r| 61)``; a mean over seeds is rounded."""
    if isinstance(size, Mapping):
        size = size.get("mean")
    if size is None:
        return policy
    return f"{policy} (|S_r| {float(size):.0f})"


def plot_features(agg: Mapping[str, Any], out_png: str | Path) -> None:
    """Bars grouped like Figure 4: a panel per image set, a group per range feature, a bar
    per direction feature (error bars: std over seeds)."""
    imgs = list(agg["by_image"])
    rngs = list(agg["by_range"])
    dirs = list(agg["by_direction"])
    idx = {
        (("+".join(s["image"])), s["range"] or "d_none", s["direction"] or "theta_none"): s
        for s in agg["spaces"]
    }
    fig = _figure(4.2 * len(imgs) + 1, 4.2, FEATURES_DPI)
    width = 0.8 / max(1, len(dirs))
    colors = ["#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#7f7f7f"]
    for k, img in enumerate(imgs):
        ax = fig.add_subplot(1, len(imgs), k + 1)
        for di, d in enumerate(dirs):
            xs, ys, es = [], [], []
            for ri, r in enumerate(rngs):
                s = idx.get((img, r, d))
                if s is None or s["final"]["mean"] is None:
                    continue
                xs.append(ri + (di - (len(dirs) - 1) / 2) * width)
                ys.append(100 * s["final"]["mean"])
                es.append(100 * (s["final"]["std"] or 0.0))
            ax.bar(xs, ys, width, yerr=es, label=d, color=colors[di % len(colors)], capsize=2)
        ax.set_xticks(range(len(rngs)), rngs, fontsize=8)
        ax.set_ylim(0, 100)
        ax.set_title("{" + img.replace("+", ", ") + "}")
        if k == 0:
            ax.set_ylabel("success rate [%]")
        ax.grid(axis="y", alpha=0.3)
    fig.axes[-1].legend(fontsize=7, title="direction", title_fontsize=7)
    fig.tight_layout()
    _save(fig, out_png, FEATURES_DPI)
