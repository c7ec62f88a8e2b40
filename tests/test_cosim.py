"""The co-simulation loop and the run folder: order of operations, replay through fmpy, and that a
run which ends early (ground impact, an exception, Ctrl-C) still leaves its data and says why."""

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from fastrot import cosim
from fastrot.cli import main
from fastrot.metrics import attitude_error_deg
from fastrot.runner import SENSOR_CSV_COLUMNS, run_scenario
from fastrot.scenario import ScenarioError, load_scenario
from fastrot.telemetry import DEFAULT_EPOCH_UNIX_S
from test_fmu_behaviour import fmpy_simulate, quaternions

TURNTABLE = """
[scenario]
name = "short_spin"
plant = "turntable"
seed = 5
imu_rate_hz = 200
physics_rate_hz = 200
controller_rate_hz = 40

[turntable]
speed_profile = [{ time_s = 0.0, rpm = 0.0 }, { time_s = 1.0, rpm = 0.0 }, { time_s = 2.0, rpm = 45.0 }]

[sensors]
gyro_scale_pct = [0.0, 0.0, 2.0]

[estimator]
kiYaw = 0.02

[shadows]
dcm_2010 = { dizzyProof = false, variableGain = false, gyroCalibration = false, rotationUpdate = 0, magLatencyCompensation = false, magLevelFromAccel = false, gpsAiding = false }

[[phases]]
name = "rest"
duration_s = 1.0

[[phases]]
name = "spin"
duration_s = 4.0
fast_rotation = true

[thresholds]
"attitude_error_deg.max" = { max = 20.0 }
"max_body_rate_dps" = { min = 250.0 }
"""

GLIDER = """
[scenario]
name = "into_the_ground"
plant = "glider"
seed = 6
imu_rate_hz = 200
physics_rate_hz = 400
controller_rate_hz = 40

[glider]
initial = { altitude_m = 12.0, airspeed_mps = 14.0, flight_path_deg = -20.0, pitch_deg = -20.0 }

[[phases]]
name = "dive"
duration_s = 30.0
mode = "manual"
stick = [0.0, -0.3, 0.0]
"""


def scenario_file(tmp_path, text, name="s.toml"):
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


@pytest.fixture(scope="module")
def turntable_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run")
    scenario = load_scenario(scenario_file(folder, TURNTABLE))
    metrics = run_scenario(scenario, folder / "out", show_progress=False)
    return scenario, folder / "out", metrics


def test_run_folder_has_every_file_and_metrics_key(turntable_run):
    _, out, metrics = turntable_run
    for name in ("metrics.json", "timeseries.npz", "sensors.csv", "telemetry.tlog", "summary.md", "scenario.toml",
                 "attitude_error.png", "gyro_gains.png"):
        assert (out / name).is_file(), name
    on_disk = json.loads((out / "metrics.json").read_text())
    for key in ("status", "sim_time_s", "wall_time_s", "realtime_factor", "max_body_rate_dps", "attitude_error_deg",
                "dizziness_deg", "gyro_gain", "stabilization", "shadows", "thresholds", "passed"):
        assert key in on_disk, key
    assert on_disk["status"] == "completed"
    assert set(on_disk["attitude_error_deg"]["by_phase"]) == {"rest", "spin"}
    assert set(on_disk["shadows"]) == {"dcm_2010"}
    assert on_disk["gyro_gain"]["truth"][2] == pytest.approx(1 / 1.02)
    assert on_disk["passed"] is True
    assert metrics["max_body_rate_dps"] == pytest.approx(270.0, rel=0.01)


