"""The DcmEstimator FMU through fmpy: both FMI versions agree, states round-trip, reset repeats a
run, instances are independent, and `fmpy simulate` runs it from a CSV of samples."""

import csv
import shutil
import subprocess
import sys

import numpy as np
import pytest
from fmpy import read_model_description

from fastrot import fmu
from fastrot.estimator import SAMPLE_INPUTS, SAMPLE_INPUTS_WITHOUT_GPS, Estimator
from test_fmu_streams import tumbling_stream

STREAM = tumbling_stream(count=2000)
# Every extension switched on and the gains high enough that every state variable moves (the
# integrators hold for 1 / kp after the stream's rotation slows at 5 s: 2 s here).
PARAMETERS = {"kpRollPitch": 0.5, "kpYaw": 0.5, "kiRollPitch": 0.05, "kiYaw": 0.05, "gyroCalibrationMinRate": 1.0,
              "magLatency": 0.0123}


def assert_same_run(first: dict, second: dict):
    for key in first:
        assert np.array_equal(first[key], second[key]), f"{key} differs"


@pytest.fixture(scope="module")
def reference_run():
    with Estimator(PARAMETERS, fmi_version=2) as estimator:
        return estimator.run(STREAM.samples, STREAM.mag_count, STREAM.h)


def test_reference_run_moves_every_state(reference_run):
    """Guard for the tests below: a run in which nothing changes would compare equal trivially."""
    assert np.ptp(reference_run["euler"][:, 2]) > 3.0
    assert np.max(np.abs(reference_run["gyro_drift"])) > 1e-4
    assert np.max(np.abs(reference_run["gyro_gain"] - 1.0)) > 1e-4
    assert reference_run["calibrating"].any() and reference_run["integrators_frozen"].any()
    assert np.all(reference_run["status"] == 0)


def test_fmi2_and_fmi3_give_identical_outputs(reference_run):
    with Estimator(PARAMETERS, fmi_version=3) as estimator:
        assert_same_run(reference_run, estimator.run(STREAM.samples, STREAM.mag_count, STREAM.h))


def test_both_model_descriptions_declare_the_same_variables():
    descriptions = [read_model_description(str(fmu.build(version))) for version in (2, 3)]
    fmi3_types = {"Real": "Float64", "Integer": "Int32", "Boolean": "Boolean"}
    signatures = [
        [(v.name, v.valueReference, fmi3_types.get(v.type, v.type), v.causality, v.variability, v.unit,
          v.start, v.min, v.max) for v in description.modelVariables]
        for description in descriptions
    ]
    assert signatures[0] == signatures[1]
    assert descriptions[0].guid == descriptions[1].guid


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_serialized_state_restores_exactly(fmi_version, reference_run):
    """Continue from a restored state == continue from the original, also in a fresh instance."""
    half = 1000
    with Estimator(PARAMETERS, fmi_version=fmi_version) as original:
        original.run(STREAM.samples[:half], STREAM.mag_count[:half], STREAM.h)
        saved = original.get_state()
        original.run(STREAM.samples[half:1500], STREAM.mag_count[half:1500], STREAM.h)  # move on
        original.set_state(saved)
        assert original.time == pytest.approx(half * STREAM.h, abs=1e-12)
        continued = original.run(STREAM.samples[half:], STREAM.mag_count[half:], STREAM.h)
    with Estimator(PARAMETERS, fmi_version=fmi_version) as fresh:
        fresh.set_state(saved)
        restored = fresh.run(STREAM.samples[half:], STREAM.mag_count[half:], STREAM.h)
    expected = {key: value[half:] for key, value in reference_run.items()}
    assert_same_run(expected, continued)
    assert_same_run(expected, restored)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_in_memory_fmu_state_restores_exactly(fmi_version, reference_run):
    """fmi2GetFMUstate/SetFMUstate (fmi3GetFMUState/SetFMUState) without serialization."""
    half = 700
    with Estimator(PARAMETERS, fmi_version=fmi_version) as estimator:
        slave = estimator.slave
        get, put, release = ((slave.getFMUstate, slave.setFMUstate, slave.freeFMUstate) if fmi_version == 2
                             else (slave.getFMUState, slave.setFMUState, slave.freeFMUState))
        estimator.run(STREAM.samples[:half], STREAM.mag_count[:half], STREAM.h)
        state = get()
        estimator.run(STREAM.samples[half:], STREAM.mag_count[half:], STREAM.h)
        put(state)
        release(state)
        estimator.time = half * STREAM.h
        continued = estimator.run(STREAM.samples[half:], STREAM.mag_count[half:], STREAM.h)
    assert_same_run({key: value[half:] for key, value in reference_run.items()}, continued)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_reset_repeats_a_run_exactly(fmi_version, reference_run):
    with Estimator(PARAMETERS, fmi_version=fmi_version) as estimator:
        first = estimator.run(STREAM.samples, STREAM.mag_count, STREAM.h)
        estimator.reset()
        assert estimator.time == 0.0
        second = estimator.run(STREAM.samples, STREAM.mag_count, STREAM.h)
    assert_same_run(reference_run, first)
    assert_same_run(first, second)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_hundred_interleaved_instances_stay_independent(fmi_version):
    """100 instances, each with its own gain and its own stream, stepped round-robin, end exactly
    where each one ends when run alone."""
    count, steps = 100, 300
    streams = [tumbling_stream(count=steps, seed=seed, spin_rate=1.0 + 0.1 * seed) for seed in range(count)]
    gains = [{"kpRollPitch": 0.1 + 0.01 * i, "kiRollPitch": 0.02} for i in range(count)]
    instances = [Estimator(gains[i], fmi_version=fmi_version, instance_name=f"e{i}") for i in range(count)]
    try:
        for k in range(steps):
            for stream, instance in zip(streams, instances):
                row = stream.samples[k]
                instance.step(row[0:3], row[3:6], row[6:9], stream.mag_count[k], row[9], stream.h)
        interleaved = [instance.outputs.copy() for instance in instances]
    finally:
        for instance in instances:
            instance.free()
    for i in (0, 37, 99):
        with Estimator(gains[i], fmi_version=fmi_version) as alone:
            result = alone.run(streams[i].samples, streams[i].mag_count, streams[i].h)
            assert np.array_equal(alone.outputs, interleaved[i])
            assert not np.array_equal(result["q"][-1], interleaved[(i + 1) % count][0:4])


