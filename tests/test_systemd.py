"""`exo systemd install`: the install tree, its units (`systemd-analyze verify`), uninstall by manifest,
and (slow, root) the installed units booted under the system's real systemd in a private namespace."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import subprocess
import time
import tomllib
import uuid
from pathlib import Path

import pytest
from conftest import free_port, overrides_for_port, wait_for
from helpers.booted_systemd import BootedSystemd, unavailable_reason

from exo import systemd
from shared import processes
from shared.config import PROJECT_ROOT, load_config

ANALYZE = shutil.which("systemd-analyze")
SERVICES = ("router", "bridge", "recorder", "live", "period", "phase", "trajectory")


def quiet(*_: object) -> None:
    pass


def install_tree(prefix: Path, **overrides: object) -> systemd.Layout:
    port = free_port()
    cfg = load_config(overrides={**overrides_for_port(port), **overrides}, environ={})
    return systemd.install(cfg, prefix, reuse_env=True, reload=False, log=quiet)


@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> systemd.Layout:
    return install_tree(tmp_path_factory.mktemp("prefix"))


def unit_texts(layout: systemd.Layout) -> dict[str, str]:
    return {n: (layout.units / n).read_text() for n in systemd.unit_names()}


def test_units_of_the_install(tree):
    units = unit_texts(tree)
    for name, text in units.items():
        if not name.endswith(".service"):
            continue
        assert "Type=notify" in text and "WatchdogSec=" in text and "Restart=on-failure" in text
        assert f"ExecStart={tree.exo} " in text and f"WorkingDirectory={tree.state}\n" in text
        assert f"EXO_CONFIG={tree.config}\n" in text and f"ReadWritePaths=-{tree.state}\n" in text
        assert "User=exo" in text and "UMask=0002" in text and "StateDirectory" not in text
        assert str(PROJECT_ROOT) not in text  # nothing of the checkout
    assert "After=network.target exo-router.service exo-bridge.service" in units["exo-phase.service"]
    assert "exo-bridge.service" in units["exo.target"] and "WantedBy=multi-user.target" in units["exo.target"]
    for name in ("router", "bridge", "phase", "trajectory"):  # the control path may turn real-time itself
        assert "LimitRTPRIO=20" in units[f"exo-{name}.service"] and "LimitRTTIME=" in units[f"exo-{name}.service"]
    assert "LimitRTPRIO" not in units["exo-recorder.service"] + units["exo-period.service"]
    assert "Nice=-10" in units["exo-bridge.service"]


def test_every_path_of_every_unit_exists(tree):
    for name, text in unit_texts(tree).items():
        for line in text.splitlines():
            for path in re.findall(r"(?<![\w-])(/[\w./-]+)", line.split("=", 1)[-1]):
                assert Path(path).exists(), (name, line)


@pytest.mark.skipif(ANALYZE is None, reason="systemd-analyze not installed (deploy/system-packages.sh)")
def test_installed_units_verify(tree):
    for name in systemd.unit_names():
        proc = subprocess.run([ANALYZE, "verify", "--man=no", str(tree.units / name)], capture_output=True, text=True)
        assert proc.returncode == 0 and "rror" not in proc.stderr, (name, proc.stderr)


def test_installed_venv_is_self_contained(tree):
    """The installed `exo` runs the wheel in the venv, not the checkout, from any directory."""
    probe = "import exo, shared.config as c; print(exo.__file__); print(c.PROJECT_ROOT)"
    out = subprocess.run([str(tree.venv / "bin" / "python"), "-c", probe], capture_output=True, text=True,
                         cwd="/", check=True).stdout.split()
    assert all(Path(p).is_relative_to(tree.venv) for p in out), out
    for name in ("phase.pt", "period.joblib", "trajectory.pt"):
        assert (tree.models / name).read_bytes() == (PROJECT_ROOT / "models" / name).read_bytes()


def test_site_config_marks_the_deployment_keys(tree):
    text = tree.config.read_text()
    data = tomllib.loads(text)
    assert data["models"]["dir"] == str(tree.models) and data["record"]["dir"] == str(tree.recordings)
    assert data["pilot"]["state_file"] == str(tree.pilot_state)
    assert data["can"]["interface"] == "virtual" and text.count("# SET") >= 2 and 'channel "can0"' in text
    cfg = load_config(tree.config, environ={})
    assert cfg.model_path("phase") == tree.models / "phase.pt"


def test_operator_exo_shares_the_services_state(tree, tmp_path):
    """The installed `exo` (usr/local/bin) saves the pilot profile where the services read it."""
    from shared.node import Node

    env = {k: v for k, v in os.environ.items() if not k.startswith("EXO")} | {"HOME": str(tmp_path)}
    with Node("router", load_config(tree.config, environ={}), mode="router"):  # on the install's endpoint
        proc = subprocess.run([str(tree.wrapper), "pilot", "profile", "--age", "41", "--sex", "F", "--height",
                               "1.68", "--mass", "60", "--wait", "0.2"], capture_output=True, text=True, env=env,
                              cwd="/", timeout=60)
    assert proc.returncode == 0 and f"saved to {tree.pilot_state}" in proc.stdout, proc.stdout + proc.stderr
    assert tomllib.loads(tree.pilot_state.read_text())["profile"]["age_years"] == 41.0
    assert not (tmp_path / ".local").exists()
    show = subprocess.run([str(tree.wrapper), "pilot", "show"], capture_output=True, text=True, env=env, cwd="/")
    assert f"profile ({tree.pilot_state})" in show.stdout, show.stdout
    tree.pilot_state.unlink()


def test_state_dir_and_user_declared(tree, tmp_path):
    assert tree.state.is_dir() and tree.recordings.is_dir()
    assert oct(tree.state.stat().st_mode & 0o7777) == "0o2775"
    assert f"d {tree.state} 2775 exo exo -" in tree.tmpfiles.read_text()
    if shutil.which("systemd-sysusers") is None:
        pytest.skip("systemd-sysusers not installed")
    root = tmp_path / "sysroot"
    (root / "etc").mkdir(parents=True)
    for name in ("passwd", "group"):
        shutil.copyfile(f"/etc/{name}", root / "etc" / name)
    subprocess.run(["systemd-sysusers", f"--root={root}", str(tree.sysusers)], check=True, capture_output=True)
    passwd = (root / "etc" / "passwd").read_text()
    assert re.search(rf"^exo:x:\d+:\d+:exo-hlc controller:{tree.state}:", passwd, re.MULTILINE), passwd
    assert re.search(r"^dialout:x:\d+:.*\bexo\b", (root / "etc" / "group").read_text(), re.MULTILINE)
    proc = subprocess.run(["systemd-tmpfiles", f"--root={root}", "--create", str(tree.tmpfiles)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert (root / str(tree.recordings).lstrip("/")).is_dir()


def test_reinstall_keeps_the_config_and_uninstall_removes_exactly_the_install(tmp_path):
    prefix = tmp_path / "root"
    (prefix / "etc").mkdir(parents=True)
    (prefix / "etc" / "hostname").write_text("exo\n")  # the system's own: never touched
    before = {p for p in prefix.rglob("*")}
    layout = install_tree(prefix)
    made = {p for p in prefix.rglob("*")} - before
    assert layout.config in made and layout.exo in made and layout.manifest in made
    layout.config.write_text(layout.config.read_text().replace('interface = "virtual"', 'interface = "socketcan"'))
    install_tree(prefix)  # a re-install (an update) keeps the operator's config
    assert 'interface = "socketcan"' in layout.config.read_text()
    (layout.recordings / "exo-1.mcap").write_bytes(b"run")  # what the services made stays
    kept: list[str] = []
    removed = systemd.uninstall(prefix, reload=False, log=kept.append)
    left = {p for p in prefix.rglob("*")}
    assert left - before == {layout.config, layout.config.parent, layout.state, layout.recordings,
                             layout.recordings / "exo-1.mcap", *layout.state.parents} - {*prefix.parents, prefix}
    assert (prefix / "etc" / "hostname").read_text() == "exo\n"
    assert any("edited since install" in k for k in kept) and any("not empty" in k for k in kept)
    assert layout.venv in removed and not layout.root.exists() and not layout.units.exists()
    with pytest.raises(systemd.InstallError, match="no manifest"):
        systemd.uninstall(prefix, reload=False, log=quiet)


@pytest.mark.parametrize("edit", [False, True])
def test_uninstall_of_an_untouched_install_leaves_nothing(tmp_path, edit):
    prefix = tmp_path / "root"
    layout = install_tree(prefix)
    if edit:
        (layout.units / "exo-bridge.service").write_text("# edited\n")  # units are rendered: removed anyway
    systemd.uninstall(prefix, reload=False, log=quiet)
    assert not prefix.exists()


@pytest.mark.parametrize("user", [True])
def test_user_units_verify(tmp_path, user):
    cfg = load_config(environ={})
    config = tmp_path / "exo.toml"
    paths = systemd.install_user(cfg, config, tmp_path / "units", reload=False)
    assert config in paths and load_config(config, environ={})  # the units' EXO_CONFIG exists
    units = {p.name: p.read_text() for p in paths if p.suffix in (".service", ".target")}
    assert len(units) == len(processes.units()) + 1 and "WantedBy=default.target" in units["exo.target"]
    for text in units.values():
        assert "User=exo" not in text and "LimitRTPRIO" not in text
    if ANALYZE is not None:
        for p in paths:
            if p.suffix in (".service", ".target"):
                proc = subprocess.run([ANALYZE, "verify", "--man=no", str(p)], capture_output=True, text=True)
                assert proc.returncode == 0 and "rror" not in proc.stderr, (p.name, proc.stderr)
    assert len(systemd.uninstall_user(tmp_path / "units", reload=False)) == len(processes.units()) + 1


# ---------------------------------------------------------------------- real systemd (slow, root only)


def _health_seen(cfg) -> tuple[dict[str, object], object]:
    from shared import keys
    from shared.node import Node

    seen: dict[str, object] = {}
    node = Node("tester", cfg)
    node.subscribe(keys.ALL_HEALTH, lambda m, _k: seen.__setitem__(m.service, m))
    return seen, node


@pytest.mark.slow
@pytest.mark.skipif(unavailable_reason() is not None, reason=f"real systemd: {unavailable_reason()}")
def test_installed_units_run_under_systemd():
    # PrivateTmp= gives each unit its own /tmp: the install must lie outside it, as /opt does.
    prefix = PROJECT_ROOT / "out" / f"systemd-boot-{uuid.uuid4().hex[:8]}"
    stack = contextlib.ExitStack()
    try:
        layout = install_tree(prefix)
        cfg = load_config(layout.config, environ={})
        with BootedSystemd(layout, prefix / "namespace") as sd:
            units = [systemd.unit_file(s) for s in SERVICES]
            ok = wait_for(lambda: all(sd.show(u, "ActiveState")["ActiveState"] == "active" for u in units), 60)
            assert ok, {u: (sd.show(u, "ActiveState", "Result"), sd.log(u)) for u in units}
            seen, node = _health_seen(cfg)  # the router is up: it is Type=notify, active once listening
            stack.enter_context(node)
            assert wait_for(lambda: set(SERVICES) <= set(seen), 30), (sorted(seen), [sd.log(u) for u in units])
            assert sd.show("exo.target", "ActiveState")["ActiveState"] == "active"
            assert list(layout.recordings.glob("exo-*.mcap")), "the recorder writes to the state directory"

            # A killed service is restarted by systemd, and is on the bus again.
            before = sd.show("exo-phase.service", "MainPID")["MainPID"]
            assert sd.run_in("kill", "-9", before).returncode == 0
            killed_at = time.monotonic()
            assert wait_for(lambda: sd.show("exo-phase.service", "NRestarts")["NRestarts"] == "1", 20)
            assert wait_for(lambda: sd.show("exo-phase.service", "ActiveState")["ActiveState"] == "active", 30)
            seen.pop("phase", None)
            assert wait_for(lambda: "phase" in seen and seen["phase"].uptime_s < time.monotonic() - killed_at + 1, 20)

            # Stopping the target stops every process, each cleanly (systemctl waits for the target's job
            # only: the services' stop jobs, propagated by PartOf=, end after it, the router last).
            proc = sd.systemctl("stop", "exo.target")
            assert proc.returncode == 0, proc.stderr
            assert wait_for(lambda: all(sd.show(u, "ActiveState")["ActiveState"] == "inactive" for u in units), 30), {
                u: (sd.show(u, "ActiveState", "Result"), sd.log(u)[-1500:]) for u in units}
            for u in units:
                state = sd.show(u, "ActiveState", "Result", "MainPID")
                assert state == {"ActiveState": "inactive", "Result": "success", "MainPID": "0"}, (u, state,
                                                                                                    sd.log(u))
            ps = sd.run_in("sh", "-c", "cat /proc/[0-9]*/comm").stdout.split()  # every process of the namespace
            assert not any(name.startswith(("exo", "python")) for name in ps), ps
    finally:
        stack.close()
        shutil.rmtree(prefix, ignore_errors=True)
