"""The sensor model: its error terms recovered from generated data, determinism, and the seed's power-up tilt."""

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from fastrot.plant import STANDARD_GRAVITY, Truth
from fastrot.sensors import SensorModel, ideal_config
from fastrot.turntable import RPM, Turntable

IMU_RATE = 200.0


def ideal(**overrides):
    return {**ideal_config(), **overrides}


def run_inputs(model, rates=None, forces=None, rate=IMU_RATE):
    """Feed rows of body rates / specific forces (held dcm = I) and return the (N, 10) readings
    (gyro, accel, mag, airspeed; no GPS)."""
    count = len(rates if rates is not None else forces)
    truth = Truth()
    out = np.empty((count, 10))
    for k in range(count):
        truth.time = k / rate
        if rates is not None:
            truth.body_rate[...] = rates[k]
        if forces is not None:
            truth.specific_force[...] = forces[k]
        out[k] = model.sample(truth).values[:10]
    return out


def run_turntable(table, model, duration_s, rate=IMU_RATE):
    rows, counts, times = [], [], []
    for k in range(int(round(duration_s * rate)) + 1):
        time = k / rate
        table.advance(time)
        sample = model.sample(table.truth)
        rows.append(sample.values.copy())
        counts.append(sample.mag_count)
        times.append(time)
    return np.array(times), np.array(rows), np.array(counts)


def fit_affine(inputs, readings):
    """Least-squares M, b with readings ≈ M·inputs + b."""
    design = np.hstack([inputs, np.ones((len(inputs), 1))])
    solution, *_ = np.linalg.lstsq(design, readings, rcond=None)
    return solution[:3].T, solution[3]


def test_fitted_gyro_matrix_and_bias_match_the_drawn_chip():
    # datasheet defaults (drawn scale, cross-axis, bias; noise; quantisation), offsets not zeroed
    model = SensorModel({"gyro_power_up_calibration": False, "gyro_bias_walk_dps_per_sqrt_s": 0.0}, seed=3, imu_rate_hz=IMU_RATE)
    rates = np.random.default_rng(0).uniform(-np.radians(300), np.radians(300), size=(20000, 3))
    matrix, bias = fit_affine(rates, run_inputs(model, rates=rates)[:, 0:3])
    assert np.max(np.abs(model.true_gyro_matrix - np.eye(3))) > 0.005  # there is something to find
    np.testing.assert_allclose(matrix, model.true_gyro_matrix, atol=2e-5)
    np.testing.assert_allclose(bias, model.true_gyro_bias, atol=5e-5)
    np.testing.assert_allclose(model.true_gyro_scale, np.array(model.config["gyro_scale_pct"]) / 100.0)


def test_fitted_accel_matrix_and_bias_match_the_configured_chip():
    config = {
        "accel_power_up_calibration": False, "accel_bias_walk_mps2_per_sqrt_s": 0.0,
        "accel_scale_pct": [2.0, -1.0, 0.5], "accel_cross_axis_pct": [[0, 0.5, -0.3], [0.2, 0, 1.0], [-1.2, 0.4, 0]],
        "accel_bias_mps2": [0.3, -0.2, 0.6],
    }
    model = SensorModel(config, seed=3, imu_rate_hz=IMU_RATE)
    forces = np.random.default_rng(1).uniform(-30.0, 30.0, size=(20000, 3))
    matrix, bias = fit_affine(forces, run_inputs(model, forces=forces)[:, 3:6])
    expected = np.eye(3) + np.diag([0.02, -0.01, 0.005]) + np.array(config["accel_cross_axis_pct"]) / 100.0
    # five standard errors of the fit: noise σ = density·√(rate/2) ≈ 0.039 m/s² over 20000 samples
    sigma = model.config["accel_noise_density_mps2_per_sqrt_hz"] * math.sqrt(IMU_RATE / 2) / math.sqrt(len(forces))
    np.testing.assert_allclose(matrix, expected, atol=5 * sigma / forces.std())
    np.testing.assert_allclose(bias, [0.3, -0.2, 0.6], atol=5 * sigma)


