"""The seed's equations and bench results, reproduced through the built estimator FMU, and the
definitions they rest on (spin rate, gain boost, initialisation, centripetal compensation).

Each test drives fastrot.estimator.Estimator (the DcmEstimator FMU through fmpy) with a closed-form
turntable stream from seed_streams: rotation about the earth vertical, gyro axes tilted 1.5 deg from
an accelerometer zeroed at power-up, as in the seed's bench tests. Every extension under test is
also run switched off (or replaced by its predecessor), so each test fails if the extension is
missing or wrong. Cross-checked against an independent implementation of the seed's equations.
"""

import math

import numpy as np
import pytest

from fastrot.estimator import Estimator
from fastrot.metrics import attitude_error_deg
from seed_streams import STANDARD_GRAVITY, rotation_about, steady_spin, turntable_stream

TILT = math.radians(1.5)  # the seed's board tilt on the platter
RPM = 2.0 * math.pi / 60.0  # rad/s per revolution per minute

# The 2010 DCM with the seed's gains: no fast-rotation extension, so a test switches on only the
# one it examines.
DCM_2010 = {
    "kpRollPitch": 0.15,
    "kiRollPitch": 0.0,
    "kpYaw": 0.15,
    "kiYaw": 0.0,
    "dizzyProof": False,
    "variableGain": False,
    "gyroCalibration": False,
    "rotationUpdate": 2,
    "magLatencyCompensation": False,
    "magLevelFromAccel": False,
    "gpsAiding": False,
    "magLatency": 0.0,
}


def run(stream, **parameters):
    """Feed the whole stream to a fresh estimator; returns the dict of output arrays."""
    estimator = Estimator(parameters={**DCM_2010, **parameters}, fmi_version=2)
    return estimator.run(stream.samples, stream.mag_count, stream.h)


def tilt_error(result):
    """Angle (rad) between the estimated down axis (the DCM's bottom row) and the accelerometer's
    down, which is the body z axis: the accelerometer was zeroed on the tilted board."""
    bottom_row = result["dcm"][:, 2, :]
    return np.arctan2(np.hypot(bottom_row[:, 0], bottom_row[:, 1]), bottom_row[:, 2])


def heading_error_deg(result, stream):
    """Estimated minus true heading (deg), unwrapped so that a slip through 360 deg shows."""
    return np.degrees(np.unwrap(result["euler"][:, 2] - stream.heading_after))


@pytest.mark.parametrize("rate_dps", [2.0, 8.0, 20.0, 100.0, 468.0])
def test_equation_3_steady_roll_pitch_error(rate_dps):
    """Eq. 3: with proportional feedback only, the tilt error settles at tilt w / sqrt(Kp^2 + w^2)."""
    rate = math.radians(rate_dps)
    kp = 0.15
    # 60 s is 9 time constants 1/Kp: the start-up spiral (Eq. 2) has decayed to 1e-4 of its size.
    stream = steady_spin(rate, 60.0, 200.0, tilt=TILT)
    error = tilt_error(run(stream, kpRollPitch=kp))
    steady = error[stream.time > 50.0]
    expected = TILT * rate / math.hypot(kp, rate)
    assert np.ptp(steady) < 0.01 * expected, "the error has not settled to a fixed point"
    assert steady.mean() == pytest.approx(expected, rel=0.02)


def fit_linear_orbit(time, orbit):
    """Fit dz/dt = lam (z - c) to a complex trajectory z(t); returns (lam, c).

    Eq. 5 is linear in the integral term, so its solution is exactly such a spiral about c (with
    Kp > 0 it slowly contracts, Re lam < 0, so a circle fit would be biased). Central differences
    on a 1 s grid average out the ripple at the spin frequency.
    """
    rate = np.gradient(orbit, time)
    design = np.column_stack((orbit, np.ones_like(orbit)))
    (lam, offset), *_ = np.linalg.lstsq(design, rate, rcond=None)
    return lam, -offset / lam


