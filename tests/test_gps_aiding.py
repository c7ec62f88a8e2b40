"""gpsAiding: while the accelerometer's down vectors scatter over a revolution (a spin, where the
centripetal model omega x (V, 0, 0) is far off), and while the gyro calibration runs on a "down"
that is mostly that model's (a loop), the roll-pitch reference comes from the GPS velocity's change
against the accelerometer integrated in estimated earth axes.

The streams are exact (rigid motion, perfect sensors), so the only errors are the estimator's.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot import fmu
from fastrot.estimator import Estimator, ParameterError
from fastrot.metrics import attitude_error_deg
from seed_streams import STANDARD_GRAVITY, rotation_about
from test_fmu_behaviour import fmpy_simulate, quaternions, write_input_csv

H = 0.005  # 200 Hz
FIELD_NED = np.array([20.0, 0.0, 44.0])
PARAMETERS = {"magLatency": 0.0, "gyroCalibration": False}  # the attitude reference alone


def rotations_about_vertical(angles: np.ndarray) -> np.ndarray:
    cosine, sine = np.cos(angles), np.sin(angles)
    rotations = np.zeros((angles.size, 3, 3))
    rotations[:, 0, 0] = rotations[:, 1, 1] = cosine
    rotations[:, 1, 0], rotations[:, 0, 1] = sine, -sine
    rotations[:, 2, 2] = 1.0
    return rotations


def stream(body_in_turn: np.ndarray, turn_rate: float, velocity, duration: float, gps_latency: float = 0.1):
    """A rigid motion whose attitude is Rz(turn_rate t) body_in_turn, with velocity(t) NED: samples
    (N, 13) with a 4 Hz magnetometer and a 4 Hz GPS (each fix gps_latency old), the counters, the
    time, and the true attitude after each step."""
    time = np.arange(int(round(duration / H))) * H
    count = time.size
    turn = rotations_about_vertical(turn_rate * time)
    attitude = turn @ body_in_turn
    gyro = np.tile(body_in_turn.T @ np.array([0.0, 0.0, turn_rate]), (count, 1))
    velocity_now, acceleration = velocity(time)
    force_ned = acceleration - np.array([0.0, 0.0, STANDARD_GRAVITY])
    accel = np.einsum("nji,nj->ni", attitude, force_ned)
    mag = np.einsum("nji,j->ni", attitude, FIELD_NED)
    mag_count = (np.arange(count) // 50).astype(np.int32)
    gps_count = (np.arange(count) // 50 + 1).astype(np.int32)  # a fix at the first sample, then 4 Hz
    fix_time = (gps_count - 1) * 50 * H - gps_latency
    gps_velocity, _ = velocity(fix_time)
    airspeed = np.linalg.norm(velocity_now, axis=1)[:, None]
    samples = np.hstack((gyro, accel, mag, airspeed, gps_velocity))
    after = rotations_about_vertical(np.full(1, turn_rate * H))[0] @ attitude
    return samples, mag_count, gps_count, time, after


def flat_spin():
    """250 deg/s about the vertical, nose 45 deg down (45 deg of angle of attack), sinking at a
    steady 20 m/s: the specific force is gravity's alone, but omega x (V, 0, 0) is 86 m/s^2."""
    def velocity(time):
        return np.tile([0.0, 0.0, 20.0], (time.size, 1)), np.zeros((time.size, 3))
    return stream(rotation_about((0, 1, 0), math.radians(-45.0)), math.radians(250.0), velocity, 40.0)


def turn_at_angle_of_attack():
    """A level turn banked 45 deg at 20 m/s (28 deg/s) with the nose 8 deg above the velocity: the
    accelerometer's model misses omega x (0, 0, V sin 8 deg) there, but nothing scatters."""
    speed, bank = 20.0, math.radians(45.0)
    rate = STANDARD_GRAVITY * math.tan(bank) / speed

    def velocity(time):
        along = np.column_stack((np.cos(rate * time), np.sin(rate * time), np.zeros(time.size)))
        across = np.column_stack((-np.sin(rate * time), np.cos(rate * time), np.zeros(time.size)))
        return speed * along, speed * rate * across

    body = rotation_about((1, 0, 0), bank) @ rotation_about((0, 1, 0), math.radians(8.0))
    return stream(body, rate, velocity, 60.0)