def one_sided_psd(signal, rate, segment=512):
    """Averaged periodogram (Welch, rectangular window, no overlap), per channel."""
    usable = len(signal) // segment * segment
    pieces = signal[:usable].reshape(-1, segment, signal.shape[1])
    pieces = pieces - pieces.mean(axis=1, keepdims=True)
    spectrum = np.abs(np.fft.rfft(pieces, axis=1)) ** 2 * 2.0 / (rate * segment)
    return spectrum.mean(axis=0)[1:-1]  # without DC and Nyquist


@pytest.mark.parametrize("rate", [200.0, 40.0])
def test_noise_density_recovered_from_the_spectrum(rate):
    model = SensorModel(
        ideal(gyro_noise_density_dps_per_sqrt_hz=0.005, accel_noise_density_mps2_per_sqrt_hz=0.004), seed=5, imu_rate_hz=rate
    )
    readings = run_inputs(model, rates=np.zeros((2**15, 3)), rate=rate)
    gyro_density = np.sqrt(one_sided_psd(readings[:, 0:3], rate).mean(axis=0))
    accel_density = np.sqrt(one_sided_psd(readings[:, 3:6] - [0, 0, -STANDARD_GRAVITY], rate).mean(axis=0))
    np.testing.assert_allclose(np.degrees(gyro_density), 0.005, rtol=0.02)
    np.testing.assert_allclose(accel_density, 0.004, rtol=0.02)


def test_bias_random_walk_recovered_from_increments():
    model = SensorModel(
        ideal(gyro_bias_walk_dps_per_sqrt_s=0.01, accel_bias_walk_mps2_per_sqrt_s=0.002), seed=6, imu_rate_hz=IMU_RATE
    )
    readings = run_inputs(model, rates=np.zeros((40000, 3)))
    steps = np.diff(readings, axis=0) * math.sqrt(IMU_RATE)
    np.testing.assert_allclose(np.degrees(steps[:, 0:3].std(axis=0)), 0.01, rtol=0.03)
    np.testing.assert_allclose(steps[:, 3:6].std(axis=0), 0.002, rtol=0.03)
    assert np.degrees(np.abs(readings[-1, 0:3])).max() > 0.05  # it wanders: ~0.01·√200 s


def test_power_up_calibration_removes_offsets_and_reads_level_at_the_power_up_tilt():
    config = {"power_up_roll_deg": 2.0, "power_up_pitch_deg": -1.0, "gyro_noise_density_dps_per_sqrt_hz": 0.0,
              "gyro_bias_walk_dps_per_sqrt_s": 0.0, "gyro_lsb_dps": 0.0, "accel_noise_density_mps2_per_sqrt_hz": 0.0,
              "accel_bias_walk_mps2_per_sqrt_s": 0.0, "accel_lsb_mps2": 0.0}
    model = SensorModel(config, seed=11, imu_rate_hz=IMU_RATE)  # drawn chip: ±20 °/s, ±50/80 mg, ±3 %
    roll, pitch = math.radians(2.0), math.radians(-1.0)
    at_tilt = -STANDARD_GRAVITY * np.array([-math.sin(pitch), math.sin(roll) * math.cos(pitch), math.cos(roll) * math.cos(pitch)])
    readings = run_inputs(model, rates=np.zeros((3, 3)), forces=np.tile(at_tilt, (3, 1)))
    assert np.abs(model.true_gyro_bias).max() > math.radians(1.0)
    np.testing.assert_allclose(readings[:, 0:3], 0.0, atol=1e-15)
    np.testing.assert_allclose(readings[:, 3:6], [[0, 0, -STANDARD_GRAVITY]] * 3, atol=1e-12)


