"""Benchmark: the estimator FMU stepped from Python, one IMU sample per call, as the co-simulation
loop does: fastrot.estimator.Estimator.step (preallocated ctypes arrays: set inputs, doStep, get
outputs), its batch form Estimator.run, and fmpy's public API for comparison.
Target: <= 6 us per step.

    python benchmarks/bench_estimator_python_loop.py [STEPS]
"""

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from fastrot.estimator import SAMPLE_INPUTS_WITHOUT_GPS, Estimator  # noqa: E402


def stream(count: int, h: float):
    t = np.arange(count) * h
    spin = 8.0
    samples = np.column_stack([0.2 * np.cos(0.3 * t), 0.2 * np.sin(0.3 * t), np.full(count, spin),
                               np.zeros(count), np.zeros(count), np.full(count, -9.80665),
                               20.0 * np.cos(spin * t), -20.0 * np.sin(spin * t), np.full(count, 44.0),
                               np.zeros(count)])
    return samples, (np.arange(count) // 50).astype(np.int32)


def best_of(repeats, function):
    return min(function() for _ in range(repeats))


def time_step_loop(estimator, samples, mag_count, h):
    rows = [(row[0:3], row[3:6], row[6:9], float(row[9])) for row in samples]  # the loop's sample views
    counts = mag_count.tolist()
    step = estimator.step
    start = time.perf_counter()
    for (gyro, accel, mag, airspeed), count in zip(rows, counts):
        step(gyro, accel, mag, count, airspeed, h)
    return (time.perf_counter() - start) / len(rows)


def time_run(estimator, samples, mag_count, h):
    start = time.perf_counter()
    estimator.run(samples, mag_count, h)
    return (time.perf_counter() - start) / len(samples)


def time_public_api(estimator, samples, mag_count, h):
    """fmpy's own setReal / setInteger / doStep / getReal per step, for comparison."""
    slave, variables = estimator.slave, estimator._variables
    inputs = [variables[name].valueReference for name in SAMPLE_INPUTS_WITHOUT_GPS]  # the stream has no GPS
    count_vr = [variables["magCount"].valueReference]
    outputs = [v.valueReference for v in estimator.model_description.modelVariables
               if v.causality == "output" and v.type in ("Real", "Float64")]
    fmi2 = estimator.fmi_version == 2
    set_real, get_real = (slave.setReal, slave.getReal) if fmi2 else (slave.setFloat64, slave.getFloat64)
    set_integer = slave.setInteger if fmi2 else slave.setInt32
    t = estimator.time
    start = time.perf_counter()
    for row, count in zip(samples.tolist(), mag_count.tolist()):
        set_real(inputs, row)
        set_integer(count_vr, [count])
        slave.doStep(currentCommunicationPoint=t, communicationStepSize=h)
        get_real(outputs)
        t += h
    return (time.perf_counter() - start) / len(samples)


def main() -> None:
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 100_000
    h = 0.005
    samples, mag_count = stream(count, h)
    for fmi_version in (2, 3):
        with Estimator(fmi_version=fmi_version) as estimator:
            loop = best_of(3, lambda: time_step_loop(estimator, samples, mag_count, h))
            batch = best_of(3, lambda: time_run(estimator, samples, mag_count, h))
            public = time_public_api(estimator, samples[:20_000], mag_count[:20_000], h)
        print(f"FMI {fmi_version}, {count} steps: Estimator.step {loop * 1e6:.2f} us/step, "
              f"Estimator.run {batch * 1e6:.2f} us/step, fmpy public API {public * 1e6:.2f} us/step")


if __name__ == "__main__":
    main()