def test_estimate_rows_stand_for_the_row_time(turntable_run):
    """Row k's estimate is the output of the doStep that consumed sample k-1 (FMI: it stands for
    t_k); compared with the truth of the same row it is much closer than with the row before."""
    _, out, _ = turntable_run
    series = np.load(out / "timeseries.npz")
    spinning = series["time"] > 3.0
    same_row = attitude_error_deg(series["est_dcm"][1:], series["truth_dcm"][1:])[spinning[1:]]
    previous_row = attitude_error_deg(series["est_dcm"][1:], series["truth_dcm"][:-1])[spinning[1:]]
    # 270°/s at 200 Hz is 1.35° per step
    assert np.median(previous_row) - np.median(same_row) > 1.0


def test_sensor_csv_replays_through_fmpy_to_the_same_estimate(turntable_run):
    scenario, out, _ = turntable_run
    header = (out / "sensors.csv").read_text().splitlines()[0].split(",")
    assert header == SENSOR_CSV_COLUMNS
    from fastrot import fmu

    series = np.load(out / "timeseries.npz")
    rows = 400
    h = 1.0 / scenario.imu_rate_hz
    start_values = [str(v) for name, value in scenario.estimator.items() for v in (name, value)]
    table = fmpy_simulate(fmu.build(2), out / "sensors.csv", out / "replay.csv", h, rows - 1,
                          ["q[1]", "q[2]", "q[3]", "q[4]"], "--start-values", *start_values)
    replayed = quaternions(table)
    np.testing.assert_allclose(replayed[1:rows], series["est_q"][1:rows], rtol=0, atol=1e-9)


def test_ground_impact_ends_the_run_with_its_data(tmp_path):
    scenario = load_scenario(scenario_file(tmp_path, GLIDER))
    metrics = run_scenario(scenario, tmp_path / "out", show_progress=False)
    assert metrics["status"] == "ground_impact"
    assert metrics["passed"] is False
    series = np.load(tmp_path / "out" / "timeseries.npz")
    assert 0.5 < series["time"][-1] < 5.0
    assert series["truth_height_agl"][-1] < 3.0


@pytest.mark.parametrize("failure, status", [(RuntimeError("boom"), "error"), (KeyboardInterrupt(), "interrupted")])
def test_exception_or_ctrl_c_still_writes_the_run(tmp_path, monkeypatch, failure, status):
    from fastrot import turntable

    original = turntable.Turntable.advance

    def failing_advance(self, time_s):
        if time_s >= 2.0:
            raise failure
        return original(self, time_s)

    monkeypatch.setattr(turntable.Turntable, "advance", failing_advance)
    scenario = load_scenario(scenario_file(tmp_path, TURNTABLE))
    metrics = run_scenario(scenario, tmp_path / "out", show_progress=False)
    assert metrics["status"] == status
    assert "t = 2.000 s" in metrics["status_reason"]
    assert status != "interrupted" or "interrupted (Ctrl-C)" in metrics["status_reason"]
    series = np.load(tmp_path / "out" / "timeseries.npz")
    assert series["time"][-1] == pytest.approx(1.995)
    assert (tmp_path / "out" / "telemetry.tlog").stat().st_size > 0


def test_ctrl_c_after_the_flight_leaves_its_data_and_a_status(tmp_path, monkeypatch, capsys):
    """Ctrl-C while the metrics are computed (the flight is over): the run folder keeps the flight,
    metrics.json says why it has no metrics, and the CLI ends with one line and status 130."""
    from fastrot import runner

    def interrupted(*arguments):
        raise KeyboardInterrupt()

    monkeypatch.setattr(runner, "compute_metrics", interrupted)
    path = scenario_file(tmp_path, TURNTABLE)
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 130
    assert capsys.readouterr().err.strip().startswith("fastrot: interrupted (Ctrl-C)")
    recorded = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert recorded["status"] == "interrupted" and "after the flight (completed" in recorded["status_reason"]
    assert recorded["passed"] is False and recorded["sim_time_s"] > 0
    assert np.load(tmp_path / "out" / "timeseries.npz")["time"][-1] == pytest.approx(recorded["sim_time_s"], abs=0.01)


