"""Write docs/foxglove/kincell-layout.json, the Foxglove layout shipped with kincell, with the
SDK's own layout model (``foxglove.layouts``): ``python docs/foxglove/make_layout.py [CELL]``.

The same layout opens a recording (an MCAP segment of a campaign's ``log/``) and a live cell
(``cell daemon`` / ``cell run --live``), since both carry the same topics (docs/live.md). Topics
are ``kincell/<cell>/...``; the shipped file is for the default cell ``sim`` (give another cell's
name to write one for it). tests/test_live.py checks the file is what this script writes and that
it names only topics and frames a campaign publishes.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import foxglove.layouts as fl

OUT = Path(__file__).with_name("kincell-layout.json")
URDF_URL = "package://kincell/robot.urdf"     # cell.live.URDF_URI


def layout(cell: str = "sim") -> fl.Layout:
    def topic(suffix: str) -> str:
        return f"kincell/{cell}/{suffix}"

    def path(suffix: str, field: str) -> str:   # a message path; the topic quoted (no leading /)
        return f'"{topic(suffix)}".{field}'

    three_d = fl.ThreeDeePanel(title="cell: robot, tracker, SMRs, beam", config=fl.ThreeDeeConfig(
        follow_tf="tracker", fixed_frame="tracker", follow_mode="follow-none",
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(show_label=True, axis_size=0.15)),
        layers={"grid": fl.BaseRendererGridLayerSettings(layer_id="foxglove.Grid", frame_id="tracker", size=10,
                                                         divisions=20, order=1),
                "robot": fl.BaseRendererUrdfLayerSettings(layer_id="foxglove.Urdf", label="robot",
                                                          source_type="url", url=URDF_URL, order=2)},
        topics={topic("scene"): fl.BaseRendererSceneUpdateTopicSettings(visible=True)}))
    error = fl.PlotPanel(title="prediction error per reading (mm)", config=fl.PlotConfig(
        x_axis_val="index", show_legend=True,
        paths=[fl.PlotSeries(value=path("tracker/measurement", "prediction_error_mm"), label="|measured - predicted|",
                             enabled=True)]))
    progress = fl.PlotPanel(title="configurations done", config=fl.PlotConfig(
        show_legend=True, paths=[fl.PlotSeries(value=path("campaign/progress", "done"), label="done", enabled=True),
                                 fl.PlotSeries(value=path("campaign/progress", "total"), label="total", enabled=True)]))
    state = fl.StateTransitionsPanel(title="campaign state and events", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=path("campaign/progress", "state"), label="state"),
               fl.StateTransitionsSeries(value=path("campaign/event", "kind"), label="event")]))
    latest = fl.RawMessagesPanel(title="progress", config=fl.RawMessagesConfig(topic_path=topic("campaign/progress")))
    status = fl.ServiceCallPanel(title="daemon status", config=fl.ServiceCallConfig(
        service_name=topic("cmd/status"), request_payload="{}", button_text="status"))
    logs = fl.LogPanel(title="log", config=fl.LogConfig(topic_to_render=topic("log"), min_log_level=2))

    def split(direction: str, *items: tuple[float, object]) -> fl.SplitContainer:
        return fl.SplitContainer(direction=direction, items=[fl.SplitItem(proportion=p, content=c) for p, c in items])

    side = split("column", (1, error), (1, progress), (1, state), (1, split("row", (1, latest), (1, status))))
    return fl.Layout(content=split("column", (3, split("row", (3, three_d), (2, side))), (1, logs)))


def layout_json(cell: str = "sim") -> str:
    """The layout as the shipped file holds it (indented, so a diff shows what changed)."""
    return json.dumps(json.loads(layout(cell).to_json()), indent=2) + "\n"


if __name__ == "__main__":
    cell = sys.argv[1] if len(sys.argv) > 1 else "sim"
    out = OUT if cell == "sim" else OUT.with_name(f"kincell-layout-{cell}.json")
    out.write_text(layout_json(cell), encoding="utf-8")
    print(out)
