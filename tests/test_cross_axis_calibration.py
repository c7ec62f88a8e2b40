"""The whole gyro sensitivity matrix and the accelerometer's offset (gyroCalibrationCrossAxis,
accelOffsetEstimation; estimator/dcm_estimator.c, read_compensation and read_across_axis).

The gyro reads M omega with M = I + diag(scale) + cross-axis terms; calibrated, the matrix the
estimator applies to it (the output gyroCorrection) is M^-1, and gyroGain is its diagonal. In a
rotation about n the error of column n of M^-1 M - I across n shows in the feedback, and, flying, in
the centripetal compensation omega x (V, 0, 0). The streams are exact rigid rotations of a board at the
centre of rotation (the accelerometer reads gravity alone, plus the offset a test gives it), a 4 Hz
magnetometer without latency, 200 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot.estimator import Estimator, ParameterError
from test_fmu_streams import EARTH_FIELD_NED, STANDARD_GRAVITY, _exp_so3

H = 0.005
RATE = math.radians(300.0)  # 60 s of it is 50 whole turns: the board ends each rotation as it began
# every off-diagonal term within the MPU-6000's +/-2 %, scale errors within its +/-3 %
SENSITIVITY = (np.eye(3) + np.diag([0.03, -0.02, 0.025])
               + np.array([[0.0, 0.015, -0.01], [0.02, 0.0, 0.012], [-0.018, 0.01, 0.0]]))
OFF_DIAGONAL = [(i, j) for i in range(3) for j in range(3) if i != j]


def rigid_stream(segments, sensitivity=SENSITIVITY, accel_offset=(0.0, 0.0, 0.0), airspeed=0.0,
                 start=np.eye(3)):
    """Samples (N, 10), magnetometer counters and the truth attitude of body rates held constant over
    each (duration s, body rate rad/s) segment; the gyro reads `sensitivity` times the rate."""
    rates = np.concatenate([np.tile(np.asarray(rate, dtype=float), (int(round(duration / H)), 1))
                            for duration, rate in segments])
    count = len(rates)
    attitude, dcm = np.asarray(start, dtype=float), np.empty((count, 3, 3))
    for k in range(count):
        dcm[k] = attitude
        attitude = attitude @ _exp_so3(rates[k] * H)
    # rotating about body x while flying along it, omega x v = 0: the specific force is gravity's
    accel = np.einsum("nji,j->ni", dcm, [0.0, 0.0, -STANDARD_GRAVITY]) + np.asarray(accel_offset)
    mag = np.einsum("nji,j->ni", dcm, EARTH_FIELD_NED)
    samples = np.column_stack((rates @ np.asarray(sensitivity).T, accel, mag, np.full(count, airspeed)))
    return samples, (np.arange(count) // 50).astype(np.int32), dcm


def fly(segments, parameters=None, **stream):
    """Every extension on, the cross-axis calibration too (off by default), unless `parameters` says."""
    samples, mag_count, dcm = rigid_stream(segments, **stream)
    declination = math.atan2(EARTH_FIELD_NED[1], EARTH_FIELD_NED[0])
    parameters = {"magLatency": 0.0, "magDeclination": declination, "gyroCalibrationCrossAxis": True,
                  **(parameters or {})}
    with Estimator(parameters) as estimator:
        result = estimator.run(samples, mag_count, H)
    # the estimate after sample k is the attitude at k + 1 (the error of the last one is unknown)
    relative = np.einsum("nji,njk->nik", dcm[1:], result["dcm"][:-1])
    error = np.degrees(np.arccos(np.clip((np.trace(relative, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)))
    return result, error


def correction_error_pct(result, sensitivity=SENSITIVITY):
    """The last gyroCorrection less M^-1, in % (the matrix M^-1 M - I it leaves, to first order)."""
    return 100.0 * (result["gyro_correction"][-1] - np.linalg.inv(sensitivity))


TWO_AXES = [(2.0, (0.0, 0.0, 0.0)), (60.0, (RATE, 0.0, 0.0)), (5.0, (0.0, 0.0, 0.0)),
            (60.0, (0.0, RATE, 0.0)), (5.0, (0.0, 0.0, 0.0))]


def test_the_cross_axis_terms_of_both_rotated_columns_are_recovered_after_rolling_and_pitching():
    """A roll and then a pitch, on a bench (no airspeed: the feedback across the axis alone). Each
    rotation measures its own column of M^-1; the column of z, never rotated about, is left within
    0.1 % of where it was (nothing measured it; measured 0.01 %). Measured: within 0.061 % (columns
    x and y, diagonal included); the gyro's gains alone (the switch off) leave the cross-axis terms
    at their full 1-2 %."""
    result, _ = fly(TWO_AXES)
    error = correction_error_pct(result)
    for i, j in OFF_DIAGONAL:
        if j in (0, 1):
            assert abs(error[i, j]) < 0.1, (i, j, error[i, j])
    for i in range(2):
        assert abs(error[i, i]) < 0.1
    # column z: never measured, never moved
    assert np.abs(result["gyro_correction"][-1][[0, 1], 2]).max() < 1e-3
    # gyroGain is the correction's diagonal
    assert np.array_equal(np.diagonal(result["gyro_correction"], axis1=1, axis2=2), result["gyro_gain"])

    seed, _ = fly(TWO_AXES, {"gyroCalibrationCrossAxis": False})
    seed_error = correction_error_pct(seed)
    assert all(abs(seed_error[i, j]) > 0.9 for i, j in OFF_DIAGONAL if j in (0, 1))
    assert np.count_nonzero(seed["gyro_correction"][-1] - np.diag(seed["gyro_gain"][-1])) == 0


def test_three_axes_recover_the_whole_matrix():
    """Roll, pitch and yaw: every one of the six cross-axis terms within 0.1 % (measured 0.061 %)."""
    segments = TWO_AXES + [(60.0, (0.0, 0.0, RATE)), (5.0, (0.0, 0.0, 0.0))]
    result, _ = fly(segments)
    error = correction_error_pct(result)
    assert np.abs(error).max() < 0.1, error


def test_the_centripetal_compensation_reads_the_cross_axis_terms_in_a_fast_roll():
    """Rolling at 500 deg/s at 50 m/s nose down (the flagship's roll), with 2 % of cross-axis terms
    in the roll column: omega x (V, 0, 0) is 10 m/s^2 off across the roll axis, a "down" that
    turns with the board. The compensation learns the column, within 0.1 % of M^-1 (measured
    0.06 %), and from 10 s into the roll the attitude error is RMS below 0.5 deg (measured 0.15 deg,
    at most 0.6 deg; the same gyro without its cross-axis terms 0.02-0.09 deg); with the gains alone
    it is 6.7 deg RMS (at most 8.8 deg)."""
    sensitivity = np.eye(3) + np.diag([0.05, -0.03, 0.04]) + np.array(
        [[0.0, 0.0, 0.0], [0.02, 0.0, 0.0], [-0.015, 0.0, 0.0]])
    pitch = math.radians(-80.0)
    nose_down = np.array([[math.cos(pitch), 0.0, math.sin(pitch)], [0.0, 1.0, 0.0],
                          [-math.sin(pitch), 0.0, math.cos(pitch)]])
    segments = [(2.0, (0.0, 0.0, 0.0)), (30.0, (math.radians(500.0), 0.0, 0.0))]
    stream = dict(sensitivity=sensitivity, airspeed=50.0, start=nose_down)
    settled = slice(int(12.0 / H), None)

    def rms(error):
        return float(np.sqrt(np.mean(error[settled] ** 2)))

    result, error = fly(segments, **stream)
    column = correction_error_pct(result, sensitivity)[:, 0]
    assert np.abs(column).max() < 0.1, column
    assert rms(error) < 0.5
    _, seed_error = fly(segments, {"gyroCalibrationCrossAxis": False}, **stream)
    assert rms(seed_error) > 5.0


def test_a_known_accelerometer_offset_is_recovered_in_a_spin():
    """A perfect gyro on a board spinning at 250 deg/s about the vertical, its accelerometer 0.2 and
    -0.15 m/s^2 off across the spin axis (a power-up tilt of 1.2 and 0.9 deg): the offset turns
    with the board, and the feedback across the axis measures it. Recovered within 0.01 m/s^2
    (measured 0.006); the offset along the axis is not observable and stays 0. Off (the default),
    nothing is estimated. With the cross-axis terms calibrated too, a bench cannot tell the offset
    from a rotation of the gyro triad against the accelerometer's, and the two share it by their
    tolerances (the offset takes about three quarters)."""
    offset = np.array([0.2, -0.15, 0.0])
    segments = [(2.0, (0.0, 0.0, 0.0)), (40.0, (0.0, 0.0, math.radians(250.0)))]
    stream = dict(sensitivity=np.eye(3), accel_offset=offset)
    result, _ = fly(segments, {"accelOffsetEstimation": True, "gyroCalibrationCrossAxis": False}, **stream)
    assert np.abs(result["accel_offset"][-1] - offset).max() < 0.01, result["accel_offset"][-1]
    default, _ = fly(segments, {"gyroCalibrationCrossAxis": False}, **stream)  # the defaults
    assert np.all(default["accel_offset"] == 0.0)
    shared, _ = fly(segments, {"accelOffsetEstimation": True}, **stream)
    share = shared["accel_offset"][-1][:2] / offset[:2]
    assert np.all((share > 0.5) & (share < 0.95)), share


@pytest.mark.parametrize("name", ["gyroCalibrationCrossAxis", "accelOffsetEstimation"])
def test_the_switches_are_booleans_off_by_default(name):
    with pytest.raises(ParameterError, match=name):
        Estimator({name: 2})
    samples, mag_count, _ = rigid_stream(TWO_AXES[:2], accel_offset=(0.2, 0.0, 0.0))
    with Estimator({"magLatency": 0.0}) as estimator:  # the defaults: neither is estimated
        result = estimator.run(samples, mag_count, H)
    assert np.array_equal(result["gyro_correction"][-1], np.diag(result["gyro_gain"][-1]))
    assert np.all(result["accel_offset"] == 0.0)