def settled_error_deg(case, parameters, with_gps=True):
    samples, mag_count, gps_count, time, after = case
    if not with_gps:
        samples, gps_count = samples[:, :10], 0
    with Estimator({**PARAMETERS, **parameters}) as estimator:
        result = estimator.run(samples, mag_count, H, gps_count)
    return attitude_error_deg(result["dcm"], after)[time > 20.0]


def test_in_a_flat_spin_the_gps_reference_holds_the_attitude():
    """The accelerometer's compensated down turns with the body, 74 deg off, so the estimate wanders
    by 12 deg on average; the GPS sees a constant velocity, hence gravity alone."""
    without = settled_error_deg(flat_spin(), {"gpsAiding": False})
    aided = settled_error_deg(flat_spin(), {"gpsAiding": True})
    assert without.mean() > 8.0
    assert aided.max() < 0.1


def test_gps_fixes_change_nothing_where_the_accelerometer_agrees():
    """In the turn at 8 deg angle of attack the accelerometer's model is 1.8 deg off (its down
    vectors do not scatter: nothing turns a revolution), and that is left as it is: the GPS
    reference takes over only from a scattered accelerometer. Without fixes nothing changes either."""
    case = turn_at_angle_of_attack()
    off = settled_error_deg(case, {"gpsAiding": False})
    np.testing.assert_array_equal(settled_error_deg(case, {"gpsAiding": True}), off)
    np.testing.assert_array_equal(settled_error_deg(flat_spin(), {"gpsAiding": True}, with_gps=False),
                                  settled_error_deg(flat_spin(), {"gpsAiding": False}, with_gps=False))
    assert off.mean() == pytest.approx(1.8, abs=0.3)


def test_the_fix_is_taken_at_its_measurement_instant():
    """A spin that also speeds up its descent and drifts round a circle, so that the GPS velocity
    changes: with the fixes' real 0.1 s latency the reference is right, taken as fresh it is not."""
    def velocity(time):
        drift = 3.0 * np.column_stack((np.cos(0.5 * time), np.sin(0.5 * time), np.zeros(time.size)))
        drift_rate = 1.5 * np.column_stack((-np.sin(0.5 * time), np.cos(0.5 * time), np.zeros(time.size)))
        sink = np.column_stack((np.zeros(time.size), np.zeros(time.size), 20.0 + 4.0 * np.sin(0.7 * time)))
        sink_rate = np.column_stack((np.zeros(time.size), np.zeros(time.size), 2.8 * np.cos(0.7 * time)))
        return drift + sink, drift_rate + sink_rate

    case = stream(rotation_about((0, 1, 0), math.radians(-45.0)), math.radians(250.0), velocity, 40.0)
    right = settled_error_deg(case, {"gpsAiding": True, "gpsLatency": 0.1})
    wrong = settled_error_deg(case, {"gpsAiding": True, "gpsLatency": 0.0})
    assert right.max() < 0.1  # measured 0.03 deg
    assert wrong.max() > 0.5  # measured 0.96 deg


def test_parameters_and_inputs_are_checked():
    with pytest.raises(ParameterError, match="gpsAiding"):
        Estimator({"gpsAiding": 2})
    with pytest.raises(ParameterError, match="gpsLatency"):
        Estimator({"gpsLatency": -0.1})
    samples, mag_count, gps_count, _, _ = flat_spin()
    samples = samples[:3].copy()
    samples[1, 11] = np.nan
    with Estimator() as estimator:
        result = estimator.run(samples, mag_count[:3], H, gps_count[:3])
    assert list(result["status"]) == [0, 1, 0]
    assert any("gpsVelocity" in message for message in estimator.messages)