def test_equation_6_integrator_precession():
    """Eq. 6: without the dizzy-proof freeze the integral term orbits -w*tilt at Ki/w."""
    rate, ki = 4.0, 0.05  # w >> Kp = 0.15, as Eq. 4 assumes
    stream = steady_spin(rate, 120.0, 200.0, tilt=TILT)
    result = run(stream, kiRollPitch=ki)
    drift = result["gyro_drift"]
    centre_expected = rate * TILT
    assert np.hypot(drift[-1, 0], drift[-1, 1]) > 0.5 * centre_expected, "the integral term did not move"

    once_a_second = slice(None, None, 200)
    time = stream.time[once_a_second]
    orbit = drift[once_a_second, 0] + 1j * drift[once_a_second, 1]
    settled = time > 30.0  # the Kp transient (Eq. 2) is over
    lam, centre = fit_linear_orbit(time[settled], orbit[settled])
    assert abs(centre) == pytest.approx(centre_expected, rel=0.05)
    assert abs(lam.imag) == pytest.approx(ki / rate, rel=0.05)
    # The integrator cancels the tilt's gyro signal: the centre is minus the roll-pitch gyro rates.
    gyro_xy = stream.samples[0, 0] + 1j * stream.samples[0, 1]
    assert abs(centre + gyro_xy) < 0.05 * centre_expected


@pytest.mark.parametrize("dizzy_proof", [False, True])
def test_figures_1_and_8_dizzy_after_a_long_spin(dizzy_proof):
    """Figures 1 vs 8: ten minutes at 78 RPM, then stop. Integrators running through the spin store
    a precessed error that makes the board "dizzy" after the stop; frozen, they store nothing."""
    spin = 78.0 * RPM
    # Spin up in 2 s, hold to 600 s, coast to rest in 5 s, then two minutes at rest. 40 Hz is the
    # 2011 board's rate.
    stream = turntable_stream([0.0, 2.0, 600.0, 605.0], [0.0, spin, spin, 0.0], 725.0, 40.0, tilt=TILT)
    result = run(stream, kiRollPitch=0.0087, dizzyProof=dizzy_proof)
    error = np.degrees(tilt_error(result))
    at_rest = stream.time >= 605.0
    error_at_stop = error[at_rest][0]  # the Eq. 3 offset the spin leaves; it decays at Kp
    worst_at_rest = error[at_rest].max()
    # 10 s after the stop (1.5 / Kp) the Eq. 3 offset is down to a fifth; what remains is dizziness.
    worst_settled = error[stream.time >= 615.0].max()
    if dizzy_proof:
        assert worst_at_rest <= error_at_stop + 0.05, "the error grew after the stop"
        assert worst_settled < 1.0
    else:
        assert worst_at_rest > 10.0


@pytest.mark.parametrize("dizzy_proof", [False, True])
def test_integrators_hold_for_one_time_constant_after_a_fast_rotation(dizzy_proof):
    """fastrot's addition to dizzy-proofing: after the spin slows below spinRateLimit the
    integrators keep holding for 1 / kp, while the proportional loop removes the error the spin
    left (the tilt's Eq. 3 offset here), so that it is not learnt as a drift."""
    spin = math.radians(100.0)
    # up in 1 s, hold to 10 s, coast to rest in 1 s (below 20 deg/s from 10.8 s), then at rest
    stream = turntable_stream([0.0, 1.0, 10.0, 11.0], [0.0, spin, spin, 0.0], 25.0, 200.0, tilt=TILT)
    result = run(stream, kiRollPitch=0.0087, dizzyProof=dizzy_proof)
    frozen, drift = result["integrators_frozen"].astype(bool), result["gyro_drift"]
    slowed = stream.time[np.flatnonzero(stream.rate > math.radians(20.0))[-1] + 1]
    held_until = slowed + 1.0 / DCM_2010["kpRollPitch"]
    if not dizzy_proof:
        assert not frozen.any()
        assert np.abs(drift[stream.time <= 10.0]).max() > 1e-5  # the spin's precessing error, stored
        return
    during = (stream.time > 2.0) & (stream.time < held_until - 0.01)
    assert frozen[during].all()
    assert np.array_equal(drift[during], np.broadcast_to(drift[during][0], drift[during].shape))
    after = stream.time > held_until + 0.01
    assert not frozen[after].any()
    assert np.abs(drift[after][-1] - drift[during][-1]).max() > 1e-5  # and integrate again


