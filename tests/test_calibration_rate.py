"""gyroCalibrationBoost: Eq. 7's gain errors are integrated faster at high rotation rates, up to the
rate at which the calibration and the proportional loop it reads are critically damped.

Eq. 7 reads the proportional feedback P as the gyro error, but P lags it through the proportional
loop (gain K = boost kp). With calibration rate r the gain error delta obeys
    delta'' + K delta' + r K delta = 0
(estimator/dcm_estimator.c, calibration_rate). The seed's constant r = 1 / tau leaves a slow root
near r; r = K / 4 puts both roots at -K / 2. These tests check the estimator against both
closed-form responses on the seed's bench case (500 deg/s, yaw gyro +5 %, 200 Hz, 4 Hz
magnetometer with 85 ms latency), and that nothing changes at rates where K / 4 is below 1 / tau.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot.estimator import Estimator, ParameterError
from seed_streams import steady_spin
from test_seed_equations import DCM_2010, TILT

SCALE_ERROR = 0.05
TAU = 5.0  # the flagship's gyroCalibrationTau
KP = 0.15  # MatrixPilot's kpRollPitch and kpYaw
PARAMETERS = {
    **DCM_2010, "gyroCalibration": True, "gyroCalibrationTau": TAU, "variableGain": True,
    "dizzyProof": True, "kiRollPitch": 0.0087, "kiYaw": 0.0087,
    "magLatencyCompensation": True, "magLatency": 0.085,
}


def gain_error_pct(rate_dps: float, boost: bool, duration: float = 30.0):
    """(time after each sample, yaw gain error in % of the truth) on a turntable at rate_dps."""
    stream = steady_spin(math.radians(rate_dps), duration, 200.0, tilt=TILT,
                         gyro_scale_error=(0.0, 0.0, SCALE_ERROR))
    with Estimator({**PARAMETERS, "gyroCalibrationBoost": boost}) as estimator:
        result = estimator.run(stream.samples, stream.mag_count, stream.h)
    return stream.time + stream.h, 100.0 * (result["gyro_gain"][:, 2] * (1.0 + SCALE_ERROR) - 1.0)


def time_within(time, error_pct, bound_pct):
    outside = np.flatnonzero(np.abs(error_pct) > bound_pct)
    return time[outside[-1] + 1]


def cascade_response_pct(time, gain, rate):
    """delta(t) of delta'' + K delta' + r K delta = 0 from delta(0) = 5 %, delta'(0) = 0."""
    discriminant = gain * gain - 4.0 * rate * gain
    if abs(discriminant) < 1e-12:  # critically damped
        return 100.0 * SCALE_ERROR * (1.0 + 0.5 * gain * time) * np.exp(-0.5 * gain * time)
    slow, fast = (-gain + math.sqrt(discriminant)) / 2.0, (-gain - math.sqrt(discriminant)) / 2.0
    return 100.0 * SCALE_ERROR * (fast * np.exp(slow * time) - slow * np.exp(fast * time)) / (fast - slow)


def test_at_500_dps_the_calibration_is_critically_damped():
    """K = 10 x 0.15 = 1.5/s, r = K / 4: within 0.1 % after 7.6 s, and never past the truth."""
    time, error = gain_error_pct(500.0, boost=True)
    gain = 10.0 * KP
    expected = cascade_response_pct(time, gain, gain / 4.0)
    for t in (2.0, 4.0, 8.0):
        k = np.searchsorted(time, t)
        assert error[k] == pytest.approx(expected[k], abs=0.1), f"at {t} s"
    assert time_within(time, error, 0.1) == pytest.approx(7.6, abs=0.4)
    assert error.min() > -0.03  # no overshoot beyond the noise-free stream's residue


def test_the_constant_rate_is_the_seeds_slow_response():
    """Without the boost, r = 1 / tau = 0.2/s against K = 1.5/s: the slow root, 0.24/s, takes
    more than twice as long to bring the gain within 0.1 %."""
    time, error = gain_error_pct(500.0, boost=False)
    expected = cascade_response_pct(time, 10.0 * KP, 1.0 / TAU)
    for t in (2.0, 4.0, 8.0, 12.0):
        k = np.searchsorted(time, t)
        assert error[k] == pytest.approx(expected[k], abs=0.15), f"at {t} s"
    assert time_within(time, error, 0.1) > 15.0


def test_below_the_crossover_the_rate_stays_one_over_tau():
    """At 100 deg/s, K / 4 = 2 x 0.15 / 4 = 0.075/s is slower than 1 / tau: the switch changes
    nothing."""
    _, boosted = gain_error_pct(100.0, boost=True, duration=10.0)
    _, constant = gain_error_pct(100.0, boost=False, duration=10.0)
    np.testing.assert_array_equal(boosted, constant)
    assert abs(constant[-1]) < 0.8 * 100.0 * SCALE_ERROR  # and it does calibrate


def test_the_switch_is_checked():
    with pytest.raises(ParameterError, match="gyroCalibrationBoost"):
        Estimator({"gyroCalibrationBoost": 2})


def wandering_heading_gain_error_pct(wander_deg: float, duration: float = 60.0):
    """(time, yaw gain error in %) at 250 deg/s about the vertical (board level, yaw gyro +4 %, the
    estimator's defaults: K = 5 x 0.15, r = K / 4) with the magnetometer's heading off by
    wander_deg sin(2 pi t / 8 s): a slow reference error about the rotation axis, as the GPS
    reference's tilt noise gives the unlevelled magnetometer in three_axis's spin."""
    scale_error = 0.04
    stream = steady_spin(math.radians(250.0), duration, 200.0, tilt=0.0, gyro_scale_error=(0.0, 0.0, scale_error))
    samples = stream.samples.copy()
    wander = math.radians(wander_deg) * np.sin(2.0 * math.pi * stream.mag_count * 0.25 / 8.0)
    c, s = np.cos(wander), np.sin(wander)
    north, east = samples[:, 6].copy(), samples[:, 7].copy()
    samples[:, 6], samples[:, 7] = c * north + s * east, -s * north + c * east  # turned about body z
    with Estimator({}) as estimator:
        result = estimator.run(samples, stream.mag_count, stream.h)
    return stream.time + stream.h, 100.0 * (result["gyro_gain"][:, 2] * (1.0 + scale_error) - 1.0)


def test_once_settled_the_calibration_averages_a_wandering_reference_out():
    """At a constant r the gain error answers a reference error epsilon about n with
    r K s / (s^2 + K s + r K) epsilon / |Omega|: for 1 deg at 8 s, +/-0.063 %, however long the
    rotation lasts (measured before the change: 0.137 % peak to peak over 28-44 s and over 44-60 s).
    Once the direction is measured long enough the rate falls like an average's, 1 / t: 0.044 and
    0.023 %. The convergence from 4 % is as fast as before (within 0.1 % from 13.4 s with the
    wander, 14.2 s without, both before and after)."""
    time, error = wandering_heading_gain_error_pct(1.0)
    late = time >= 44.0
    assert np.ptp(error[late]) < 0.05
    middle = (time >= 28.0) & (time < 44.0)
    assert np.ptp(error[late]) < 0.7 * np.ptp(error[middle])  # and it keeps falling
    assert time_within(time, error, 0.1) < 14.0
    time, error = wandering_heading_gain_error_pct(0.0)
    assert time_within(time, error, 0.1) < 14.5
    assert abs(error[-1]) < 0.01
