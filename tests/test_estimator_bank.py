"""EstimatorBank steps several FMI 2 instances from C with the same FMI calls as each Estimator's
own step: the outputs, the clock and the sample counters must come out identical."""

import ctypes
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fastrot.estimator import SAMPLE_INPUTS, BackgroundBank, Estimator, EstimatorBank, EstimatorError
from test_fmu_streams import tumbling_stream

STREAM = tumbling_stream(count=1500)
# a GPS as well, so that both sample counters go through the bank: a fix every 50 samples (4 Hz)
# of a velocity that changes, so that the GPS reference acts
GPS_COUNT = np.arange(STREAM.samples.shape[0]) // 50
GPS_VELOCITY = np.column_stack((20.0 + 0.1 * GPS_COUNT, np.sin(0.3 * GPS_COUNT), 0.5 * np.ones_like(GPS_COUNT)))
SAMPLES = np.hstack((STREAM.samples, GPS_VELOCITY))
# different parameters per instance, so that a mix-up between instances would show
PARAMETERS = [{}, {"dizzyProof": False, "variableGain": False, "rotationUpdate": 0},
              {"kiRollPitch": 0.05, "kiYaw": 0.05, "gyroCalibrationMinRate": 1.0, "magLatency": 0.0123}]


def stepped_alone(samples, mag_count):
    outputs = []
    for parameters in PARAMETERS:
        with Estimator(parameters) as estimator:
            rows = []
            for row, count, fixes in zip(samples, mag_count, GPS_COUNT):
                buffer = np.ascontiguousarray(row)
                estimator.step_buffer(ctypes.c_void_p(buffer.ctypes.data), int(count), STREAM.h, int(fixes))
                rows.append(estimator.outputs.copy())
            outputs.append((np.array(rows), estimator.time))
    return outputs


def test_bank_gives_what_each_estimator_gives_alone():
    samples = SAMPLES.copy()
    samples[700, 0] = np.nan  # one rejected sample on the way
    alone = stepped_alone(samples, STREAM.mag_count)
    estimators = [Estimator(parameters, instance_name=f"e{i}") for i, parameters in enumerate(PARAMETERS)]
    try:
        bank = EstimatorBank(estimators)
        buffer = np.zeros(len(SAMPLE_INPUTS))
        pointer = ctypes.c_void_p(buffer.ctypes.data)
        recorded = [[] for _ in estimators]
        for row, count, fixes in zip(samples, STREAM.mag_count, GPS_COUNT):
            buffer[:] = row
            bank.step_buffer(pointer, int(count), STREAM.h, int(fixes))
            for rows, estimator in zip(recorded, estimators):
                rows.append(estimator.outputs.copy())
        bank.close()
        for (expected, expected_time), rows, estimator in zip(alone, recorded, estimators):
            np.testing.assert_array_equal(np.array(rows), expected)
            assert estimator.time == expected_time
            assert estimator.rejected_samples == 1
        # handed back: each estimator steps on by itself as if it had never been in a bank
        assert estimators[0]._last_counts == (STREAM.mag_count[-1], GPS_COUNT[-1])
        assert not np.array_equal(recorded[0][-1], recorded[1][-1])
    finally:
        for estimator in estimators:
            estimator.free()