@pytest.mark.parametrize("fmi_version", [2, 3])
def test_fmpy_simulate_takes_the_gps_inputs(fmi_version, tmp_path):
    """The flat spin as a CSV with the GPS columns and both counters, through `fmpy simulate`: the
    same estimate as Estimator.run, which the GPS reference has changed by then."""
    samples, mag_count, gps_count, _, _ = flat_spin()
    count = 800  # 4 s: the accelerometer is judged scattered after its first revolutions
    write_input_csv(tmp_path / "spin.csv", samples, {"magCount": mag_count, "gpsCount": gps_count}, H, count)
    simulated = quaternions(fmpy_simulate(fmu.build(fmi_version), tmp_path / "spin.csv", tmp_path / "out.csv", H,
                                          count - 1, ["q[1]", "q[2]", "q[3]", "q[4]"]))
    with Estimator(fmi_version=fmi_version) as estimator:
        aided = estimator.run(samples[: count - 1], mag_count[: count - 1], H, gps_count[: count - 1])["q"]
    with Estimator({"gpsAiding": False}, fmi_version=fmi_version) as estimator:
        unaided = estimator.run(samples[: count - 1], mag_count[: count - 1], H, gps_count[: count - 1])["q"]
    np.testing.assert_allclose(simulated[1:], aided, rtol=0, atol=1e-9)
    assert np.abs(aided[-1] - unaided[-1]).max() > 0.01


def pitch_loops(angle_of_attack_deg: float = 4.0):
    """Level flight at 30 m/s for 5 s, then loops at a steady 70 deg/s with the nose 4 deg above
    the velocity (as a glider's loops need lift): omega x (V, 0, 0) is 37 m/s^2, more than g, and
    misses omega x (0, 0, V sin 4 deg), 2.6 m/s^2, all round the loop. Samples as stream()'s."""
    speed, rate, start = 30.0, math.radians(70.0), 5.0
    alpha = math.radians(angle_of_attack_deg)
    time = np.arange(int(round(30.0 / H))) * H
    count = time.size

    def path(at):  # flight-path angle, velocity and acceleration (NED) at times `at`
        gamma = rate * np.clip(at - start, 0.0, None)
        turning = (at > start)[:, None]
        velocity = speed * np.column_stack((np.cos(gamma), np.zeros(at.size), -np.sin(gamma)))
        acceleration = turning * speed * rate * np.column_stack((-np.sin(gamma), np.zeros(at.size), -np.cos(gamma)))
        return gamma, velocity, acceleration

    def pitched(angles):  # body -> NED for a pure pitch
        rotations = np.zeros((angles.size, 3, 3))
        rotations[:, 0, 0] = rotations[:, 2, 2] = np.cos(angles)
        rotations[:, 0, 2], rotations[:, 2, 0] = np.sin(angles), -np.sin(angles)
        rotations[:, 1, 1] = 1.0
        return rotations

    gamma, _, acceleration = path(time)
    attitude = pitched(gamma + alpha)
    gyro = np.column_stack((np.zeros(count), np.where(time >= start, rate, 0.0), np.zeros(count)))
    accel = np.einsum("nji,nj->ni", attitude, acceleration - np.array([0.0, 0.0, STANDARD_GRAVITY]))
    mag = np.einsum("nji,j->ni", attitude, FIELD_NED)
    mag_count = (np.arange(count) // 50).astype(np.int32)
    gps_count = (np.arange(count) // 50 + 1).astype(np.int32)
    _, gps_velocity, _ = path((gps_count - 1) * 50 * H - 0.1)
    samples = np.hstack((gyro, accel, mag, np.full((count, 1), speed), gps_velocity))
    after = pitched(path(time + H)[0] + alpha)
    return samples, mag_count, gps_count, time, after


def test_while_calibrating_in_loops_the_gps_reference_stands_in_for_the_model():
    """In the loops the accelerometer's down does not scatter (it agrees with itself all round), but
    it is mostly the centripetal model's, and that model's error is the angle of attack times the
    rate: read by Eq. 7 as gyro error. While the calibration runs, the GPS reference takes over;
    without the calibration the accelerometer keeps the attitude, as in the turn above."""
    case = pitch_loops()
    calibrating = {"gyroCalibration": True}
    accelerometer = settled_error_deg(case, {**calibrating, "gpsAiding": False})
    aided = settled_error_deg(case, {**calibrating, "gpsAiding": True})
    assert accelerometer.mean() > 1.5
    assert aided.mean() < 0.3 * accelerometer.mean()
    np.testing.assert_array_equal(settled_error_deg(case, {"gpsAiding": True}),
                                  settled_error_deg(case, {"gpsAiding": False}))