def test_seed_power_up_tilt_on_a_horizontal_spin():
    # The seed's bench: the board sits 1.5° tilted on the platter, was powered up like that, spins
    # at 78 RPM. Roll and pitch gyros read tilt × spin rate; the accelerometer says level.
    table = Turntable(speed_profile=[{"time_s": 0, "rpm": 0}, {"time_s": 2, "rpm": 78}], board_roll_deg=1.5,
                      earth_rotation=False)
    model = SensorModel(ideal(power_up_roll_deg=1.5), seed=1, imu_rate_hz=IMU_RATE)
    _, readings, _ = run_turntable(table, model, 10.0)
    spin = 78 * RPM
    cross = np.hypot(readings[-1, 0], readings[-1, 1])
    assert cross == pytest.approx(spin * math.sin(math.radians(1.5)), rel=1e-9)
    assert cross / readings[-1, 2] == pytest.approx(math.tan(math.radians(1.5)), rel=1e-9)  # ≈ the tilt in rad
    np.testing.assert_allclose(readings[400:, 3:6], np.tile([0, 0, -STANDARD_GRAVITY], (len(readings) - 400, 1)), atol=1e-12)
    # without the tilted power up the accelerometer sees the tilt instead
    table.advance(0.0)
    honest = SensorModel(ideal(), seed=1, imu_rate_hz=IMU_RATE).sample(table.truth)
    assert honest.accel[1] == pytest.approx(-STANDARD_GRAVITY * math.sin(math.radians(1.5)), rel=1e-6)


@pytest.mark.parametrize("rate, latency", [(200.0, 0.0873), (40.0, 0.085)])
def test_magnetometer_latency_is_exact_and_recovered(rate, latency):
    rpm = 500.0 / 6.0  # 500 °/s
    config = ideal(mag_latency_s=latency, mag_declination_deg=10.0, mag_inclination_deg=65.0, mag_intensity_ut=48.0)
    spinning = dict(speed_profile=[{"time_s": 0, "rpm": rpm}], board_roll_deg=3.0, earth_rotation=False)
    model = SensorModel(config, seed=2, imu_rate_hz=rate)
    times, readings, counts = run_turntable(Turntable(**spinning), model, 5.0, rate=rate)
    delivered = np.flatnonzero(np.diff(counts, prepend=0))
    reference = Turntable(**spinning)
    field_ned = model.earth_field_ned
    recovered = []
    for index in delivered[1:]:  # the first sample predates the run and holds the first attitude
        reference.advance(times[index] - latency)
        np.testing.assert_allclose(readings[index, 6:9], reference.truth.dcm.T @ field_ned, atol=1e-9)
        # Latency recovered from the data: rotated to earth with the attitude at delivery, the old
        # sample's field points ahead of the true field by the rotation during the latency.
        reference.advance(times[index])
        measured_ned = reference.truth.dcm @ readings[index, 6:9]
        lead = math.atan2(measured_ned[1], measured_ned[0]) - math.atan2(field_ned[1], field_ned[0])
        recovered.append(math.remainder(lead, 2 * math.pi) / math.radians(500.0))
    assert np.mean(recovered) == pytest.approx(latency, abs=1e-9)


def test_magnetometer_rate_counter_and_hold():
    model = SensorModel(ideal(mag_noise_ut=0.2), seed=4, imu_rate_hz=IMU_RATE)
    table = Turntable(speed_profile=[{"time_s": 0, "rpm": 45}])
    times, readings, counts = run_turntable(table, model, 20.0)
    changes = np.flatnonzero(np.diff(counts, prepend=0))
    np.testing.assert_allclose(np.diff(times[changes]), 0.25, atol=1e-12)
    assert counts[-1] == 81 and counts[0] == 1
    for start, end in zip(changes[:-1], changes[1:]):
        assert np.all(readings[start:end, 6:9] == readings[start, 6:9])  # held between deliveries
    model = SensorModel(ideal(mag_rate_hz=3.0), seed=4, imu_rate_hz=IMU_RATE)  # not a divisor of 200 Hz
    _, _, counts = run_turntable(Turntable(), model, 30.0)
    assert counts[-1] == 91


