"""Scenario files a careless or hostile user might write: each is refused before anything flies, with
exit status 2 and one line naming the file and the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from fastrot.cli import main

ROOT = Path(__file__).resolve().parent.parent
BASE = (ROOT / "scenarios" / "hand_launch.toml").read_text()


def mutated(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new, 1)


CASES = {
    "a phase of 1e308 s": (mutated("duration_s = 5.0", "duration_s = 1e308"), "duration_s"),
    "a phase of 1e9 s": (mutated("duration_s = 5.0", "duration_s = 1e9"), "duration_s"),
    "a recording over the cap": (mutated("duration_s = 5.0", "duration_s = 80000.0"), "max_recording_mb"),
    "a physics rate of 1 GHz": (mutated("physics_rate_hz = 400", "physics_rate_hz = 1e9"), "physics_rate_hz"),
    "true in a number array": (mutated("accel_scale_pct = [0.0, 0.0, 0.0]", "accel_scale_pct = [true, 0.0, 0.0]"),
                               "accel_scale_pct"),
    "a NaN threshold": (BASE + '\n"attitude_error_deg.max" = { max = nan }\n', "attitude_error_deg.max"),
    "an infinite margin": (BASE + '\n"attitude_error_deg.max" = { max_metric = "attitude_error_deg.max", margin = inf }\n',
                           "margin"),
    "a typo in [telemetry]": (BASE + "\n[telemetry]\nrate = { ATTITUDE = 1 }\n", "telemetry.rate"),
    "a name that is a path": (mutated('name = "hand_launch"', 'name = "../../../../tmp/x"'), "scenario.name"),
    "an aircraft that is a path": (mutated("[glider]\n", '[glider]\naircraft = "../../../../tmp/evil"\n'), "aircraft"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_bad_scenario_is_one_line_naming_the_file_and_key_and_status_2(tmp_path, capsys, case):
    text, key = CASES[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1, error
    assert str(path) in error and key in error, error
    assert not (tmp_path / "out" / "timeseries.npz").exists()


def test_a_raised_recording_cap_lets_a_long_run_load(tmp_path):
    from fastrot.scenario import load_scenario

    path = tmp_path / "long.toml"
    path.write_text(mutated("duration_s = 5.0", "duration_s = 80000.0"))
    scenario = load_scenario(path, overrides=["scenario.max_recording_mb=100000"])
    assert scenario.duration_s > 80000.0


@pytest.mark.parametrize("content, words", [
    ("[scenario]\nname = 'caf\xe9'\n".encode("latin-1"), "not UTF-8"),
    (("x = " + "{ a = " * 5000 + "1" + " }" * 5000 + "\n").encode(), "nested too deeply"),
])
def test_a_file_that_is_not_toml_is_one_line(tmp_path, capsys, content, words):
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and str(path) in error and words in error, error
    assert main(["campaign", str(path), "--out", str(tmp_path / "campaign")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and words in error, error


def _custom_fmu_scenario(tmp_path: Path, fmu_bytes: bytes) -> Path:
    (tmp_path / "Mine.fmu").write_bytes(fmu_bytes)
    path = tmp_path / "mine.toml"
    path.write_text(mutated('plant = "glider"', 'plant = "glider"\nestimator_fmu = "Mine.fmu"'))
    return path


def _fmu_without(member_filter, replace=None) -> bytes:
    """The built FMU with some members dropped, or one member's text changed."""
    import io
    import zipfile

    from fastrot.fmu import build

    buffer = io.BytesIO()
    with zipfile.ZipFile(build(2)) as source, zipfile.ZipFile(buffer, "w") as target:
        for item in source.infolist():
            if member_filter(item.filename):
                data = source.read(item.filename)
                if replace and item.filename == "modelDescription.xml":
                    data = data.replace(*replace)
                target.writestr(item, data)
    return buffer.getvalue()


@pytest.mark.parametrize("damage, words", [
    ("random bytes", "not an FMU"),
    ("an empty zip", "not an FMU"),
    ("no binaries", "no binary for this platform"),
    ("truncated", "not an FMU"),
    ("q[1] renamed", "'q[1]'"),
])
def test_a_custom_estimator_fmu_is_checked_against_the_contract_before_it_flies(tmp_path, capsys, damage, words):
    from fastrot.fmu import build

    whole = build(2).read_bytes()
    content = {
        "random bytes": bytes(range(256)) * 40,
        "an empty zip": b"PK\x05\x06" + bytes(18),
        "no binaries": _fmu_without(lambda name: not name.startswith("binaries/")),
        "truncated": whole[: len(whole) // 2],
        "q[1] renamed": _fmu_without(lambda name: True, (b'name="q[1]"', b'name="quat[1]"')),
    }[damage]
    path = _custom_fmu_scenario(tmp_path, content)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "estimator_fmu" in error and words in error, error


def test_the_built_fmu_meets_the_contract(tmp_path):
    from fastrot.fmu import build
    from fastrot.scenario import load_scenario

    path = _custom_fmu_scenario(tmp_path, build(2).read_bytes())
    assert load_scenario(path).estimator_fmu == tmp_path / "Mine.fmu"
