"""Closed-form IMU streams of the seed's turntable bench tests, for the seed-equation tests.

The seed's rig: the autopilot board on a record player spinning about the earth vertical, the
board tilted on the platter by about 1.5 degrees, its accelerometer offsets zeroed at power-up
while it sat tilted, so the accelerometer reads level while the gyro axes are tilted by that much
(the seed's "misalignment during power up"). The magnetometer is on the board, samples at its own
rate and hands over each reading only after a latency.

Everything here is exact arithmetic on the rate profile (no integration), so the streams carry no
numerical error of their own. Frames and units: docs/conventions.md (NED, FRD, SI).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

STANDARD_GRAVITY = 9.80665  # m/s^2

# An earth field like central Europe's: 20 uT north, 44 uT down (inclination about 65 deg). Only
# its direction matters to the estimator.
DEFAULT_FIELD_NED = (20.0, 0.0, 44.0)


@dataclass(frozen=True)
class TurntableStream:
    """One stream: N IMU samples at interval h and the truth around them."""

    h: float  # s, IMU sample interval
    time: np.ndarray  # (N,) s, instant of each sample
    samples: np.ndarray  # (N, 10): gyro (rad/s), accel (m/s^2), mag (uT), airspeed (m/s)
    mag_count: np.ndarray  # (N,) int32, magnetometer sample counter
    rate: np.ndarray  # (N,) rad/s, platter rate at each sample
    heading: np.ndarray  # (N,) rad, platter angle at each sample (board heading, unwrapped)
    heading_after: np.ndarray  # (N,) rad, platter angle one interval later: where the estimate
    #                            reported after consuming sample k should be
    spin_axis_body: np.ndarray  # (3,) the platter axis in the board's (gyro) axes


def rotation_about(axis, angle: float) -> np.ndarray:
    """Rotation matrix of `angle` (rad) about the unit vector `axis` (Rodrigues)."""
    axis = np.asarray(axis, dtype=float)
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def _validate_profile(profile_times, profile_rates):
    times = np.asarray(profile_times, dtype=float)
    rates = np.asarray(profile_rates, dtype=float)
    if times.ndim != 1 or times.shape != rates.shape or len(times) < 1:
        raise ValueError("rate profile: profile_times and profile_rates must be 1-D and of equal length")
    if not (np.all(np.isfinite(times)) and np.all(np.isfinite(rates))):
        raise ValueError("rate profile: times and rates must be finite")
    if times[0] != 0.0 or np.any(np.diff(times) <= 0.0):
        raise ValueError("rate profile: profile_times must start at 0 and increase strictly")
    return times, rates


def platter_angle(t: np.ndarray, profile_times, profile_rates) -> np.ndarray:
    """Platter angle (rad) at times t of a piecewise-linear rate profile.

    The rate is linear between the breakpoints (profile_times[i], profile_rates[i]) and constant
    before the first and after the last, so the angle is the exact integral: quadratic inside a
    segment, linear outside. The angle is 0 at t = 0.
    """
    times, rates = _validate_profile(profile_times, profile_rates)
    t = np.asarray(t, dtype=float)
    # Angle at each breakpoint: trapezoids are exact for a linear rate.
    angle_at_breakpoints = np.concatenate(([0.0], np.cumsum(0.5 * (rates[1:] + rates[:-1]) * np.diff(times))))
    segment = np.clip(np.searchsorted(times, t, side="right") - 1, 0, len(times) - 1)
    dt = t - times[segment]
    slope = np.zeros_like(times)
    slope[:-1] = np.diff(rates) / np.diff(times)
    # Before t = 0 (a magnetometer reading taken before the first sample) the first rate holds.
    slope_here = np.where(t < 0.0, 0.0, slope[segment])
    return angle_at_breakpoints[segment] + rates[segment] * dt + 0.5 * slope_here * dt * dt


def platter_rate(t: np.ndarray, profile_times, profile_rates) -> np.ndarray:
    """Platter rate (rad/s) at times t of the same piecewise-linear profile."""
    times, rates = _validate_profile(profile_times, profile_rates)
    return np.interp(t, times, rates)


def turntable_stream(
    profile_times,
    profile_rates,
    duration: float,
    sample_rate: float,
    tilt: float = np.radians(1.5),
    tilt_axis_angle: float = 0.0,
    gyro_scale_error=(0.0, 0.0, 0.0),
    mag_rate: float = 4.0,
    mag_latency: float = 0.085,
    field_ned=DEFAULT_FIELD_NED,
) -> TurntableStream:
    """IMU samples of a board on a turntable spinning about the earth vertical.

    profile_times, profile_rates: breakpoints of the platter rate (s, rad/s), piecewise linear.
    tilt: the board's tilt on the platter (rad), about the horizontal board axis at
        tilt_axis_angle from the board's x axis. The accelerometer was zeroed in that position,
        so it reads (0, 0, -g) throughout, while the gyros see the platter axis tilted by `tilt`.
    gyro_scale_error: per-axis scale error s (a gyro reads (1 + s) times its true rate).
    mag_rate: magnetometer readings per second; each one is handed over at an IMU sample (every
        sample_rate / mag_rate samples, which must be a whole number) and carries the field as it
        was `mag_latency` seconds earlier, which need not be a whole number of IMU intervals.
    """
    if not (np.isfinite(duration) and duration > 0.0):
        raise ValueError(f"duration must be positive and finite, got {duration}")
    if not (np.isfinite(sample_rate) and sample_rate > 0.0):
        raise ValueError(f"sample_rate must be positive and finite, got {sample_rate}")
    samples_per_mag = sample_rate / mag_rate
    if not (mag_rate > 0.0 and abs(samples_per_mag - round(samples_per_mag)) < 1e-9):
        raise ValueError(f"sample_rate / mag_rate must be a whole number, got {sample_rate} / {mag_rate}")
    if not (np.isfinite(mag_latency) and mag_latency >= 0.0):
        raise ValueError(f"mag_latency must be non-negative and finite, got {mag_latency}")
    samples_per_mag = int(round(samples_per_mag))

    h = 1.0 / sample_rate
    count = int(round(duration * sample_rate))
    time = np.arange(count) * h

    # Board attitude on the platter; the platter axis is the earth vertical (0, 0, 1) in NED.
    tilt_axis = np.array([np.cos(tilt_axis_angle), np.sin(tilt_axis_angle), 0.0])
    board_on_platter = rotation_about(tilt_axis, tilt)
    spin_axis_body = board_on_platter.T @ np.array([0.0, 0.0, 1.0])

    rate = platter_rate(time, profile_times, profile_rates)
    gyro = rate[:, None] * spin_axis_body[None, :] * (1.0 + np.asarray(gyro_scale_error, dtype=float))
    accel = np.tile([0.0, 0.0, -STANDARD_GRAVITY], (count, 1))

    # Magnetometer: readings handed over at every samples_per_mag-th sample, each showing the
    # field at (hand-over time - latency), in the board's axes: R_board^T field.
    reading_index = np.arange(count) // samples_per_mag
    handover_time = reading_index * samples_per_mag * h
    measured_heading = platter_angle(handover_time - mag_latency, profile_times, profile_rates)
    field = np.asarray(field_ned, dtype=float)
    cos_heading, sin_heading = np.cos(measured_heading), np.sin(measured_heading)
    # Field in platter axes: Rz(heading)^T field.
    field_platter = np.stack(
        (cos_heading * field[0] + sin_heading * field[1],
         -sin_heading * field[0] + cos_heading * field[1],
         np.full(count, field[2])),
        axis=1,
    )
    mag = field_platter @ board_on_platter  # row-wise board_on_platter^T @ field_platter

    samples = np.hstack((gyro, accel, mag, np.zeros((count, 1))))
    return TurntableStream(
        h=h,
        time=time,
        samples=samples,
        mag_count=reading_index.astype(np.int32),
        rate=rate,
        heading=platter_angle(time, profile_times, profile_rates),
        heading_after=platter_angle(time + h, profile_times, profile_rates),
        spin_axis_body=spin_axis_body,
    )


def steady_spin(rate: float, duration: float, sample_rate: float, **options) -> TurntableStream:
    """A turntable already spinning at a constant `rate` (rad/s) from the first sample."""
    return turntable_stream([0.0], [rate], duration, sample_rate, **options)
