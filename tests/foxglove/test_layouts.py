"""The Foxglove layouts shipped with racbotd name only channels and fields that exist.

A layout is JSON that Foxglove loads without checking it against the data: a renamed field
leaves a plot silently empty. Each topic of a 3D panel, each plot's message path and the
log panel's topic must be a channel of :func:`racbotd.foxglove.messages.channel_specs`
with that field in its schema, and every panel must be placed in the layout's tree.
"""

from __future__ import annotations

import json
from importlib import resources
from typing import Any

import pytest

from racbotd.foxglove.messages import channel_specs

LAYOUTS = {
    "layout.json": ["/racbot"],
    "team-layout.json": [f"/robot{i}" for i in range(5)],
}


def _load(name: str) -> dict[str, Any]:
    return json.loads(resources.files("racbotd.foxglove").joinpath(name).read_text())


def _placed(node: Any) -> list[str]:
    if isinstance(node, str):
        return [node]
    assert set(node) >= {"first", "second", "direction"}, node
    return _placed(node["first"]) + _placed(node["second"])


@pytest.mark.parametrize(("name", "prefixes"), list(LAYOUTS.items()))
def test_a_layout_names_existing_channels_and_fields(name, prefixes):
    layout = _load(name)
    channels = {s.topic: s for p in prefixes for s in channel_specs(p)}
    panels = layout["configById"]
    assert sorted(_placed(layout["layout"])) == sorted(panels)
    plotted = 0
    for panel_id, config in panels.items():
        kind = panel_id.split("!", 1)[0]
        if kind == "3D":
            assert config["followTf"] == "field"
            for topic in config["topics"]:
                assert topic in channels, (panel_id, topic)
        elif kind == "Plot":
            for path in config["paths"]:
                topic, _, field = path["value"].partition(".")
                assert topic in channels, (panel_id, topic)
                fields = channels[topic].message_class.DESCRIPTOR.fields_by_name
                assert field in fields, (panel_id, path["value"])
                plotted += 1
        elif kind == "RosOut":
            assert channels[config["topicToRender"]].schema_name == "foxglove.Log"
        else:
            raise AssertionError(f"{name}: a panel of unknown kind {panel_id}")
    assert plotted >= 8


def test_the_robot_layout_plots_what_the_issue_asks_for():
    values = {
        p["value"]
        for config in _load("layout.json")["configById"].values()
        for p in config.get("paths", ())
    }
    for field in ("x_e_m", "y_e_m", "h_e_rad", "wheel_speed_left_mps", "duty_left", "mass_kg"):
        assert f"/racbot/tick.{field}" in values
    assert "/racbot/tick.inertia_kgm2" in values