def test_bank_records_each_estimate_before_its_step():
    alone = stepped_alone(SAMPLES, STREAM.mag_count)  # the outputs after each step
    estimators = [Estimator(parameters, instance_name=f"e{i}") for i, parameters in enumerate(PARAMETERS)]
    try:
        bank = EstimatorBank(estimators)
        rows = len(SAMPLES)
        tables = [np.full((rows, estimator.outputs.size), np.nan) for estimator in estimators]
        bank.record_into(tables)
        buffer = np.zeros(len(SAMPLE_INPUTS))
        pointer = ctypes.c_void_p(buffer.ctypes.data)
        initial = [estimator.outputs.copy() for estimator in estimators]
        for row, (sample, count, fixes) in enumerate(zip(SAMPLES, STREAM.mag_count, GPS_COUNT)):
            buffer[:] = sample
            bank.step_buffer(pointer, int(count), STREAM.h, int(fixes), record_row=row)
        for table, first, (after_each_step, _) in zip(tables, initial, alone):
            np.testing.assert_array_equal(table[0], first)  # row k: the estimate for t_k, before step k
            np.testing.assert_array_equal(table[1:], after_each_step[:-1])
        with pytest.raises(IndexError, match="record row 1500"):
            bank.step_buffer(pointer, 0, STREAM.h, record_row=rows)
        with pytest.raises(ValueError, match="2 tables for 3 estimators"):
            bank.record_into(tables[:2])
        with pytest.raises(ValueError, match="C-contiguous float64"):
            bank.record_into([tables[0][:, :-1], *tables[1:]])
    finally:
        for estimator in estimators:
            estimator.free()


def test_a_refused_step_names_the_instance():
    estimators = [Estimator(instance_name="first"), Estimator(instance_name="second")]
    try:
        bank = EstimatorBank(estimators)
        buffer = np.ascontiguousarray(SAMPLES[0])
        with pytest.raises(EstimatorError, match="'first'"):
            bank.step_buffer(ctypes.c_void_p(buffer.ctypes.data), 0, -1.0)
    finally:
        for estimator in estimators:
            estimator.free()


def test_bank_takes_fmi2_instances_of_one_binary_only(tmp_path):
    import shutil

    from fastrot import fmu

    with Estimator(fmi_version=3) as fmi3, pytest.raises(ValueError, match="FMI 2"):
        EstimatorBank([fmi3])
    with pytest.raises(ValueError, match="at least one"):
        EstimatorBank([])
    other = tmp_path / "Other.fmu"  # the same FMU unpacked elsewhere: a second copy of the binary
    shutil.copyfile(fmu.build(2), other)
    with Estimator() as first, Estimator(fmu_path=other) as second, pytest.raises(ValueError, match="one FMU binary"):
        EstimatorBank([first, second])


def recorded_tables(estimators, rows):
    return [np.full((rows, estimator.outputs.size), np.nan) for estimator in estimators]


def test_background_bank_records_what_the_bank_records():
    """The shadows' thread steps the recorded rows as they are published, in uneven chunks, and
    fills the same tables, to the bit, as the synchronous bank stepping one row at a time."""
    rows = len(SAMPLES)
    samples = np.ascontiguousarray(SAMPLES)
    mag_counts, gps_counts = STREAM.mag_count.astype(np.int64), GPS_COUNT.astype(np.int64)
    results = {}
    for kind in (EstimatorBank, BackgroundBank):
        estimators = [Estimator(parameters, instance_name=f"e{i}") for i, parameters in enumerate(PARAMETERS)]
        try:
            bank = kind(estimators)
            tables = recorded_tables(estimators, rows)
            bank.record_into(tables)
            if kind is BackgroundBank:
                bank.start(samples, mag_counts, gps_counts, STREAM.h)
                with pytest.raises(RuntimeError, match="publish rows instead"):
                    bank.step_buffer(ctypes.c_void_p(samples.ctypes.data), 0, STREAM.h)
                for published in (1, 7, 7, 300, 301, 1000):
                    bank.publish(published)
                bank.wait(1000)
                assert bank.stepped_rows == 1000
                assert np.isnan(tables[0][1000:]).all()  # nothing beyond what was published
                bank.stop(rows)
                assert bank.stepped_rows == rows and bank.failure is None
            else:
                for row in range(rows):
                    bank.step_buffer(ctypes.c_void_p(samples[row].ctypes.data), int(mag_counts[row]), STREAM.h,
                                     int(gps_counts[row]), record_row=row)
            bank.close()
            results[kind] = (tables, [(e.time, e._last_counts, e.outputs.copy()) for e in estimators])
        finally:
            for estimator in estimators:
                estimator.free()
    (tables, handed_back), (expected_tables, expected_back) = results[BackgroundBank], results[EstimatorBank]
    for table, expected in zip(tables, expected_tables):
        np.testing.assert_array_equal(table, expected)
    for (time, counts, outputs), (expected_time, expected_counts, expected_outputs) in zip(handed_back, expected_back):
        assert time == expected_time and counts == expected_counts
        np.testing.assert_array_equal(outputs, expected_outputs)