def test_variable_gain_holds_heading_at_500_dps_with_scale_error():
    """500 deg/s with a +5 % yaw-gyro scale error (25 deg/s of gyro error). The sine-form heading
    feedback gives at most kpYaw = 0.15 rad/s of correction: the heading slips. Boosted x10, the
    error settles where the feedback cancels the gyro error: the seed's linear 0.436 / 1.5 rad =
    16.7 deg, asin(0.436 / 1.5) = 16.9 deg in the sine form."""
    stream = steady_spin(math.radians(500.0), 40.0, 200.0, tilt=TILT, gyro_scale_error=(0.0, 0.0, 0.05),
                         mag_latency=0.0)
    # dizzyProof freezes the yaw integrator, which would otherwise learn the gyro error away.
    constant = heading_error_deg(run(stream, dizzyProof=True, kiYaw=0.0087), stream)
    assert constant[-1] > 360.0, "constant gain should slip through full turns"
    boosted = heading_error_deg(run(stream, dizzyProof=True, kiYaw=0.0087, variableGain=True), stream)
    steady = boosted[stream.time > 30.0]
    assert steady.mean() == pytest.approx(16.7, abs=0.5)
    assert np.ptp(steady) < 1.0


@pytest.mark.parametrize("rotation_update", [0, 1, 2])
def test_gyro_calibration_and_rotation_update(rotation_update):
    """Figures 10 and 12 at 40 Hz, 500 deg/s, yaw gyro +5 %: the calibration (Eq. 7) drives the
    feedback to zero, so the gain absorbs whatever rotation the update loses. The first-order
    update (Eq. 8) turns by atan(theta) instead of theta, so the gain settles tan(theta)/theta
    high (1.6 %); the boost of Eq. 9 and the exact map calibrate to 1/1.05."""
    rate, sample_rate = math.radians(500.0), 40.0
    stream = steady_spin(rate, 90.0, sample_rate, tilt=TILT, gyro_scale_error=(0.0, 0.0, 0.05))
    result = run(stream, gyroCalibration=True, variableGain=True, dizzyProof=True, kiYaw=0.0087,
                 magLatencyCompensation=True, magLatency=0.085, rotationUpdate=rotation_update)
    error_pct = 100.0 * (result["gyro_gain"][-1, 2] * 1.05 - 1.0)
    if rotation_update == 0:
        theta = rate / sample_rate
        assert error_pct == pytest.approx(1.6, abs=0.2)
        assert error_pct == pytest.approx(100.0 * (math.tan(theta) / theta - 1.0), abs=0.1)
    else:
        assert abs(error_pct) < 0.1


@pytest.mark.parametrize(
    "latency, compensated",
    [(0.085, False), (0.085, True), (0.0875, True)],  # 17 and 17.5 steps of 5 ms
)
def test_magnetometer_latency(latency, compensated):
    """85 ms of magnetometer latency at 500 deg/s: uncompensated, the heading lags by the rotation
    during the latency, 42.5 deg; rotated with the attitude at its measurement instant (interpolated
    between stored attitudes), the sample fits the estimate again. 4 Hz magnetometer, 200 Hz IMU."""
    rate = math.radians(500.0)
    stream = steady_spin(rate, 30.0, 200.0, tilt=TILT, mag_latency=latency)
    result = run(stream, variableGain=True, dizzyProof=True, kiYaw=0.0087, magLatency=latency,
                 magLatencyCompensation=compensated)
    steady = heading_error_deg(result, stream)[stream.time > 20.0]
    if compensated:
        assert np.abs(steady).max() <= 0.5
    else:
        assert steady.mean() == pytest.approx(-math.degrees(rate * latency), abs=1.0)
        assert -steady.mean() == pytest.approx(42.5, abs=1.0)