def gps_flight(config, duration_s=20.0):
    """A truth whose NED velocity changes smoothly, v = (10 + t, 5 sin t, 2 cos 0.5 t), sampled by
    `config`'s model: (times, GPS velocity readings, fix counters, the velocity function)."""
    def velocity(t):
        return np.array([10.0 + t, 5.0 * math.sin(t), 2.0 * math.cos(0.5 * t)])

    model = SensorModel(config, seed=5, imu_rate_hz=IMU_RATE)
    truth = Truth()
    times, readings, counts = [], [], []
    for k in range(int(duration_s * IMU_RATE) + 1):
        truth.time = k / IMU_RATE
        truth.velocity_ned[...] = velocity(truth.time)
        sample = model.sample(truth)
        times.append(truth.time)
        readings.append(sample.gps_velocity.copy())
        counts.append(sample.gps_count)
    return np.array(times), np.array(readings), np.array(counts), velocity


def test_gps_fixes_carry_the_velocity_of_their_measurement_instant():
    times, readings, counts, velocity = gps_flight(ideal(gps_rate_hz=4.0, gps_latency_s=0.1234))
    fixes = np.flatnonzero(np.diff(counts, prepend=0))
    np.testing.assert_allclose(np.diff(times[fixes]), 0.25, atol=1e-12)
    assert counts[0] == 1 and counts[-1] == 81
    for first, index in enumerate(fixes):
        if times[index] < 0.1234:
            continue  # before the first truth: its velocity is held
        # linear interpolation between 5 ms steps of a smooth velocity: second order in the step
        np.testing.assert_allclose(readings[index], velocity(times[index] - 0.1234), atol=2e-5)
        end = fixes[first + 1] if first + 1 < len(fixes) else len(times)
        assert np.all(readings[index:end] == readings[index])  # held until the next fix


def test_gps_noise_recovered_and_no_gps_by_default():
    times, readings, counts, velocity = gps_flight(ideal(gps_rate_hz=10.0, gps_velocity_noise_mps=[0.05, 0.05, 0.1]),
                                                   duration_s=300.0)
    fixes = np.flatnonzero(np.diff(counts, prepend=0))[1:]
    errors = readings[fixes] - np.array([velocity(t - 0.1) for t in times[fixes]])
    np.testing.assert_allclose(errors.std(axis=0), [0.05, 0.05, 0.1], rtol=0.06)
    _, readings, counts, _ = gps_flight(ideal(), duration_s=2.0)
    assert not counts.any() and not readings.any()


def test_magnetometer_noise_recovered():
    model = SensorModel(ideal(mag_noise_ut=0.2, mag_hard_iron_ut=[4.0, -2.0, 1.0]), seed=12, imu_rate_hz=20.0)
    table = Turntable(board_pitch_deg=10.0)
    _, readings, counts = run_turntable(table, model, 200.0, rate=20.0)
    delivered = readings[np.flatnonzero(np.diff(counts, prepend=0)), 6:9]
    expected = table.truth.dcm.T @ model.earth_field_ned + [4.0, -2.0, 1.0]
    errors = delivered - expected
    assert len(delivered) == 801
    np.testing.assert_allclose(errors.std(axis=0), 0.2, rtol=0.08)
    np.testing.assert_allclose(errors.mean(axis=0), 0.0, atol=0.03)


def test_same_seed_identical_different_seed_different():
    def record(seed):
        model = SensorModel({"imu_position_m": [0.05, 0.0, -0.02]}, seed=seed, imu_rate_hz=IMU_RATE)
        table = Turntable(speed_profile=[{"time_s": 0, "rpm": 0}, {"time_s": 3, "rpm": 78}], board_pitch_deg=1.0)
        return run_turntable(table, model, 12.0)[1:]

    first, again, other = record(7), record(7), record(8)
    assert np.array_equal(first[0], again[0]) and np.array_equal(first[1], again[1])
    assert not np.array_equal(first[0][:, 0:3], other[0][:, 0:3])
    assert not np.array_equal(first[0][:, 6:9], other[0][:, 6:9])
    assert SensorModel(None, seed=7, imu_rate_hz=IMU_RATE).config == SensorModel({}, seed=7, imu_rate_hz=IMU_RATE).config


