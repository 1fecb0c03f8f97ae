"""The shipped Foxglove layout, `deploy/foxglove/exo-hlc.json`, built with foxglove-sdk's own layout
model (foxglove.layouts), so the file is the format the Foxglove app imports.

Its panels read the channels `exo live` serves and the recorder writes (the same topics, the same
schemas), so one layout shows a live session and an MCAP alike. docs/live.md describes each panel.
`tests/test_live.py` checks the shipped file against this builder and every message path in it
against the message contract.

    .venv/bin/python -m exo.live_layout        # rewrites deploy/foxglove/exo-hlc.json
"""

from __future__ import annotations

import json
from pathlib import Path

import foxglove.layouts as fl

from shared import keys
from shared.config import PROJECT_ROOT
from shared.processes import PROCESSES

LAYOUT_PATH = PROJECT_ROOT / "deploy" / "foxglove" / "exo-hlc.json"
SETPOINT_COLOR, STATE_COLOR, SIM_COLOR = "#1f77b4", "#ff7f0e", "#2ca02c"
# A health tab per process of the table (shared/processes.py), the control path's end first, and the supervisor.
SERVICES = (*(p.name for p in reversed(PROCESSES)), "supervisor")


def path(key: str, field: str = "") -> str:
    """A message path: the topic quoted (the keys have no leading slash), then the field."""
    return f'"{key}"' + (f".{field}" if field else "")


def _plot(title: str, series: list[fl.PlotSeries], y_label: str) -> fl.PlotPanel:
    return fl.PlotPanel(title=title, config=fl.PlotConfig(
        paths=series, show_legend=True, legend_display="floating", y_axis_label=y_label, is_synced=True,
        time_window_mode="sliding", following_view_width=10.0, playback_bar_position="right"))


def _series(value: str, label: str, color: str, dashed: bool = False) -> fl.PlotSeries:
    return fl.PlotSeries(value=value, label=label, color=color, enabled=True, timestamp_method="receiveTime",
                         line_style="dashed" if dashed else "solid")


def _split(direction: str, *panels: fl.Content) -> fl.SplitContainer:
    return fl.SplitContainer(direction=direction, items=[fl.SplitItem(content=p) for p in panels])  # type: ignore[arg-type]


def joint_panels(leg: keys.Leg, joint: keys.JointName) -> fl.SplitContainer:
    """Setpoint vs. state, position and velocity, of one joint."""
    sp, st = keys.joint_setpoint(leg, joint), keys.joint_state(leg, joint)
    name = f"{leg} {joint.replace('_', ' ')}"
    position = _plot(f"{name}: position", [_series(path(sp, "position_rad"), "setpoint", SETPOINT_COLOR),
                                           _series(path(st, "position_rad"), "state", STATE_COLOR)], "rad")
    velocity = _plot(f"{name}: velocity", [_series(path(sp, "velocity_rad_s"), "setpoint", SETPOINT_COLOR),
                                           _series(path(st, "velocity_rad_s"), "state", STATE_COLOR)], "rad/s")
    return _split("row", position, velocity)


def gait_panels() -> fl.SplitContainer:
    phases = [_plot(f"{leg} phase", [_series(path(keys.gait_phase(leg), "phase"), "estimated", SETPOINT_COLOR),
                                     _series(path(keys.sim_phase(leg), "phase"), "simulator (truth)", SIM_COLOR,
                                             dashed=True)], "fraction of the cycle")
              for leg in keys.LEGS]
    period = _plot("gait period", [_series(path(keys.GAIT_PERIOD, "period_s"), "period", SETPOINT_COLOR),
                                   _series(path(keys.GAIT_PERIOD, "prior_s"), "prior (pilot, speed)", STATE_COLOR,
                                           dashed=True)], "s")
    return _split("column", *phases, period)


def pilot_panels() -> fl.SplitContainer:
    cmd = keys.PILOT_COMMAND
    rules = [fl.IndicatorRule(raw_value="estop", operator="=", color="#d62728", label="E-STOP"),
             fl.IndicatorRule(raw_value="stop", operator="=", color="#ff7f0e", label="stop"),
             fl.IndicatorRule(raw_value="walk", operator="=", color="#2ca02c", label="walk"),
             fl.IndicatorRule(raw_value="stand", operator="=", color="#1f77b4", label="stand"),
             fl.IndicatorRule(raw_value="hold", operator="=", color="#9467bd", label="hold")]
    mode = fl.IndicatorPanel(title="pilot mode", config=fl.IndicatorConfig(
        path=path(cmd, "mode"), style="background", rules=rules, fallback_label="no command yet"))
    speed = _plot("commanded speed", [_series(path(cmd, "speed_m_s"), "speed", SETPOINT_COLOR)], "m/s")
    estop = fl.PublishPanel(title="console: e-stop (always accepted)", config=fl.PublishConfig(
        topic_name=cmd, datatype="exo.WalkCommand", button_text="E-STOP", button_color="#d62728",
        value=json.dumps({"mode": "estop"})))
    command = fl.PublishPanel(title="console: command (live.allow_commands)", config=fl.PublishConfig(
        topic_name=cmd, datatype="exo.WalkCommand", button_text="send", advanced_view=True,
        value=json.dumps({"mode": "walk", "speed_m_s": 0.6})))
    return _split("column", _split("row", mode, estop), speed, command)


def fault_panels() -> fl.SplitContainer:
    timeline = fl.StateTransitionsPanel(title="fault log", config=fl.StateTransitionsConfig(
        paths=[fl.StateTransitionsSeries(value=path(keys.FAULT, "code"), label="code", timestamp_method="receiveTime"),
               fl.StateTransitionsSeries(value=path(keys.FAULT, "severity"), label="severity",
                                         timestamp_method="receiveTime")],
        is_synced=True, show_points=True, time_window_mode="automatic"))
    latest = fl.RawMessagesPanel(title="latest fault", config=fl.RawMessagesConfig(
        topic_path=path(keys.FAULT), expansion="all"))
    return _split("column", timeline, latest)


def health_tabs() -> fl.TabContainer:
    return fl.TabContainer(tabs=[fl.TabItem(title=s, content=fl.TablePanel(
        title=f"health: {s}", config=fl.TableConfig(topic_path=path(keys.health(s))))) for s in SERVICES])


def build() -> fl.Layout:
    joints = {leg: _split("column", *(joint_panels(leg, j) for j in keys.JOINTS)) for leg in keys.LEGS}
    overview = _split("row", gait_panels(), _split("column", pilot_panels(), fault_panels()))
    return fl.Layout(content=fl.TabContainer(tabs=[
        fl.TabItem(title="overview", content=overview),
        fl.TabItem(title="left leg", content=joints["left"]),
        fl.TabItem(title="right leg", content=joints["right"]),
        fl.TabItem(title="health", content=health_tabs()),
    ]))


def render() -> str:
    """The layout file's text: the SDK's JSON, indented for review."""
    return json.dumps(json.loads(build().to_json()), indent=2) + "\n"


def write(dest: Path = LAYOUT_PATH) -> Path:
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(render())
    return dest


if __name__ == "__main__":
    print(write())