def test_start_mid_spin_with_a_delayed_magnetometer():
    """Starting at 500 deg/s, the first magnetometer samples are older than any stored attitude:
    they are seen through the attitude carried back by the gyro, so the heading starts right and
    is not kicked by a stale comparison (a level board, so that no tilt transient mixes in)."""
    latency = 0.085
    stream = steady_spin(math.radians(500.0), 2.0, 200.0, tilt=0.0, mag_latency=latency)
    result = run(stream, variableGain=True, dizzyProof=True, kiYaw=0.0087, magLatency=latency,
                 magLatencyCompensation=True)
    assert np.abs(heading_error_deg(result, stream)).max() <= 0.5


@pytest.mark.parametrize("sample_rate, stop_time", [(200.0, 0.5), (40.0, 3.0)])
def test_stopping_a_fast_rotation_leaves_no_error(sample_rate, stop_time):
    """Stopping from 500 deg/s (a glider's roll stopped in 0.5 s; the record player's 3 s coast at
    the 2011 board's 40 Hz): integrating each gyro sample as a constant rate over the step would
    over-rotate by 1/2 alpha h^2 per step while slowing (1.2 and 3.6 deg by the stop); the
    estimator carries the rate's trend across the step, so the heading stays right."""
    rate = math.radians(500.0)
    stream = turntable_stream([0.0, 1.0, 30.0, 30.0 + stop_time], [0.0, rate, rate, 0.0], 40.0 + stop_time,
                              sample_rate, tilt=0.0, mag_latency=0.085)
    result = run(stream, variableGain=True, dizzyProof=True, gyroCalibration=True, kiYaw=0.0087,
                 magLatency=0.085, magLatencyCompensation=True)
    error = heading_error_deg(result, stream)
    error -= 360.0 * np.round(error / 360.0)
    assert np.abs(error[stream.time >= 30.0]).max() < 0.2
    # nor does the calibration learn a bias from the deceleration
    assert result["gyro_gain"][-1, 2] == pytest.approx(1.0, abs=1e-4)

# ---- The definitions the equations rest on -------------------------------------------------------


@pytest.mark.parametrize("rate_dps", [30.0, 100.0, 300.0, 500.0])
def test_gain_boost_follows_the_gyro_spin_rate_without_feedback(rate_dps):
    """The seed's variable gain: x1 up to 50 deg/s, then rate / 50 deg/s, at most x10. The rate is
    the gain-corrected gyro's alone: with a +5 % yaw scale error the feedback settles at -5 % of
    the rate, which must not enter the spin rate (it would shrink the boost that produces it)."""
    rate = math.radians(rate_dps)
    # 40 s: six time constants of the unboosted yaw loop (1 / kpYaw), so the feedback has settled.
    stream = steady_spin(rate, 40.0, 200.0, tilt=0.0, gyro_scale_error=(0.0, 0.0, 0.05), mag_latency=0.0)
    result = run(stream, variableGain=True, dizzyProof=True, kiYaw=0.0087)
    gyro_rate = np.linalg.norm(stream.samples[-1, 0:3])
    assert result["spin_rate"][-1] == pytest.approx(gyro_rate, rel=1e-12)
    expected_boost = min(max(gyro_rate / math.radians(50.0), 1.0), 10.0)
    assert result["gain_boost"][-1] == pytest.approx(expected_boost, rel=1e-12)
    # The feedback is really there (it cancels the gyro error) and really left out.
    assert result["feedback"][-1, 2] == pytest.approx(-0.05 * rate, rel=0.05)


