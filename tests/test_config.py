import math

import pytest

from shared.config import ConfigError, load_config


def test_embedded_defaults_load_and_are_consistent():
    cfg = load_config(environ={})
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"] and not cfg.zenoh.multicast_scouting
    knee = cfg.limits("knee_flexion")
    assert knee.position_min < 0 < knee.position_max
    assert {cfg.node_id(leg, j) for j in cfg.joints for leg in ("left", "right")} == set(range(1, 7))


def test_site_file_env_and_flags_override_in_order(tmp_path):
    site = tmp_path / "exo.toml"
    site.write_text("[rates]\ncontrol_hz = 100.0\n[joints.knee_flexion]\nposition_max_deg = 90.0\n")
    cfg = load_config(site, environ={"EXO__RATES__HEALTH_HZ": "5"})
    assert cfg.rates.control_hz == 100.0 and cfg.rates.health_hz == 5.0
    assert cfg.limits("knee_flexion").position_max == math.radians(90.0)
    assert cfg.limits("knee_flexion").position_min == math.radians(-5.0)  # untouched keys keep their default
    cfg = load_config(site, overrides={"rates.control_hz": 50.0}, environ={"EXO__RATES__CONTROL_HZ": "70"})
    assert cfg.rates.control_hz == 50.0


def test_the_site_file_is_found_in_order_explicit_env_local_user(tmp_path, monkeypatch):
    def site(folder, hz: float):
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "exo.toml").write_text(f"[rates]\ncontrol_hz = {hz}\n")
        return folder / "exo.toml"

    monkeypatch.delenv("EXO_CONFIG", raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    monkeypatch.chdir(tmp_path)
    assert load_config(environ={}).rates.control_hz == 200.0  # nothing found: the defaults
    site(tmp_path / "xdg" / "exo-hlc", 90.0)
    assert load_config(environ={}).rates.control_hz == 90.0  # the operator's own file
    site(tmp_path, 80.0)
    assert load_config(environ={}).rates.control_hz == 80.0  # ./exo.toml before it
    monkeypatch.setenv("EXO_CONFIG", str(site(tmp_path / "env", 70.0)))
    assert load_config(environ={}).rates.control_hz == 70.0
    assert load_config(site(tmp_path / "flag", 60.0), environ={}).rates.control_hz == 60.0


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"rates.control_hz": "fast"}, "rates.control_hz"),
        ({"rates.control_hz": -1.0}, "rates.control_hz"),
        ({"rates.cotrol_hz": 1.0}, "rates.cotrol_hz"),
        ({"joints.knee_flexion.position_min_deg": 120.0}, "joints.knee_flexion"),
        ({"joints.knee_flexion.node_id_left": 1}, "it is 'nodes.left_knee_flexion' now"),  # moved
        ({"can.udp_port": 4000}, "it is 'can.options.port' now"),
        ({"nodes.left_knee_flexion": 1}, "nodes.left_knee_flexion"),  # left_hip_flexion's
        ({"nodes.right_knee_flexion": 40}, "nodes.right_knee_flexion"),
        ({"nodes.left_elbow": 7}, "nodes.left_elbow"),
        ({"pilot.sex": "X"}, "pilot.sex"),
        ({"zenoh.connect": []}, "zenoh.connect"),
    ],
)
def test_invalid_config_names_the_key(overrides, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.")):
        load_config(overrides=overrides, environ={})


def test_missing_site_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no such file"):
        load_config(tmp_path / "nope.toml", environ={})
