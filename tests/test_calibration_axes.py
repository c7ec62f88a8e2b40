"""Eq. 7 across several gyro axes (gyroCalibrationAxial; estimator/dcm_estimator.c, calibrate_gains):
the gain errors are read only from the feedback along the rotation axis n, where it measures a . delta
with a = (n_x^2, n_y^2, n_z^2), and spread as a least-squares step that remembers which combinations
of gain errors earlier rotations measured. Each test flies the seed's Eq. 7 (the switch off) too.

The streams are exact rigid rotations of a board at rest at the centre of rotation (the
accelerometer reads gravity alone), a 4 Hz magnetometer without latency, 200 Hz.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot.estimator import Estimator, ParameterError
from test_fmu_streams import EARTH_FIELD_NED, STANDARD_GRAVITY, _exp_so3

H = 0.005
SPIN = math.radians(250.0)
TILTED_AXIS = np.array([0.6, 0.0, 0.8])  # a = (0.36, 0, 0.64): the roll and yaw gains share it


def rigid_stream(segments, scale_error=(0.0, 0.0, 0.0), accel_offset=(0.0, 0.0, 0.0)):
    """Samples (N, 10) and magnetometer counters of body rates held constant over each
    (duration s, body rate rad/s) segment; the gyro reads (1 + scale_error) times the rate, the
    accelerometer carries a fixed body-axis offset (m/s^2)."""
    rates = np.concatenate([np.tile(np.asarray(rate, dtype=float), (int(round(duration / H)), 1))
                            for duration, rate in segments])
    count = len(rates)
    attitude, dcm = np.eye(3), np.empty((count, 3, 3))
    for k in range(count):
        dcm[k] = attitude
        attitude = attitude @ _exp_so3(rates[k] * H)
    accel = np.einsum("nji,j->ni", dcm, [0.0, 0.0, -STANDARD_GRAVITY]) + np.asarray(accel_offset)
    mag = np.einsum("nji,j->ni", dcm, EARTH_FIELD_NED)
    samples = np.column_stack((rates * (1.0 + np.asarray(scale_error)), accel, mag, np.zeros(count)))
    return samples, (np.arange(count) // 50).astype(np.int32), np.arange(count) * H


def gain_error_pct(segments, scale_error=(0.0, 0.0, 0.0), accel_offset=(0.0, 0.0, 0.0), axial=True):
    """(time after each sample, gain error in % of the truth per axis) with every extension on, Eq. 7
    along the axis (gyroCalibrationAxial) or as the seed writes it."""
    samples, mag_count, time = rigid_stream(segments, scale_error, accel_offset)
    with Estimator({"magLatency": 0.0, "gyroCalibrationAxial": axial}) as estimator:
        result = estimator.run(samples, mag_count, H)
    return time + H, 100.0 * (result["gyro_gain"] * (1.0 + np.asarray(scale_error)) - 1.0)


def test_a_body_fixed_reference_offset_is_not_read_as_gyro_error():
    """A perfect gyro and an accelerometer 0.26 m/s^2 off along x (a 1.5 deg power-up tilt): in a
    spin about a tilted axis the reference's offset holds a steady attitude error theta, and the
    feedback across the axis settles at -Omega x theta. Read as gyro error (Eq. 7's n_i P_i) that
    moved the roll and yaw gains by +0.38 and -0.25 %; along the axis Omega x theta is zero."""
    segments, offset = [(2.0, (0.0, 0.0, 0.0)), (40.0, SPIN * TILTED_AXIS)], (-0.258, 0.0, 0.0)
    _, error = gain_error_pct(segments, accel_offset=offset)
    assert np.abs(error[-1]).max() < 0.05  # measured 0.002 %
    _, seed_error = gain_error_pct(segments, accel_offset=offset, axial=False)
    assert np.abs(seed_error[-1]).max() > 0.3  # measured +0.38 / -0.25 %


def test_a_later_roll_corrects_the_yaw_gain_through_what_the_spin_measured():
    """Gyro scale errors +5 / 0 / +4 %. The tilted spin measures only a . delta, one equation for
    the roll and yaw gains, and drives it to zero; a roll then measures the roll gain alone, and
    the step remembers that the spin tied the yaw gain to it. Without that memory the roll cannot
    touch the yaw gain (n_z = 0): it stayed 1.13 % off."""
    scale = (0.05, 0.0, 0.04)
    segments = [(2.0, (0.0, 0.0, 0.0)), (40.0, SPIN * TILTED_AXIS), (5.0, (0.0, 0.0, 0.0)), (40.0, (SPIN, 0.0, 0.0)),
                (5.0, (0.0, 0.0, 0.0))]
    time, error = gain_error_pct(segments, scale_error=scale)
    after_spin = error[np.searchsorted(time, 42.0)]
    assert abs(TILTED_AXIS**2 @ after_spin) < 0.05  # the combination the spin measures
    assert abs(after_spin[2]) > 0.5  # but not the yaw gain itself (measured -1.10 %)
    assert np.abs(error[-1]).max() < 0.2  # measured x 0.00, z -0.06 %
    _, seed_error = gain_error_pct(segments, scale_error=scale, axial=False)
    assert abs(seed_error[-1, 2]) > 1.0  # the seed's Eq. 7: the roll leaves the yaw gain where it was (-1.13 %)


def test_the_switch_is_checked():
    with pytest.raises(ParameterError, match="gyroCalibrationAxial"):
        Estimator({"gyroCalibrationAxial": 2})
