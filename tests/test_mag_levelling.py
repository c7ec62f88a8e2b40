"""magLevelFromAccel: the magnetometer sample is levelled with the accelerometer's down, so that the
estimate's own tilt error does not read as tan(dip) times as much heading error.

The case where it matters is the flagship's: a fast rotation about an axis tilted from the vertical
(a rolling dive at -60 deg of pitch rolls about an axis 30 deg from the vertical) with a gyro scale
error on that axis. The error then has a tilt part as well as a heading part, and MatrixPilot's
heading error, taken from the sample projected through the estimate, adds tan(dip) times the tilt
part. These streams are exact (a rigid rotation about a fixed earth axis), with a perfect
accelerometer, so the only errors are the gyro's scale error and the estimator's response to it.

The accelerometer's down vectors averaged over a revolution also decide whether it is trusted at
all: scattered, it levels nothing and the gyro calibration (Eq. 7) listens to the magnetometer alone."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot.estimator import Estimator
from fastrot.metrics import attitude_error_deg
from seed_streams import STANDARD_GRAVITY, rotation_about

RATE = math.radians(500.0)
SCALE_ERROR = 0.05  # the seed's 5 % on the rotating axis
SAMPLE_RATE = 200.0
DIP = math.radians(63.5)  # the flagship's field (central Switzerland)
FIELD_NED = 48.0 * np.array([math.cos(DIP), 0.0, math.sin(DIP)])

# Every fast-rotation extension off except the variable gain, which holds the error at the seed's
# 16.7 deg (Kp 0.15 x 10 against 5 % of 500 deg/s), and dizzy-proof, which keeps the integrators
# from learning the gyro error away.
PARAMETERS = {
    "kiRollPitch": 0.0087, "kiYaw": 0.0087, "dizzyProof": True, "variableGain": True,
    "gyroCalibration": False, "rotationUpdate": 2, "magLatencyCompensation": False, "magLatency": 0.0,
}


def tilted_axis_roll(axis_tilt_deg: float, duration: float = 40.0):
    """Samples (N, 10), magnetometer counters and true attitudes of a board rolling at RATE about
    its x axis, which stays fixed in earth axes, tilted axis_tilt_deg from the vertical toward
    magnetic north (the direction in which a tilt error leaks into the heading)."""
    tilt = math.radians(axis_tilt_deg)
    axis = np.array([math.sin(tilt), 0.0, math.cos(tilt)])  # NED
    # Initial attitude: body x along the axis, body y east.
    y_body = np.array([0.0, 1.0, 0.0])
    z_body = np.cross(axis, y_body)
    start = np.column_stack((axis, y_body, z_body))
    h = 1.0 / SAMPLE_RATE
    time = np.arange(int(duration * SAMPLE_RATE)) * h
    attitude = np.array([rotation_about(axis, RATE * t) @ start for t in time])
    gyro = np.tile([RATE * (1.0 + SCALE_ERROR), 0.0, 0.0], (time.size, 1))
    accel = np.einsum("nji,j->ni", attitude, [0.0, 0.0, -STANDARD_GRAVITY])
    mag = np.einsum("nji,j->ni", attitude, FIELD_NED)
    samples = np.hstack((gyro, accel, mag, np.zeros((time.size, 1))))
    mag_count = np.arange(time.size, dtype=np.int32)  # a fresh sample at every step
    return time, samples, mag_count, attitude, h


def steady_error_deg(axis_tilt_deg: float, levelling: bool) -> np.ndarray:
    time, samples, mag_count, attitude, h = tilted_axis_roll(axis_tilt_deg)
    with Estimator({**PARAMETERS, "magLevelFromAccel": levelling}) as estimator:
        result = estimator.run(samples, mag_count, h)
    # the output after consuming sample k stands for sample k + 1
    error = attitude_error_deg(result["dcm"][:-1], attitude[1:])
    return error[time[1:] > 20.0]


def test_levelling_leaves_the_seed_error_about_a_tilted_axis():
    """The seed's 500 deg/s figure, asin(0.436 / 1.5) = 16.9 deg, holds about an axis 30 deg from
    the vertical only with the levelling; MatrixPilot's projection through the estimate gives more
    than 1.5 times as much."""
    levelled = steady_error_deg(30.0, levelling=True)
    projected = steady_error_deg(30.0, levelling=False)
    assert levelled.mean() == pytest.approx(16.9, abs=0.7)
    assert projected.mean() > 1.5 * levelled.mean()


def test_levelling_changes_nothing_about_the_vertical():
    """Spinning about the vertical, as on the seed's turntable, a gyro scale error gives no tilt
    error, so there is nothing to leak and both ways agree."""
    levelled = steady_error_deg(0.0, levelling=True)
    projected = steady_error_deg(0.0, levelling=False)
    assert levelled.mean() == pytest.approx(16.9, abs=0.7)
    assert levelled.mean() == pytest.approx(projected.mean(), abs=0.2)


def test_a_scattered_accelerometer_is_not_used_for_levelling():
    """An accelerometer whose down vector sweeps round the vertical (the centripetal compensation
    of a spin at high angle of attack is tens of m/s^2 wrong) averages to a short vector over a
    revolution; the estimator then levels with its own tilt, so the result equals the unlevelled
    one exactly."""
    time, samples, mag_count, attitude, h = tilted_axis_roll(30.0, duration=10.0)
    # add a body-fixed 3 g error across the roll axis: the measured down sweeps a wide cone
    samples[:, 4] += 3.0 * STANDARD_GRAVITY
    outputs = []
    for levelling in (True, False):
        with Estimator({**PARAMETERS, "magLevelFromAccel": levelling}) as estimator:
            outputs.append(estimator.run(samples, mag_count, h)["dcm"])
    np.testing.assert_array_equal(outputs[0], outputs[1])


def test_the_switch_is_checked():
    from fastrot.estimator import ParameterError

    with pytest.raises(ParameterError, match="magLevelFromAccel"):
        Estimator({"magLevelFromAccel": 2})


def test_gyro_calibration_uses_the_magnetometer_alone_while_the_accelerometer_scatters():
    """Eq. 7 takes the proportional feedback for the gyro error, which holds only with a right
    reference. With the scattered accelerometer above (3 g across the roll axis), the whole of the
    feedback drives the gain past its truth, 1 / 1.05, and on (0.94 after 40 s; pausing instead
    would leave it at 1); the magnetometer's feedback alone brings it toward the truth from above."""
    time, samples, mag_count, attitude, h = tilted_axis_roll(30.0, duration=40.0)
    samples[:, 4] += 3.0 * STANDARD_GRAVITY
    with Estimator({**PARAMETERS, "gyroCalibration": True, "magLevelFromAccel": True}) as estimator:
        gain = estimator.run(samples, mag_count, h)["gyro_gain"][:, 0]
    truth = 1.0 / (1.0 + SCALE_ERROR)
    assert truth < gain[-1] < 0.975
    assert gain[-1] < gain[time.size // 2] < gain[0]