def write_input_csv(path, samples, counters: dict, h, count):
    """fmpy's --input-file CSV: the sample columns (SAMPLE_INPUTS, or without the GPS ones, which
    then keep their start values), then each counter input {name: values}."""
    names = list(SAMPLE_INPUTS if samples.shape[1] == len(SAMPLE_INPUTS) else SAMPLE_INPUTS_WITHOUT_GPS)
    with open(path, "w", newline="") as file:
        writer = csv.writer(file)
        writer.writerow(["time", *names, *counters])
        for k in range(count):
            writer.writerow([repr(k * h), *(repr(float(v)) for v in samples[k]),
                             *(int(values[k]) for values in counters.values())])


# the fmpy command line of the installed fmpy
FMPY = [shutil.which("fmpy")] if shutil.which("fmpy") else [sys.executable, "-m", "fmpy"]


def fmpy_simulate(fmu_path, input_csv, output_csv, h, steps, outputs, *options):
    """`fmpy simulate` (a subprocess) over `steps` steps of h with inputs from input_csv, with an
    output row per step; returns the result table: row 0 is the initial state, row k + 1 follows
    the step that consumed input row k. `options` go on the command line as they are."""
    command = [*FMPY, "simulate", str(fmu_path), "--input-file", str(input_csv), "--output-file", str(output_csv),
               "--step-size", repr(h), "--output-interval", repr(h), "--stop-time", repr(steps * h),
               "--output-variables", *outputs, *options]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert completed.returncode == 0, completed.stderr
    return np.genfromtxt(output_csv, delimiter=",", names=True, deletechars="")


def quaternions(table) -> np.ndarray:
    """The q[1..4] columns of an fmpy result table, (rows, 4)."""
    return np.column_stack([table[f"q[{i}]"] for i in range(1, 5)])


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmpy_simulate_runs_it_from_a_csv_of_samples(fmi_version, tmp_path):
    """`fmpy simulate DcmEstimator.fmu --input-file samples.csv` (a subprocess): each step consumes
    the sample of its start time, so its result is what the driver computes from the same rows."""
    count = 400
    fmu_path = fmu.build(fmi_version)
    write_input_csv(tmp_path / "samples.csv", STREAM.samples, {"magCount": STREAM.mag_count}, STREAM.h, count)
    outputs = ["q[1]", "q[2]", "q[3]", "q[4]", "gyroGain[3]", "rejectedSamples"]
    table = fmpy_simulate(fmu_path, tmp_path / "samples.csv", tmp_path / "out.csv", STREAM.h, count - 1, outputs)
    with Estimator(fmi_version=fmi_version) as estimator:
        expected = estimator.run(STREAM.samples[: count - 1], STREAM.mag_count[: count - 1], STREAM.h)
    simulated_q = quaternions(table)
    np.testing.assert_allclose(simulated_q[1:], expected["q"], rtol=0, atol=1e-9)
    assert np.all(table["rejectedSamples"] == 0)
    assert np.ptp(simulated_q[:, 0]) > 0.1


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_tunable_parameters_change_the_estimate_from_the_next_step_on(fmi_version, reference_run):
    half = 1200
    with Estimator(PARAMETERS, fmi_version=fmi_version) as estimator:
        before = estimator.run(STREAM.samples[:half], STREAM.mag_count[:half], STREAM.h)
        estimator.set_parameters({"kpRollPitch": 2.0, "dizzyProof": False})
        after = estimator.run(STREAM.samples[half:], STREAM.mag_count[half:], STREAM.h)
    assert_same_run({key: value[:half] for key, value in reference_run.items()}, before)
    assert not np.array_equal(after["feedback"][0], reference_run["feedback"][half])
    assert np.max(np.abs(after["gyro_drift"][-1] - reference_run["gyro_drift"][-1])) > 1e-5


def test_variable_communication_step_size():
    """Each doStep may use its own h (canHandleVariableCommunicationStepSize): the FMU's clock is the
    sum of the steps, both versions agree, and the result depends on the step sizes."""
    rng = np.random.default_rng(3)
    steps = rng.uniform(0.002, 0.008, STREAM.samples.shape[0])
    results = []
    for fmi_version in (2, 3):
        with Estimator(PARAMETERS, fmi_version=fmi_version) as estimator:
            results.append(estimator.run(STREAM.samples, STREAM.mag_count, steps))
            time_vr = [estimator._variables["time"].valueReference]
            clock = estimator.slave.getReal(time_vr) if fmi_version == 2 else estimator.slave.getFloat64(time_vr)
            assert clock[0] == pytest.approx(steps.sum(), rel=1e-12)
    assert_same_run(results[0], results[1])
    with Estimator(PARAMETERS) as fixed:
        uniform = fixed.run(STREAM.samples, STREAM.mag_count, STREAM.h)
    assert not np.array_equal(uniform["q"][-1], results[0]["q"][-1])
