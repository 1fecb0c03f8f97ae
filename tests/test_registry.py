"""One process table (shared/processes.py, issues 21 and 36): a model service added as one row is
started by `exo up`, runnable as `exo service NAME`, re-run offline, installed as a systemd unit,
scheduled and given its keys on a secure bus, with no other file naming it."""

from __future__ import annotations

import pytest

from shared import processes, scheduling
from shared.config import load_config
from shared.processes import ProcessEntry

TOY = ProcessEntry("toy", "toy period service", ("service", "toy"), "helpers.toy_service",
                   after=("router", "bridge"), core="helpers.toy_service:ToyCore")


@pytest.fixture
def with_toy(monkeypatch):
    monkeypatch.setattr(processes, "PROCESSES", (*processes.PROCESSES, TOY))
    return load_config(environ={})


def test_a_row_is_a_process_of_exo_up_and_a_service_command(with_toy):
    from exo.cli import build_parser
    from exo.supervisor import process_specs

    specs = process_specs(with_toy, sim=True, record="x.mcap")
    assert [s.name for s in specs][-1] == "toy" and specs[-1].argv == ["service", "toy"]
    assert build_parser().parse_args(["service", "toy"]).name == "toy"


def test_a_row_is_re_run_offline_and_installed_as_a_unit(with_toy, tmp_path):
    from exo.offline import build_cores
    from exo.systemd import render_units, user_paths

    cores = build_cores(with_toy, with_toy.resolve(with_toy.models.dir))
    assert [c.name for c in cores] == ["phase", "period", "trajectory", "toy"]
    units = render_units(with_toy, user_paths(with_toy, tmp_path / "exo.toml"))
    assert "service toy" in units["exo-toy.service"] and "exo-toy.service" in units["exo.target"]
    assert "After=network.target exo-router.service exo-bridge.service" in units["exo-toy.service"]
    assert "exo-sim.service" not in units  # the simulated PCBs are no unit


def test_absent_modules_are_skipped_and_names_are_unique(monkeypatch):
    from exo.supervisor import process_specs

    ghost = ProcessEntry("ghost", "not installed", ("ghost",), "services.ghost.core")
    monkeypatch.setattr(processes, "PROCESSES", (*processes.PROCESSES, ghost))
    assert "ghost" not in [s.name for s in process_specs(load_config(environ={}), sim=True, record=None)]
    names = [p.name for p in processes.PROCESSES]
    assert len(names) == len(set(names))
    with pytest.raises(KeyError, match="no process"):
        processes.entry("nope")


def test_each_process_looks_its_scheduling_up_in_the_table():
    for p in processes.PROCESSES:
        assert scheduling.for_process(p.name) == p.scheduling


def test_scheduling_comes_with_the_table_however_the_process_starts():
    """A process not started through the `exo` command line (the table was filled only by an import
    of exo/cli.py's) ran without real-time scheduling, silently."""
    import subprocess
    import sys

    probe = "from shared.scheduling import for_process; print(for_process('bridge').realtime)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert done.stdout.strip() == "True", done.stderr


def test_each_role_on_the_secure_bus_may_put_its_rows_keys_and_no_other_rows():
    from shared import keys
    from shared.security import RULES, may_put

    rules = {r.role: r for r in RULES}
    for p in processes.PROCESSES:
        if p.name != "router":  # inside the router: no rule applies to it
            assert rules[p.name].puts == p.puts and rules[p.name].subscribes == p.subscribes
    assert may_put("phase", keys.gait_phase("left")) and not may_put("phase", keys.GAIT_PERIOD)
    assert may_put("period", keys.GAIT_PERIOD) and not may_put("period", keys.gait_phase("right"))
    assert not may_put("trajectory", keys.joint_state("left", "knee_flexion"))


def test_each_model_service_row_names_the_keys_its_core_subscribes_to_one_by_one():
    """A concrete input the role may not put is in its row's `subscribes`: else the router's log of
    the subscription reads as a refused put (acl_denied:phase:exo/gait/period, found by the secure loop)."""
    import zenoh

    for p in processes.model_services():
        covered = [zenoh.KeyExpr(k) for k in (*p.puts, *p.subscribes)]
        for key in p.core_class().inputs:
            if "*" not in key:
                assert any(c.includes(zenoh.KeyExpr(key)) for c in covered), f"{p.name}: {key} not in its row"
