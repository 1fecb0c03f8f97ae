"""A fourth model service is one folder and one row of the process table (issue 36).

In a copy of the tree, a trivial cadence service (steps per minute from the gait period, its own
message type) gets its package and a row in shared/processes.py; no other file is edited. Then every
layer that reads the table has it: `exo up --sim --secure` starts it and the router lets it put its
key and nothing else, the recorder writes its channel with its schema and keeps it under load,
`exo status` expects it, `exo systemd print` renders its unit, `exo replay --offline` re-runs and
compares it, the Foxglove layout has its health tab.
"""

from __future__ import annotations

import compileall
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from conftest import PROJECT_ROOT, set_args
from helpers.can_rig import free_udp_port

CADENCE_KEY = "exo/gait/cadence"
MESSAGES = '''\
"""The cadence service's own message."""

from typing import ClassVar

from shared.messages import Delivery, Finite, Message


class Cadence(Message):
    delivery: ClassVar[Delivery] = "event"
    steps_per_min: Finite
'''
CORE = '''\
"""A trivial model service: the cadence the gait period implies (two steps per cycle)."""

from shared import keys


class CadenceCore:
    name = "cadence"
    inputs = (keys.GAIT_PERIOD,)
    tick_hz = None

    def __init__(self, cfg, model_dir=None) -> None:
        self.sent = 0

    def handle(self, key, msg, t_ns):
        self.sent += 1
        return [("exo/gait/cadence", {"steps_per_min": 120.0 / msg.period_s})]

    def tick(self, t_ns):
        return []

    def health(self):
        return {"counters": {"cadences": self.sent}}
'''
ROW = '''\
    ProcessEntry("cadence", "cadence service", ("service", "cadence"), "services.cadence.core",
                 after=("router", "period"), core="services.cadence.core:CadenceCore", trained=False,
                 outputs=(Output("exo/gait/cadence", "services.cadence.messages:Cadence",
                                 compared=Comparison("steps_per_min", "mae", "MAE cadence (steps/min)")),),
                 subscribes=(keys.GAIT_PERIOD,)),
'''
TRAJECTORY_ROW = '    ProcessEntry("trajectory",'


def tracked_tree(to: Path) -> Path:
    """The checkout's tracked files (the shipped models included), byte for byte."""
    listed = subprocess.run(["git", "ls-files", "-z"], cwd=PROJECT_ROOT, capture_output=True, check=True).stdout
    for name in filter(None, listed.decode().split("\0")):
        source, target = PROJECT_ROOT / name, to / name
        if source.is_file():
            target.parent.mkdir(parents=True, exist_ok=True)
            target.write_bytes(source.read_bytes())
    return to


def add_cadence_service(tree: Path) -> None:
    package = tree / "services" / "cadence"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "messages.py").write_text(MESSAGES)
    (package / "core.py").write_text(CORE)
    table = tree / "shared" / "processes.py"
    text = table.read_text()
    assert text.count(TRAJECTORY_ROW) == 1
    table.write_text(text.replace(TRAJECTORY_ROW, ROW + TRAJECTORY_ROW))  # the trajectory stays last


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> Path:
    tree = tracked_tree(tmp_path_factory.mktemp("tree"))
    add_cadence_service(tree)
    compileall.compile_dir(tree, quiet=1)  # as `make bytecode`: every process would compile it again
    return tree


def exo_in(tree: Path, *args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "exo", *args], cwd=tree, env=tree_env(tree), capture_output=True,
                          text=True, timeout=timeout, **kw)


def tree_env(tree: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(tree)}  # the copy, not the checkout the venv points at


def python_in(tree: Path, code: str) -> str:
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=tree, env=tree_env(tree),
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_the_copy_is_what_runs(tree):
    out = python_in(tree, "import shared.processes as p; print(p.__file__); print(p.entry('cadence').name)")
    assert out.splitlines() == [str(tree / "shared" / "processes.py"), "cadence"]


def test_its_role_may_put_exactly_its_key_and_the_recorder_keeps_it(tree):
    got = json.loads(python_in(tree, """
        import json
        from recorder.queue import is_kept
        from shared.messages import message_type
        from shared.security import ROLES, access_control
        rules = {r["id"]: r["key_exprs"] for r in access_control()["rules"]}
        print(json.dumps({"puts": rules.get("cadence-put"), "roles": list(ROLES), "kept": is_kept("exo/gait/cadence"),
                          "type": message_type("exo/gait/cadence").__name__}))
    """))
    assert "cadence" in got["roles"] and got["kept"] and got["type"] == "Cadence"
    assert sorted(got["puts"]) == sorted(["exo/health/cadence", "exo/fault", CADENCE_KEY]), got["puts"]


def test_its_unit_and_its_health_tab_are_rendered(tree):
    units = exo_in(tree, "systemd", "print")
    assert units.returncode == 0, units.stderr[-2000:]
    assert "exo-cadence.service" in units.stdout and "service cadence" in units.stdout
    done = subprocess.run([sys.executable, "-m", "exo.live_layout"], cwd=tree, env=tree_env(tree),
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "exo/health/cadence" in (tree / "deploy" / "foxglove" / "exo-hlc.json").read_text()


@pytest.mark.slow
def test_a_secure_loop_starts_records_expects_and_replays_it(tree, overrides, tmp_path):
    from recorder.reader import read_all

    certs = tmp_path / "pki"
    made = exo_in(tree, "certs", "init", str(certs), timeout=120)
    assert made.returncode == 0, made.stderr[-2000:]
    settings = {**overrides, "security.enabled": True, "security.dir": str(certs), "live.enabled": False,
                "can.options.port": free_udp_port(), "rates.health_hz": 4.0}
    rec = tmp_path / "cadence.mcap"
    up = subprocess.Popen([sys.executable, "-m", "exo", *set_args(settings), "up", "--sim", "--secure",
                           "--duration", "25", "--record", str(rec)],
                          cwd=tree, env=tree_env(tree), stderr=subprocess.PIPE, text=True)
    try:
        from helpers.stderr_log import StderrLog

        log = StderrLog(up)
        log.wait_for("all processes alive", timeout_s=180)
        assert 'event="process alive" process=cadence' in log.text
        status = exo_in(tree, *set_args(settings), "status", "--window", "1.5", "--json", timeout=60)
        got = json.loads(status.stdout)
        assert "cadence" in got["expected"] and "cadence" not in got["missing"], got
        up.wait(timeout=120)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    assert up.returncode == 0, log.finish()[-3000:]
    messages, _meta = read_all(rec)[:2]
    cadences = [json.loads(m.data) for m in messages if m.key == CADENCE_KEY]
    assert len(cadences) > 5 and all(80 < c["steps_per_min"] < 160 for c in cadences), cadences[:3]
    assert not [m for m in messages if m.key.startswith("exo/health/router") and b"acl_denied:cadence" in m.data]

    out = tmp_path / "offline.mcap"
    replayed = exo_in(tree, *set_args(settings), "replay", str(rec), "--offline", "--out", str(out),
                      "--json", str(tmp_path / "offline.json"), timeout=300)
    assert replayed.returncode == 0, replayed.stderr[-3000:]
    report = json.loads((tmp_path / "offline.json").read_text())
    (cadence,) = [k for k in report["keys"] if k["key"] == CADENCE_KEY]
    assert cadence["metric"] == "MAE cadence (steps/min)" and cadence["scored"] > 5, cadence
    assert cadence["difference"] < 5.0, cadence
