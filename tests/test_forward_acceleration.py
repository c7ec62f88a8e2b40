"""MatrixPilot's forward-acceleration compensation: while the airspeed changes, the accelerometer
feels dV/dt along the body x axis besides gravity; the estimator removes it (forwardAccelerationTau:
the accelerometer's own x reading, corrected slowly with the airspeed)."""

import numpy as np
import pytest

from fastrot.estimator import Estimator

RATE_HZ = 200.0
GRAVITY = 9.80665


def accelerating_level_flight(acceleration, seconds=6.0, airspeed_noise=0.0, seed=0):
    """Wings level, heading north, speeding up at `acceleration` from 10 m/s after 1 s at constant speed."""
    rng = np.random.default_rng(seed)
    count = int(seconds * RATE_HZ)
    time = np.arange(count) / RATE_HZ
    speeding_up = time >= 1.0
    samples = np.zeros((count, 10))
    samples[:, 3] = np.where(speeding_up, acceleration, 0.0)  # specific force: dV/dt forward ...
    samples[:, 5] = -GRAVITY  # ... and gravity's reaction
    samples[:, 6:9] = (20.0, 0.0, 40.0)  # a field pointing north and down
    samples[:, 9] = 10.0 + acceleration * np.clip(time - 1.0, 0.0, None) + airspeed_noise * rng.standard_normal(count)
    mag_count = (time * 4.0).astype(np.int64)
    return samples, mag_count


def pitch_error_deg(parameters, acceleration, samples=None, mag_count=None, **stream):
    if samples is None:
        samples, mag_count = accelerating_level_flight(acceleration, **stream)
    with Estimator(parameters) as estimator:
        result = estimator.run(samples, mag_count, 1.0 / RATE_HZ)
    return np.degrees(np.abs(result["euler"][:, 1]))


def test_compensation_keeps_the_level_attitude_while_speeding_up():
    # 6 m/s² of acceleration read as gravity would tilt "down" by atan(6/9.8) = 31°; the kp 0.15
    # loop drags the estimate 18° toward that in 5 s. Compensated, the sudden onset is seen at once
    # through the accelerometer's own x reading (a filter on the airspeed's derivative alone lagged
    # it by ≈0.5 s and let about 2° through); what is left is airspeed noise, and it decays again.
    compensated = pitch_error_deg({}, 6.0, airspeed_noise=0.3)
    uncompensated = pitch_error_deg({"forwardAccelerationTau": 0.0}, 6.0, airspeed_noise=0.3)
    assert uncompensated.max() > 15.0
    assert compensated.max() < 0.3
    assert compensated[-1] < 0.8 * compensated.max()  # and it decays (at the kp loop's 1/0.15 s)
    # without airspeed noise the attitude stays exact: a_x is then the true dV/dt
    assert pitch_error_deg({}, 6.0).max() < 1e-6


def test_pitch_stays_observable():
    # The fast part of dV/dt comes from the accelerometer with the estimate's gravity removed, so a
    # pitch error of the estimate would hide itself in it; the airspeed reveals it (the observer's
    # offset). Start 5° nose-up (the first sample is bumped) in steady flight: the error must decay
    # at the kp loop's rate, as it does without forward compensation.
    samples, mag_count = accelerating_level_flight(0.0, seconds=30.0)
    samples[0, 3] = -GRAVITY * np.sin(np.radians(5.0))
    samples[0, 5] = -GRAVITY * np.cos(np.radians(5.0))
    errors = {}
    for tau in (0.35, 0.0):
        errors[tau] = pitch_error_deg({"forwardAccelerationTau": tau}, 0.0, seconds=30.0, samples=samples,
                                      mag_count=mag_count)
    assert errors[0.35][0] == pytest.approx(5.0, abs=0.01)
    assert errors[0.35][-1] < 1.0  # from 5° in 30 s (without compensation: 0.76°)
    assert errors[0.35][-1] == pytest.approx(errors[0.0][-1], abs=0.1)


def test_constant_speed_with_noisy_airspeed_is_not_disturbed():
    errors = pitch_error_deg({}, 0.0, airspeed_noise=0.3, seed=3)
    # 0.3 m/s of white airspeed noise at 200 Hz: the filtered rate stays below ≈0.02 g
    assert errors[int(RATE_HZ):].std() < 0.05
    assert errors.max() < 1.0


@pytest.mark.parametrize("tau", [-1.0, float("nan")])
def test_bad_time_constant_is_refused(tau):
    from fastrot.estimator import ParameterError

    with pytest.raises(ParameterError, match="forwardAccelerationTau"):
        Estimator({"forwardAccelerationTau": tau})
