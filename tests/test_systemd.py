"""Rendered systemd units: every one passes `systemd-analyze verify`, ordering and notify are right."""

import shutil
import subprocess

import pytest

from exo import systemd
from shared.config import load_config

ANALYZE = shutil.which("systemd-analyze")


@pytest.mark.parametrize("user", [False, True])
def test_install_renders_units_that_verify(tmp_path, user):
    cfg = load_config(environ={})
    paths = systemd.install(cfg, tmp_path / "exo.toml", tmp_path, user=user, reload=False)
    units = {p.name: p.read_text() for p in paths if p.suffix in (".service", ".target")}
    assert set(units) == {f"exo-{n}.service" for n in ("router", "bridge", "recorder", "period", "phase",
                                                       "trajectory")} | {"exo.target"}
    for name, text in units.items():
        if name.endswith(".service"):
            assert "Type=notify" in text and "WatchdogSec=" in text and "Restart=on-failure" in text
            assert f"EXO_CONFIG={tmp_path / 'exo.toml'}" in text
            assert "AF_CAN" in text and "NoNewPrivileges=yes" in text
            assert ("User=exo" in text) is not user
    assert "After=network.target exo-router.service exo-bridge.service" in units["exo-phase.service"]
    assert "exo-bridge.service" in units["exo.target"]
    for name in ("router", "bridge", "phase", "trajectory"):  # the control path may turn real-time itself
        text = units[f"exo-{name}.service"]
        assert ("LimitRTPRIO=20" in text and "LimitRTTIME=" in text) is not user, name
        assert "CPUSchedulingPolicy" not in text  # not from exec: start-up runs in normal scheduling
    assert "LimitRTPRIO" not in units["exo-recorder.service"] + units["exo-period.service"]
    assert ("Nice=-10" in units["exo-bridge.service"]) is not user
    if ANALYZE is None:
        pytest.skip("systemd-analyze not installed: units rendered but not verified")
    for path in paths:
        if path.suffix in (".service", ".target"):
            proc = subprocess.run([ANALYZE, "verify", "--man=no", str(path)], capture_output=True, text=True)
            assert proc.returncode == 0 and "rror" not in proc.stderr, (path.name, proc.stderr)
    removed = systemd.uninstall(tmp_path, user=user, reload=False)
    assert len(removed) == 7 and not any(p.exists() for p in removed)
