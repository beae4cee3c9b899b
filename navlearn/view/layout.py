"""The default rerun layout (blueprint) of a view: the top view large, the time series
beside it, and one column per recording when there are several.

Only the layout: what goes under each entity path is :mod:`navlearn.view.scene` and
:mod:`navlearn.view.rerun_log`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from navlearn.view.scene import TIMELINES, entity_path

FIELD_MARGIN = 0.4  # metres shown around the field in the top views


def blueprint(
    prefixes: Sequence[str],
    names: Sequence[str] | None = None,
    fields: Sequence[tuple[float, float]] | None = None,
) -> Any:
    """The default layout: the top view large, the time series beside it; one column per
    recording when there are several. ``fields`` (width, height in metres, one per
    recording) frame the top views on the field rather than on whatever the sonar rays
    reach."""
    import rerun.blueprint as rrb  # lazy: rerun is heavy, and only a view needs it

    names = list(names or prefixes)
    fields = list(fields or [None] * len(prefixes))  # type: ignore[list-item]
    panels = [
        _panel(rrb, p, n if len(prefixes) > 1 else "", f)
        for p, n, f in zip(prefixes, names, fields, strict=True)
    ]
    root = panels[0] if len(panels) == 1 else rrb.Horizontal(*panels)
    # The side panels (sources, blueprint tree, selection) took a third of the window in
    # a browser; they stay a click away. Following, the time cursor ends at the end of
    # the data, where "all trajectories so far" shows them all.
    return rrb.Blueprint(
        root,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="sim_time", play_state="following"),
    )


def _panel(rrb: Any, prefix: str, name: str, field: tuple[float, float] | None = None) -> Any:
    """One recording's views."""
    root = entity_path(prefix) if prefix else "/"
    at = (lambda s: f"{root.rstrip('/')}/{s}") if prefix else (lambda s: f"/{s}")
    title = f"{name}: " if name else ""
    every = rrb.TimeRangeBoundary.infinite()
    upto = rrb.TimeRangeBoundary.cursor_relative()
    bounds = None
    if field is not None:  # after the y-flip the field spans [0, w] x [0, h] as well
        w, h = field
        m = FIELD_MARGIN
        bounds = rrb.VisualBounds2D(x_range=[-m, w + m], y_range=[-m, h + m])
    history = rrb.Spatial2DView(
        name=f"{title}all trajectories and collisions so far",
        origin=root,
        contents=[
            at("world"),
            at("world/field"),
            at("world/start_region"),
            at("world/start_label"),
            at("world/target"),
            at("world/obstacles"),
            at("world/trajectory"),
            at("world/collisions"),
        ],
        time_ranges=[rrb.VisibleTimeRange(t, start=every, end=upto) for t in TIMELINES],
        visual_bounds=bounds,
    )
    top = rrb.Spatial2DView(
        name=f"{title}top view", origin=root, contents=[at("world/**")], visual_bounds=bounds
    )
    # the whole recording on the x axis: a window that follows the cursor showed nothing
    # once the cursor was past the end of one of two recordings side by side
    whole = rrb.TimeAxis(view_range=rrb.TimeRange(start=every, end=every))

    def plot(label: str, origin: str, **kw: Any) -> Any:
        return rrb.TimeSeriesView(name=f"{title}{label}", origin=at(origin), axis_x=whole, **kw)

    series = [
        plot("camera", "camera"),
        plot("sonar: sensed and true", "sonar"),
        plot("state", "state", contents=[at("state"), at("relearn/**")]),
        plot("action and mode", "action"),
        plot("reward", "reward"),
        plot("episodes", "episodes"),
    ]
    extra = rrb.Tabs(
        history,
        rrb.Spatial2DView(name=f"{title}max Q per state", origin=at("q/max_q")),
        rrb.Spatial2DView(name=f"{title}greedy action per state", origin=at("q/greedy_action")),
        rrb.Spatial2DView(name=f"{title}S_r and S_u", origin=at("q/relearn_states")),
        rrb.TextLogView(name=f"{title}episode log", origin=at("episodes/log")),
        rrb.TextDocumentView(name=f"{title}info", origin=at("info")),
    )
    if name:  # side by side: one column per recording
        return rrb.Vertical(top, rrb.Tabs(*series), extra, row_shares=[3, 2, 2], name=name)
    return rrb.Horizontal(
        rrb.Vertical(top, extra, row_shares=[3, 2]),
        rrb.Vertical(*series),
        column_shares=[3, 2],
    )