def zyx_dcm(roll, pitch, yaw):
    """Body-to-NED rotation of aerospace ZYX Euler angles."""
    return rotation_about((0, 0, 1), yaw) @ rotation_about((0, 1, 0), pitch) @ rotation_about((1, 0, 0), roll)


def test_initialisation_from_the_first_sample():
    """Roll and pitch come from the first accelerometer sample, yaw from the magnetometer (against
    the declination). Without a magnetometer yaw starts at 0 (north), and the first magnetometer
    sample then sets it outright."""
    roll, pitch, yaw, declination = math.radians(20.0), math.radians(-10.0), math.radians(60.0), 0.1
    attitude = zyx_dcm(roll, pitch, yaw)
    field = np.array([20.0 * math.cos(declination), 20.0 * math.sin(declination), 44.0])
    accel = attitude.T @ np.array([0.0, 0.0, -STANDARD_GRAVITY])
    mag = attitude.T @ field
    still = np.zeros(3)

    with_mag = Estimator(parameters={"magDeclination": declination}, fmi_version=2)
    with_mag.step(still, accel, mag, 0, 0.0, 0.005)
    np.testing.assert_allclose(with_mag.euler, [roll, pitch, yaw], atol=1e-9)

    without_mag = Estimator(parameters={"magDeclination": declination}, fmi_version=2)
    without_mag.step(still, accel, still, 0, 0.0, 0.005)
    np.testing.assert_allclose(without_mag.euler, [roll, pitch, 0.0], atol=1e-9)
    without_mag.step(still, accel, mag, 1, 0.0, 0.005)
    np.testing.assert_allclose(without_mag.euler, [roll, pitch, yaw], atol=1e-9)


def test_centripetal_compensation_in_a_coordinated_turn():
    """A steady coordinated turn banked 30 deg at 20 m/s: the accelerometer reads straight down the
    body z axis, as if level. Removing Omega x (V, 0, 0) recovers gravity, so the bank is held;
    without the airspeed the estimate is pulled off the true attitude."""
    bank, airspeed, h = math.radians(30.0), 20.0, 0.005
    turn_rate = STANDARD_GRAVITY * math.tan(bank) / airspeed
    time = np.arange(int(60.0 / h)) * h
    count = len(time)
    field = np.array([20.0, 0.0, 44.0])
    # Truth R(t) = Rz(turn_rate t) Rx(bank): body rates R^T (0, 0, turn_rate), constant.
    gyro = np.tile([0.0, turn_rate * math.sin(bank), turn_rate * math.cos(bank)], (count, 1))
    accel = np.tile([0.0, 0.0, -STANDARD_GRAVITY / math.cos(bank)], (count, 1))
    heading = turn_rate * time
    rotation_z = np.zeros((count, 3, 3))
    rotation_z[:, 0, 0] = rotation_z[:, 1, 1] = np.cos(heading)
    rotation_z[:, 1, 0] = np.sin(heading)
    rotation_z[:, 0, 1] = -np.sin(heading)
    rotation_z[:, 2, 2] = 1.0
    truth = rotation_z @ rotation_about((1, 0, 0), bank)  # at each sample instant
    mag = np.einsum("nji,j->ni", truth, field)  # R^T field
    mag_count = (np.arange(count) // 50).astype(np.int32)  # 4 Hz, no latency
    # The estimate after consuming sample k is the attitude one step later.
    truth_after = rotation_about((0, 0, 1), turn_rate * h) @ truth
    for airspeed_input, should_hold in ((airspeed, True), (0.0, False)):
        samples = np.hstack((gyro, accel, mag, np.full((count, 1), airspeed_input)))
        estimate = Estimator(parameters={"magLatency": 0.0}, fmi_version=2).run(samples, mag_count, h)
        worst = attitude_error_deg(estimate["dcm"], truth_after).max()
        if should_hold:
            assert worst < 0.1
        else:
            assert worst > 5.0
