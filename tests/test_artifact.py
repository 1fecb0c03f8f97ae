import pytest

from shared.artifact import ModelLoadError, load_artifact, read_header, save_artifact


def test_round_trip_and_every_failure_is_a_clear_error(tmp_path):
    path = save_artifact(tmp_path / "m.pt", "period", 1, {"w": [1.0, 2.0]}, {"rmse_s": 0.05})
    payload, header = load_artifact(path, "period", 1)
    assert payload == {"w": [1.0, 2.0]} and header["meta"]["rmse_s"] == 0.05
    assert read_header(path)["kind"] == "period"
    with pytest.raises(ModelLoadError, match="missing"):
        load_artifact(tmp_path / "nope.pt", "period", 1)
    with pytest.raises(ModelLoadError, match="expected 'phase'"):
        load_artifact(path, "phase", 1)
    with pytest.raises(ModelLoadError, match="version 1, this software reads 2"):
        load_artifact(path, "period", 2)
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[:-3])
    with pytest.raises(ModelLoadError, match="corrupt or truncated"):
        load_artifact(tmp_path / "trunc.pt", "period", 1)
    (tmp_path / "junk.pt").write_bytes(b"\x00garbage")
    with pytest.raises(ModelLoadError, match="bad magic"):
        load_artifact(tmp_path / "junk.pt", "period", 1)
