"""One process table (exo/registry.py, issue 21): a model service added as one row is started by
`exo up`, runnable as `exo service NAME`, re-run offline, installed as a systemd unit and scheduled,
with no other file naming it."""

from __future__ import annotations

import pytest

from exo import registry
from exo.registry import ProcessEntry
from shared import scheduling
from shared.config import load_config

TOY = ProcessEntry("toy", "toy period service", ("service", "toy"), "helpers.toy_service",
                   after=("router", "bridge"), core="helpers.toy_service:ToyCore")


@pytest.fixture
def with_toy(monkeypatch):
    monkeypatch.setattr(registry, "PROCESSES", (*registry.PROCESSES, TOY))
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
    monkeypatch.setattr(registry, "PROCESSES", (*registry.PROCESSES, ghost))
    assert "ghost" not in [s.name for s in process_specs(load_config(environ={}), sim=True, record=None)]
    names = [p.name for p in registry.PROCESSES]
    assert len(names) == len(set(names))
    with pytest.raises(KeyError, match="no process"):
        registry.entry("nope")


def test_each_process_looks_its_scheduling_up_in_the_table():
    for p in registry.PROCESSES:
        assert scheduling.for_process(p.name) == p.scheduling