def test_saturation_and_quantisation():
    model = SensorModel(ideal(gyro_lsb_dps=1 / 16.4, accel_lsb_mps2=STANDARD_GRAVITY / 4096), seed=0, imu_rate_hz=IMU_RATE)
    rates = np.radians([[3000.0, -2500.0, 123.456]])
    forces = np.array([[200.0, -0.1234, -9.80665]])
    reading = run_inputs(model, rates=rates, forces=forces)[0]
    lsb_gyro = math.radians(1 / 16.4)
    assert reading[0] == pytest.approx(math.radians(2000.0), abs=lsb_gyro / 2)
    assert reading[1] == pytest.approx(-math.radians(2000.0), abs=lsb_gyro / 2)
    assert reading[2] == pytest.approx(math.radians(123.456), abs=lsb_gyro / 2) and reading[2] != math.radians(123.456)
    assert reading[3] == pytest.approx(8 * STANDARD_GRAVITY, abs=STANDARD_GRAVITY / 8192)
    for value, lsb in ((reading[2], lsb_gyro), (reading[4], STANDARD_GRAVITY / 4096), (reading[5], STANDARD_GRAVITY / 4096)):
        assert value / lsb == pytest.approx(round(value / lsb), abs=1e-9)


def test_lever_arm_matches_a_board_at_that_radius():
    # an IMU 0.1 m forward of the centre of a board on the spindle sits where a board at radius 0.1 m does
    speed = [{"time_s": 0, "rpm": 0}, {"time_s": 4, "rpm": 78}]  # a ramp: tangential term too
    at_radius = SensorModel(ideal(), seed=0, imu_rate_hz=IMU_RATE)
    lever_arm = SensorModel(ideal(imu_position_m=[0.1, 0.0, 0.0]), seed=0, imu_rate_hz=IMU_RATE)
    # (without the earth's rate, which the lever arm would see and the rig's translation ignores)
    rig = dict(speed_profile=speed, board_roll_deg=2.0, earth_rotation=False)
    _, expected, _ = run_turntable(Turntable(radius_m=0.1, **rig), at_radius, 6.0)
    _, readings, _ = run_turntable(Turntable(**rig), lever_arm, 6.0)
    np.testing.assert_allclose(readings[:, 3:6], expected[:, 3:6], atol=1e-12)
    assert np.abs(readings[:, 3]).max() > 6.0  # ω² r at 78 RPM: 6.7 m/s²


def test_hard_and_soft_iron():
    soft = [[1.05, 0.02, 0.0], [0.02, 0.97, -0.01], [0.0, -0.01, 1.01]]
    model = SensorModel(ideal(mag_hard_iron_ut=[5.0, -3.0, 2.0], mag_soft_iron=soft, mag_latency_s=0.0), seed=0,
                        imu_rate_hz=IMU_RATE)
    table = Turntable(heading_profile=[{"time_s": 0, "heading_deg": 37.0}], board_pitch_deg=4.0)
    reading = model.sample(table.truth)
    expected = np.array(soft) @ table.truth.dcm.T @ model.earth_field_ned + [5.0, -3.0, 2.0]
    np.testing.assert_allclose(reading.mag, expected, atol=1e-12)


def test_airspeed_noise_and_threshold():
    model = SensorModel(ideal(airspeed_noise_mps=0.5, airspeed_threshold_mps=2.0), seed=9, imu_rate_hz=IMU_RATE)
    truth = Truth()
    speeds = []
    for k, true_speed in enumerate([20.0] * 5000 + [0.0] * 1000 + [2.0] * 1000):
        truth.time = k / IMU_RATE
        truth.airspeed = true_speed
        speeds.append(model.sample(truth).airspeed)
    speeds = np.array(speeds)
    assert speeds[:5000].std() == pytest.approx(0.5, rel=0.05)
    assert speeds[:5000].mean() == pytest.approx(20.0, abs=0.03)
    assert np.all(speeds[5000:6000] == 0.0)  # a board on the bench: no bogus centripetal input
    at_threshold = speeds[6000:]
    assert 0.4 < np.mean(at_threshold > 0.0) < 0.6 and at_threshold[at_threshold > 0].min() >= 2.0