def test_a_shadow_that_refuses_a_step_ends_the_run_there(tmp_path, monkeypatch):
    """The shadows step on a thread of their own; a step one of them refuses still ends the run,
    with a reason naming it, and no row after it (here every step is refused: h < 0)."""
    from fastrot.estimator import BackgroundBank

    original = BackgroundBank.start
    monkeypatch.setattr(BackgroundBank, "start", lambda self, samples, mags, fixes, h: original(self, samples, mags, fixes, -h))
    result = cosim.simulate(load_scenario(scenario_file(tmp_path, TURNTABLE)))
    assert result.status == "error"
    assert "EstimatorError" in result.reason and "'dcm_2010'" in result.reason and "failed" in result.reason
    assert result.steps == 0


def test_cli_names_the_file_and_key_of_a_bad_scenario(tmp_path, capsys):
    path = scenario_file(tmp_path, TURNTABLE.replace("[sensors]", "[sensors]\ngyro_scale_percent = [1, 2, 3]"))
    assert main(["run", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert str(path) in error and "gyro_scale_percent" in error and "Traceback" not in error


@pytest.mark.parametrize(
    "arguments, named",
    [
        (["run", "SCENARIO", "--mavlink", "tcp:127.0.0.1:1"], "tcp:127.0.0.1:1"),
        (["run", "SCENARIO", "--mavlink", "udpout:127.0.0.1:14550", "--speed", "0"], "speed"),
        (["run", "SCENARIO", "--set", "telemetry.rates={ATTITUDE=-1}"], "ATTITUDE"),
        (["replay", "NOWHERE", "--mavlink", "udpout:127.0.0.1:14550"], "NOWHERE"),
        (["suite", "NOWHERE.toml"], "NOWHERE.toml"),
    ],
)
def test_cli_bad_arguments_get_one_line_and_status_2(tmp_path, capsys, arguments, named):
    path = scenario_file(tmp_path, TURNTABLE)
    arguments = [str(path) if a == "SCENARIO" else str(tmp_path / a) if a.startswith("NOWHERE") else a
                 for a in arguments]
    if arguments[0] == "run":
        arguments += ["--out", str(tmp_path / "out")]
    assert main(arguments) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and named in error and "Traceback" not in error


def test_cli_run_with_overrides_and_exit_status(tmp_path, capsys):
    path = scenario_file(tmp_path, TURNTABLE)
    assert main(["run", str(path), "--out", str(tmp_path / "a"), "--set", "scenario.name=renamed", "--seed", "9"]) == 0
    assert "renamed" in capsys.readouterr().out
    recorded = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert recorded["overrides"] == ["scenario.name=renamed"] and recorded["seed"] == 9
    # an impossible threshold fails the run: exit status 1
    assert main(["run", str(path), "--out", str(tmp_path / "b"), "--set", "thresholds.max_body_rate_dps={min=1e6}"]) == 1


def test_suite_runs_in_parallel_and_writes_junit(tmp_path, capsys):
    good = scenario_file(tmp_path, TURNTABLE, "good.toml")
    bad = scenario_file(tmp_path, TURNTABLE.replace("min = 250.0", "min = 1e6").replace("short_spin", "too_fast"),
                        "bad.toml")
    junit = tmp_path / "suite.xml"
    status = main(["suite", str(good), str(bad), "--out", str(tmp_path / "runs"), "--junit", str(junit), "--jobs", "2"])
    assert status == 1
    printed = capsys.readouterr().out
    assert "1 passed, 1 failed" in printed and "max_body_rate_dps" in printed
    xml = junit.read_text()
    assert 'tests="2" failures="1"' in xml and "too_fast" in xml
    assert (tmp_path / "runs" / "good" / "metrics.json").is_file()


def test_phase_ends_on_its_condition(tmp_path):
    scenario = load_scenario(scenario_file(tmp_path, TURNTABLE))
    scenario.phases[1].duration_s = 10.0
    scenario.phases[1].until_signal = "body_rate_dps"
    scenario.phases[1].until_above = 100.0
    result = cosim.simulate(scenario, with_shadows=False)
    # the platter passes 100°/s at 1 + 100/270 s; the condition is checked on controller ticks (40 Hz)
    assert result.series["time"][-1] == pytest.approx(1.0 + 100.0 / 270.0, abs=0.03)
    assert result.status == "completed"


def test_cli_streams_live_and_replays_a_real_run(turntable_run, tmp_path):
    """`fastrot run … --mavlink` and `fastrot replay` end to end, against a pymavlink listener."""
    from test_telemetry import Collector

    scenario, out, _ = turntable_run
    collector = Collector()
    try:
        assert main(["run", str(scenario.path), "--out", str(tmp_path / "live"), "--mavlink", collector.url,
                     "--speed", "50"]) == 0
    finally:
        live = collector.stop()
    attitudes = [m for m in live if m.get_type() == "ATTITUDE"]
    assert len(attitudes) >= 45  # 5 s at the 10 Hz live default
    series = np.load(tmp_path / "live" / "timeseries.npz")
    for attitude in attitudes[1:]:
        row = int(np.argmin(np.abs(series["time"] - attitude.time_boot_ms / 1000.0)))
        np.testing.assert_allclose([attitude.roll, attitude.pitch, attitude.yaw], series["est_euler"][row], atol=1e-5)

    collector = Collector()
    try:
        assert main(["replay", str(out), "--mavlink", collector.url, "--speed", "50"]) == 0
    finally:
        replayed = collector.stop()
    assert any(m.get_type() == "HEARTBEAT" for m in replayed)
    assert len([m for m in replayed if m.get_type() == "ATTITUDE"]) == len(attitudes)


def test_run_tlog_reads_back_with_mavlogdump_and_matches_the_run(turntable_run):
    _, out, _ = turntable_run
    mavlogdump = shutil.which("mavlogdump.py")
    command = [mavlogdump] if mavlogdump else [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    completed = subprocess.run([*command, "--types", "ATTITUDE,AHRS2", "--format", "json", str(out / "telemetry.tlog")],
                               capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    records = [json.loads(line) for line in completed.stdout.splitlines() if line.startswith("{")]
    series = np.load(out / "timeseries.npz")
    # the estimate, and the shadow (stepped on a thread of its own) that AHRS2 carries
    for kind, column in (("ATTITUDE", "est_euler"), ("AHRS2", "shadow__dcm_2010__euler")):
        chosen = [record for record in records if record["meta"]["type"] == kind]
        assert len(chosen) == pytest.approx(50 * series["time"][-1], abs=2)  # 50 Hz log default
        for record in chosen[1:]:
            data, time_s = record["data"], record["meta"]["timestamp"] - DEFAULT_EPOCH_UNIX_S  # the tlog's stamp
            row = int(np.argmin(np.abs(series["time"] - time_s)))
            np.testing.assert_allclose([data["roll"], data["pitch"], data["yaw"]], series[column][row], atol=1e-5)


@pytest.mark.parametrize("signal_name", ["SIGINT", "SIGTERM"])
def test_a_killed_run_leaves_its_data(tmp_path, signal_name):
    """Ctrl-C (SIGINT) or `kill` (SIGTERM) part-way through `fastrot run` still writes the folder."""
    import signal
    import time

    long_spin = TURNTABLE.replace("duration_s = 4.0", "duration_s = 3000.0")
    path = scenario_file(tmp_path, long_spin)
    out = tmp_path / "out"
    # a test run started in the background inherits SIGINT as ignored: give the run Ctrl-C back
    process = subprocess.Popen([sys.executable, "-m", "fastrot.cli", "run", str(path), "--out", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 60
        while not (out / "telemetry.tlog").exists() or (out / "telemetry.tlog").stat().st_size < 10_000:
            assert time.monotonic() < deadline and process.poll() is None, "the run did not get going"
            time.sleep(0.1)
        process.send_signal(getattr(signal, signal_name))
        process.communicate(timeout=60)
    finally:
        process.kill()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"] == "interrupted"
    assert metrics["passed"] is False
    series = np.load(out / "timeseries.npz")
    assert 0.0 < series["time"][-1] < 3000.0
    assert (out / "summary.md").is_file()


@pytest.mark.parametrize("text", [TURNTABLE, GLIDER], ids=["turntable", "glider"])
def test_same_scenario_and_seed_give_bit_identical_runs(tmp_path, text):
    """docs/conventions.md: the same scenario file and seed give bit-identical outputs."""
    scenario = load_scenario(scenario_file(tmp_path, text))
    first, second = cosim.simulate(scenario), cosim.simulate(scenario)
    assert first.series.keys() == second.series.keys()
    for key in first.series:
        assert np.array_equal(first.series[key], second.series[key]), key
    reseeded = cosim.simulate(load_scenario(scenario.path, seed=scenario.seed + 1))
    assert not np.array_equal(first.series["sensor_gyro"], reseeded.series["sensor_gyro"])


GLIDE_AND_ROLL = """
[scenario]
name = "glide_and_roll"
plant = "glider"
seed = 7
imu_rate_hz = 200
physics_rate_hz = 400
controller_rate_hz = 40

[glider]
initial = { altitude_m = 300.0, airspeed_mps = 14.0 }

[shadows]
no_gyro_calibration = { gyroCalibration = false }

[[phases]]
name = "glide"
duration_s = 4.0

[[phases]]
name = "roll"
duration_s = 4.0
mode = "manual"
stick = [0.8, 0.0, 0.0]
fast_rotation = true

[[phases]]
name = "recover"
duration_s = 5.0
mode = "recover"
"""


def _signal_values(series, signal: str) -> np.ndarray:
    """A phase condition's signal at every recorded row, from the recorded truth."""
    dcm = series["truth_dcm"]
    values = {
        "airspeed_mps": lambda: series["truth_airspeed"],
        "altitude_m": lambda: series["truth_altitude"],
        "height_agl_m": lambda: series["truth_height_agl"],
        "body_rate_dps": lambda: np.degrees(np.linalg.norm(series["truth_body_rate"], axis=1)),
        "roll_deg": lambda: np.degrees(np.arctan2(dcm[:, 2, 1], dcm[:, 2, 2])),
        "pitch_deg": lambda: np.degrees(-np.arcsin(np.clip(dcm[:, 2, 0], -1.0, 1.0))),
    }
    return values[signal]()


@pytest.mark.parametrize("signal", ["airspeed_mps", "altitude_m", "height_agl_m", "body_rate_dps", "roll_deg",
                                    "pitch_deg"])
def test_the_phase_clock_ends_a_phase_at_the_first_tick_its_condition_holds(tmp_path, signal):
    """The roll phase, ending on `signal` passing halfway between its values at the phase's first
    and last ticks: the next phase starts at the first controller tick (40 Hz) where the truth
    sampled there passes it, as the run without the condition recorded it."""
    scenario = load_scenario(scenario_file(tmp_path, GLIDE_AND_ROLL))
    scenario.plant_config["initial"]["terrain_elevation_m"] = 120.0  # height above ground is not altitude
    free = cosim.simulate(scenario, with_shadows=False).series
    ticks = np.flatnonzero((free["phase_index"] == 1) & (np.arange(free["time"].size) % 5 == 0))
    values = _signal_values(free, signal)[ticks]
    threshold = 0.5 * (values[0] + values[-1])
    rising = values[-1] > values[0]
    scenario.phases[1].until_signal = signal
    scenario.phases[1].until_above, scenario.phases[1].until_below = (threshold, None) if rising else (None, threshold)
    ended = cosim.simulate(scenario, with_shadows=False)
    passed = values > threshold if rising else values < threshold
    expected_row = ticks[np.argmax(passed)]
    assert 0 < np.argmax(passed) < ticks.size - 1  # the condition ends the phase before its time limit
    assert np.flatnonzero(ended.series["phase_index"] == 2)[0] == expected_row
    assert ended.series["phase_start_s"][2] == pytest.approx(expected_row / 200.0)


def test_a_phase_ends_on_the_tick_after_the_controller_reports_the_recovery(tmp_path):
    text = GLIDE_AND_ROLL.replace('mode = "recover"', 'mode = "recover"\nuntil = { signal = "recovered", above = 0.5 }')
    text += '\n[[phases]]\nname = "glide_on"\nduration_s = 2.0\n'
    result = cosim.simulate(load_scenario(scenario_file(tmp_path, text)), with_shadows=False)
    command, recovered, end = result.recoveries[0]
    assert recovered is not None and command < recovered < command + 5.0
    # the controller reports it during its tick; the phase clock, which runs before it, sees it next tick
    assert end == pytest.approx(recovered + 1.0 / 40.0)
    assert result.series["phase_start_s"][3] == pytest.approx(end)
    assert result.status == "completed" and result.series["time"][-1] == pytest.approx(end + 2.0, abs=0.01)


@pytest.mark.parametrize("text", [GLIDE_AND_ROLL, GLIDER], ids=["glide_and_roll", "into_the_ground"])
def test_the_c_steps_fly_the_glider_as_python_steps_do(tmp_path, monkeypatch, text):
    """The loop steps a native glider and sets its controls from C (loop/cosim_loop.c), and a
    Python-advanced plant a step at a time with its controls set from Python: the same run either
    way, to the bit, through the sensors' noise-block refills (every 2048 steps) and a ground
    impact."""
    from fastrot import glider

    scenario = load_scenario(scenario_file(tmp_path, text))
    native = cosim.simulate(scenario)
    monkeypatch.setattr(glider, "_native_layout_refusal", lambda fdm: "stepped in Python for the test")
    assert cosim.build_plant(scenario).native is None
    stepped = cosim.simulate(scenario)
    assert (native.status, native.reason, native.steps) == (stepped.status, stepped.reason, stepped.steps)
    assert native.steps > 2048 or native.status == "ground_impact"
    for key in native.series:
        assert np.array_equal(native.series[key], stepped.series[key]), key


@pytest.mark.parametrize("text", [TURNTABLE, GLIDER], ids=["turntable", "glider"])
def test_a_refused_step_of_the_flown_estimator_ends_the_run_there(tmp_path, monkeypatch, text):
    """The flown estimator steps from C too; a step it refuses ends the run with a reason naming it
    (here every step is refused: h < 0)."""
    original = cosim._Steps.__init__

    def negative_step(self, *arguments, **keywords):
        original(self, *arguments, **keywords)
        self._loop.h = -self._loop.h

    monkeypatch.setattr(cosim._Steps, "__init__", negative_step)
    result = cosim.simulate(load_scenario(scenario_file(tmp_path, text)), with_shadows=False)
    assert result.status == "error"
    assert "EstimatorError" in result.reason and "'estimate'" in result.reason and "t = 0.000 s" in result.reason
    assert result.steps == 0


def test_commands_that_are_not_finite_end_the_run_before_they_reach_the_plant(tmp_path, monkeypatch):
    """An estimate gone NaN makes the controller's commands NaN: the run ends there, with a reason
    naming them, instead of handing them to JSBSim."""
    original = cosim._Steps.__init__
    broken = np.full((3, 3), np.nan)

    def nan_estimate(self, *arguments, **keywords):
        original(self, *arguments, **keywords)
        self._loop.controllerDcm = broken.ctypes.data

    monkeypatch.setattr(cosim._Steps, "__init__", nan_estimate)
    result = cosim.simulate(load_scenario(scenario_file(tmp_path, GLIDE_AND_ROLL)), with_shadows=False)
    assert result.status == "error"
    assert "commands are not finite" in result.reason and "t = 0.000 s" in result.reason
    assert result.steps == 0


@pytest.mark.parametrize("text", [TURNTABLE, GLIDER], ids=["turntable", "glider"])
def test_the_c_steps_never_write_beyond_the_recorder(tmp_path, monkeypatch, text):
    original = cosim.Recorder.__init__
    monkeypatch.setattr(cosim.Recorder, "__init__", lambda self, rows: original(self, 60))  # fewer than the run's
    result = cosim.simulate(load_scenario(scenario_file(tmp_path, text)), with_shadows=False)
    assert result.status == "error" and "IndexError" in result.reason and "beyond the recorder's 60 rows" in result.reason
    assert result.steps == 60


def test_a_scenario_can_fly_an_fmu_of_its_own(tmp_path):
    """`estimator_fmu`: any FMI 2 FMU with DcmEstimator's interface, found next to the scenario."""
    assert main(["fmu", "build", "--output", str(tmp_path / "Mine.fmu")]) == 0
    path = scenario_file(tmp_path, TURNTABLE.replace('plant = "turntable"', 'plant = "turntable"\nestimator_fmu = "Mine.fmu"'))
    scenario = load_scenario(path)
    assert scenario.estimator_fmu == tmp_path / "Mine.fmu"
    result = cosim.simulate(scenario)
    assert result.status == "completed"
    reference = cosim.simulate(load_scenario(scenario_file(tmp_path, TURNTABLE, "built.toml")))
    np.testing.assert_array_equal(result.series["est_q"], reference.series["est_q"])
    with pytest.raises(ScenarioError, match="estimator_fmu"):
        load_scenario(scenario_file(tmp_path, TURNTABLE.replace('plant = "turntable"',
                                                                'plant = "turntable"\nestimator_fmu = "None.fmu"'), "x.toml"))


MEMCHECK_SCRIPT = """
from fastrot.cosim import simulate
from fastrot.scenario import load_scenario
result = simulate(load_scenario({path!r}))
print(result.status, result.steps)
"""
# the C the loop runs (loop/, sensors/, controller/, fmu_src/fmi2_bank.c, the estimator FMU), as memcheck names it
OUR_CODE = re.compile(r"libfastrot_|DcmEstimator|cosim_loop\.c|jsbsim_plant\.c|sensor_model\.c|stabilization\.c|"
                      r"fmi2_bank\.c|dcm_estimator\.c|model\.c")


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_the_loop_s_c_steps_are_clean_under_memcheck(tmp_path):
    """Memcheck watches a glider flight (2335 steps into the ground: noise refills, GPS fixes, a shadow
    on its thread, the controller's ticks) through the loop's C steps (about 20 s). CPython and lxml have reports of their
    own under memcheck; none may name our code."""
    path = scenario_file(tmp_path, GLIDE_AND_ROLL.replace('initial = { altitude_m = 300.0, airspeed_mps = 14.0 }',
                                                          'initial = { altitude_m = 300.0, airspeed_mps = 14.0 }\n'
                                                          '[sensors]\ngps_rate_hz = 4.0'))
    script = tmp_path / "memcheck_loop.py"
    script.write_text(MEMCHECK_SCRIPT.format(path=str(path)))
    completed = subprocess.run(["valgrind", "--tool=memcheck", "-q", sys.executable, str(script)], capture_output=True,
                               text=True, timeout=900, env={**os.environ, "PYTHONMALLOC": "malloc"})
    assert completed.returncode == 0, completed.stderr[-4000:]
    assert completed.stdout.split()[0] in ("completed", "ground_impact") and int(completed.stdout.split()[1]) > 2048
    reports = re.split(r"==\d+== \n", completed.stderr)
    ours = [report for report in reports if OUR_CODE.search(report)]
    assert not ours, "\n".join(ours)[-4000:]
