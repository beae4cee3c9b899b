"""docs/foxglove-layout.json names only topics and fields that recordings have."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from navlearn.record import messages as m
from navlearn.replay.reader import open_recording

pytestmark = pytest.mark.slow  # an integration module: the fast subset leaves it out

LAYOUT = Path(__file__).resolve().parent.parent / "docs" / "foxglove-layout.json"
SCHEMAS = {
    m.TOPIC_CAMERA: m.Camera,
    m.TOPIC_REWARD: m.Reward,
    m.TOPIC_STATE: m.State,
    m.TOPIC_ACTION: m.Action,
    m.TOPIC_EPISODE: m.Episode,
}


def test_the_foxglove_layout_names_our_topics_and_fields(small_runs):
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    channels = set(open_recording(small_runs["train"]).scan()["channels"])
    three_d = panels["3D!navlearn"]
    assert {"/world", "/robot/pose"} <= set(three_d["topics"]) <= channels
    assert three_d["followTf"] == "world"
    paths = [p["value"] for k, v in panels.items() if k.startswith("Plot!") for p in v["paths"]]
    assert "/sensor/camera.g_x" in paths and "/reward.reward" in paths
    for path in paths:
        topic, field = path.split(".", 1)
        assert topic in channels, path
        assert field in SCHEMAS[topic].DESCRIPTOR.fields_by_name, path
    assert panels["RawMessages!episode"]["topicPath"] in channels

    def leaves(node):
        if isinstance(node, str):
            return [node]
        return leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(layout["layout"])) == sorted(panels)