def test_attitude_and_velocity_between_steps_interpolate_at_constant_rate():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])

    def rotation(angle):
        skew = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + math.sin(angle) * skew + (1 - math.cos(angle)) * skew @ skew

    model = SensorModel(ideal_config(), seed=0, imu_rate_hz=100.0)
    truth = Truth()
    for step, (angle, north) in enumerate(((0.3, 10.0), (0.5, 12.0))):
        truth.time = 0.01 * step
        truth.dcm[...] = rotation(angle)
        truth.velocity_ned[...] = (north, 0.0, -1.0)
        model.sample(truth)
    np.testing.assert_allclose(model.attitude_at(0.0037), rotation(0.3 + 0.37 * 0.2), atol=1e-14)
    np.testing.assert_allclose(model.velocity_at(0.0037), (10.74, 0.0, -1.0), atol=1e-12)
    np.testing.assert_array_equal(model.attitude_at(0.02), rotation(0.5))  # beyond the newest: held
    np.testing.assert_array_equal(model.attitude_at(-1.0), rotation(0.3))  # before the first truth: held


def _fly_north(model: SensorModel, seconds: float, rate_hz: float) -> tuple[list, list]:
    """A board flying north at 30 m/s and climbing at 2 m/s: (times, GPS positions) at each sample."""
    truth, times, fixes = Truth(), [], []
    for k in range(int(seconds * rate_hz)):
        truth.time = k / rate_hz
        truth.latitude = 0.8 + 30.0 * truth.time / 6.371e6
        truth.longitude = 0.15
        truth.altitude = 500.0 + 2.0 * truth.time
        sample = model.sample(truth)
        times.append(truth.time)
        fixes.append((sample.gps_count, *sample.gps_position))
    return times, fixes


def test_gps_position_is_the_truth_of_latency_ago_without_errors():
    model = SensorModel(dict(ideal_config(), gps_rate_hz=4.0, gps_latency_s=0.13), seed=0, imu_rate_hz=200.0)
    times, fixes = _fly_north(model, 3.0, 200.0)
    assert fixes[0][0] == 1 and fixes[-1][0] == 12  # a fix at 0, 0.25, .. 2.75 s
    last_fix_time = 2.75 - 0.13
    assert fixes[-1][1] == pytest.approx(0.8 + 30.0 * max(last_fix_time, 0.0) / 6.371e6, abs=1e-15)
    assert fixes[-1][2] == 0.15 and fixes[-1][3] == pytest.approx(500.0 + 2.0 * last_fix_time, abs=1e-9)


def test_gps_position_error_wanders_with_its_size_and_correlation_time():
    sigma, correlation_time = (2.0, 3.0, 5.0), 5.0
    model = SensorModel(dict(ideal_config(), gps_rate_hz=4.0, gps_latency_s=0.0, gps_position_error_m=list(sigma),
                             gps_position_error_time_s=correlation_time), seed=3, imu_rate_hz=8.0)
    times, fixes = _fly_north(model, 4000.0, 8.0)
    fixes = np.array(fixes)
    new_fix = np.nonzero(np.diff(fixes[:, 0], prepend=0) > 0)[0]
    fix_times = np.array(times)[new_fix]
    error = np.stack((  # m, NED
        (fixes[new_fix, 1] - (0.8 + 30.0 * fix_times / 6.371e6)) * 6371008.8,
        (fixes[new_fix, 2] - 0.15) * 6371008.8 * np.cos(fixes[new_fix, 1]),
        -(fixes[new_fix, 3] - (500.0 + 2.0 * fix_times)),
    ), axis=-1)
    np.testing.assert_allclose(error.std(axis=0), sigma, rtol=0.1)
    correlation = [np.corrcoef(error[:-1, i], error[1:, i])[0, 1] for i in range(3)]
    np.testing.assert_allclose(correlation, math.exp(-0.25 / correlation_time), atol=0.01)


def test_a_noise_block_used_up_is_never_read_beyond():
    model = SensorModel(None, seed=0, imu_rate_hz=100.0)
    model._state.imuNoise.next = model._state.imuNoise.count  # as if a refill had been skipped
    with pytest.raises(RuntimeError, match="noise block was used up"):
        model.sample(Truth())