def test_background_bank_names_a_refused_step_and_its_row():
    estimators = [Estimator(instance_name="first"), Estimator(instance_name="second")]
    try:
        bank = BackgroundBank(estimators)
        bank.record_into(recorded_tables(estimators, 100))
        samples = np.ascontiguousarray(SAMPLES[:100])
        counts = np.zeros(100, dtype=np.int64)
        with pytest.raises(ValueError, match="int64"):
            bank.start(samples, counts.astype(np.int32), counts, -1.0)
        with pytest.raises(ValueError, match="13 inputs"):
            bank.start(np.ascontiguousarray(samples[:, :5]), counts, counts, -1.0)
        bank.start(samples, counts, counts, -1.0)  # every step is refused
        bank.wait(5)  # returns: the worker has stopped at its first step
        assert bank.failed_row == 0 and bank.stepped_rows == 0
        with pytest.raises(EstimatorError, match="'first'.*h = -1.0"):
            bank.publish(6)
        bank.stop(100)
        assert "'first'" in bank.failure
        bank.close()
    finally:
        for estimator in estimators:
            estimator.free()


def test_freeing_an_estimator_stops_the_thread_that_steps_it_first():
    estimators = [Estimator(instance_name="first")]
    bank = BackgroundBank(estimators)
    bank.record_into(recorded_tables(estimators, len(SAMPLES)))
    bank.start(np.ascontiguousarray(SAMPLES), STREAM.mag_count.astype(np.int64), GPS_COUNT.astype(np.int64), STREAM.h)
    bank.publish(len(SAMPLES))
    estimators[0].free()  # without the stop, the thread would step a freed instance
    assert bank.stepped_rows == len(SAMPLES) and bank.failure is None
    bank.close()


HELGRIND_SCRIPT = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
from fastrot.estimator import BackgroundBank, Estimator
from test_estimator_bank import GPS_COUNT, SAMPLES, STREAM
estimators = [Estimator(instance_name=f"e{{i}}") for i in range(2)]
bank = BackgroundBank(estimators)
rows = 300
tables = [np.zeros((rows, e.outputs.size)) for e in estimators]
bank.record_into(tables)
bank.start(np.ascontiguousarray(SAMPLES[:rows]), STREAM.mag_count[:rows].astype(np.int64),
           GPS_COUNT[:rows].astype(np.int64), STREAM.h)
for row in range(0, rows + 1, 7):  # publish while the thread steps, and read what it wrote
    bank.publish(row)
    if row % 70 == 0:
        bank.wait(row)
        float(tables[0][max(row - 1, 0)].sum())
bank.stop(rows)
bank.close()
for estimator in estimators:
    estimator.free()
print("stepped", bank.stepped_rows)
"""


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("valgrind") is None, reason="valgrind is not installed")
def test_the_background_thread_is_race_free_under_helgrind(tmp_path):
    """Helgrind watches every memory access of the loop's and the worker's threads (about 30 s)."""
    script = tmp_path / "helgrind_bank.py"
    script.write_text(HELGRIND_SCRIPT.format(tests=str(Path(__file__).resolve().parent)))
    completed = subprocess.run(["valgrind", "--tool=helgrind", "-q", "--error-exitcode=3", sys.executable, str(script)],
                               capture_output=True, text=True, timeout=900, env={**os.environ, "PYTHONMALLOC": "malloc"})
    assert completed.returncode == 0, completed.stderr[-4000:]
    assert "stepped 300" in completed.stdout
    assert "Possible data race" not in completed.stderr and "dubious" not in completed.stderr, completed.stderr[-4000:]