def test_a_latency_beyond_the_remembered_history_is_refused():
    model = SensorModel(dict(ideal_config(), mag_latency_s=0.05), seed=0, imu_rate_hz=100.0)
    truth = Truth()
    for step in range(20):
        truth.time = 0.01 * step
        model.sample(truth)
    with pytest.raises(ValueError, match="older than the remembered history"):
        model.attitude_at(0.0)


@pytest.mark.parametrize(
    "config, message",
    [
        ({"gyro_noise": 0.1}, "'gyro_noise'"),
        ({"gyro_scale_pct": [1.0, 2.0]}, "gyro_scale_pct"),
        ({"accel_cross_axis_pct": [[1, 0, 0], [0, 0, 0], [0, 0, 0]]}, "accel_cross_axis_pct"),
        ({"mag_rate_hz": 0.0}, "mag_rate_hz"),
        ({"mag_noise_ut": -1.0}, "mag_noise_ut"),
        ({"gyro_power_up_calibration": "yes"}, "gyro_power_up_calibration"),
        ({"mag_latency_s": "85 ms"}, "mag_latency_s"),
        ({"mag_soft_iron": [[1, 0, 0], [0, 1, 0], [0, 0, float("inf")]]}, "mag_soft_iron"),
        ({"gps_rate_hz": -4.0}, "gps_rate_hz"),
        ({"gps_velocity_noise_mps": [0.05, -0.05, 0.1]}, "gps_velocity_noise_mps"),
    ],
)
def test_bad_configuration_names_the_key(config, message):
    with pytest.raises(ValueError) as error:
        SensorModel(config, seed=0, imu_rate_hz=IMU_RATE)
    assert message in str(error.value)


def test_samples_must_move_forward_in_time():
    model = SensorModel(None, seed=0, imu_rate_hz=IMU_RATE)
    truth = Truth()
    model.sample(truth)
    with pytest.raises(ValueError, match="increase"):
        model.sample(truth)


SCENARIOS = sorted((Path(__file__).parents[1] / "scenarios").glob("*.toml"))


@pytest.mark.parametrize("path", [p for p in SCENARIOS if "[sensors]" in p.read_text()], ids=lambda p: p.stem)
def test_scenario_sensor_tables_are_accepted(path):
    sensors = tomllib.loads(path.read_text())["sensors"]
    model = SensorModel(sensors, seed=1, imu_rate_hz=IMU_RATE)
    for key, value in sensors.items():
        np.testing.assert_allclose(model.config[key], value)  # given values are used as given


def test_estimator_locks_onto_the_magnetometer_with_matched_latency():
    # The contract with the estimator FMU (estimator/dcm_estimator.h): a sample fed at the step
    # from t belongs to t, a new magnetometer sample was measured at t - magLatency, and the
    # estimate after the step is the estimate at t + h. With ideal sensors whose latency equals
    # magLatency (3.4 IMU steps at 40 Hz, so interpolated on both sides) the estimator must then
    # hold the true heading at 468 °/s; one step of misalignment would show as 11.7°.
    from fastrot.estimator import Estimator
    from fastrot.metrics import euler_error_deg

    rate, latency = 40.0, 0.085
    profile = [{"time_s": 0, "rpm": 0}, {"time_s": 2, "rpm": 0}, {"time_s": 4, "rpm": 78}]
    table, step_ahead = Turntable(speed_profile=profile), Turntable(speed_profile=profile)
    sensors = SensorModel(ideal(mag_latency_s=latency), seed=1, imu_rate_hz=rate)
    estimator = Estimator(parameters={"magLatency": latency})
    heading_errors = []
    for k in range(int(20 * rate) + 1):
        time = k / rate
        table.advance(time)
        step_ahead.advance(time + 1 / rate)
        sample = sensors.sample(table.truth)
        estimator.step(sample.gyro, sample.accel, sample.mag, sample.mag_count, sample.airspeed, 1 / rate)
        if time > 15.0:
            heading_errors.append(euler_error_deg(estimator.dcm, step_ahead.truth.dcm)[2])
    assert np.max(np.abs(heading_errors)) < 0.3
