"""MAVLink telemetry: a tlog in every run folder, and a live UDP stream for ground stations.

Telemetry reads the run's recorded time series, the same columns that go to timeseries.npz (keys
of docs/run-folder.md), so a tlog, a live stream and a replay of a finished run folder all come
from one code path:

    telemetry = Telemetry([TlogSink(run_dir / "telemetry.tlog"), open_live_sink(url, speed)])
    telemetry.start(columns, shadow_names)        # once, before the first step
    telemetry.update(time_s, row, phase_name)     # after row `row` is recorded, or, for many rows:
    telemetry.update_rows(first_row, end_row, step_s, phase_name)   # at row * step_s
    telemetry.update_segment(first_row, times_s, phase_name)       # at any non-decreasing times
    telemetry.close()

An update only notes which rows there are (a few list appends, so telling it every step or every
controller tick is cheap). The messages of the noted rows are built a batch at a time, each
message type for all of its rows at once, from `required_columns(shadow_names)`: `truth_*` (the
plant's truth), `sensor_*` (the sample the estimator got: gyro rad/s, accel m/s^2, mag uT,
mag_count, airspeed m/s), `est_*` (the estimate: q (w, x, y, z), euler (roll, pitch, yaw), dcm,
gyro_gain, gyro_correction (the matrix applied to the raw gyro), accel_offset, gyro_drift (omega_I),
spin_rate, gain_boost, error_roll_pitch, error_yaw, integrators_frozen, calibrating,
rejected_samples), `control_*` (aileron, elevator, rudder in
[-1, 1]) and, for the first two shadows, `shadow__<name>__{euler, gyro_gain, gain_boost}`.

Messages are MAVLink 2 of the ardupilotmega dialect, packed by fastrot.mavlink from pymavlink's
definitions (the bytes pymavlink would send), as system 1, component 1 (the autopilot component
ground stations listen to), `MAV_TYPE_FIXED_WING`, `MAV_AUTOPILOT_GENERIC`.
What goes where:

- HEARTBEAT: armed and `MAV_STATE_ACTIVE` from `start` until `close`.
- ATTITUDE, ATTITUDE_QUATERNION: the estimate; the rates are the gyro as the estimator corrects it,
  gyro_correction gyro + omega_I.
- SIM_STATE: the truth (quaternion, Euler angles, specific force, body rates, position, NED velocity).
- AHRS: omega_I, error_rp, error_yaw; `renorm_val` carries the orthonormality error of the
  estimate's DCM, max |R R^T - I| (0 for an exact rotation), since the estimator renormalises
  every step and reports no factor of its own; accel_weight is 0 (the DCM estimator has none).
- NAMED_VALUE_FLOAT: `NAMED_VALUES` below (gyro gains and cross-axis terms, accelerometer offset,
  boost, spin rate, flags, rejections).
- AHRS2 / AHRS3: the first and second shadow estimators (their names are announced as STATUSTEXT
  at the start); a shadow estimates attitude only, so the position fields carry the true position.
  AHRS3's v1..v3 are that shadow's gyro gains, v4 its gain boost.
- GLOBAL_POSITION_INT, VFR_HUD: true position and velocity (the estimator has no position; these
  stand in for a navigation solution), heading from the estimate, measured airspeed, relative
  altitude above the start point.
- GPS_RAW_INT: the simulated receiver's latest fix, as the estimator got it: its velocity gives
  `vel` and `cog`, its position `lat`, `lon` and `alt` (each with the receiver's latency and
  errors, fastrot.sensors); `fix_type` NO_GPS before the first fix and in runs without a GPS.
- SYS_STATUS: gyro, accelerometer, magnetometer, airspeed, AHRS and stabilisation present and
  enabled, and the GPS once it has delivered a fix; gyro, accelerometer and AHRS healthy unless the
  estimator rejected a sample since the previous report, the magnetometer and the GPS healthy if a
  new sample or fix arrived since the previous report.
- SYSTEM_TIME: epoch + simulated time.
- HIGHRES_IMU (SI; magnetometer in gauss), SCALED_IMU (mG, mrad/s, mgauss) and RAW_IMU (the counts
  of an MPU-6000 at +/-2000 deg/s and +/-16 g and an HMC5883L at +/-1.3 Ga) with the simulated sample.
- SERVO_OUTPUT_RAW: the control commands as 1000-2000 us pulses on ArduPlane's default channels
  (1 aileron, 2 elevator, 4 rudder).
- STATUSTEXT: each phase change.

Rates are per message in Hz (0 turns a message off; HEARTBEAT at least 1 Hz); each sink has
defaults (`LOG_RATES`, `LIVE_RATES`) and `Telemetry(rates=...)` overrides them for all sinks.
Messages go out on simulated time, at whole multiples of their period. The live sink's heartbeats
run on wall time instead, from a thread, so a ground station keeps the link while the run is slow
or paused.

The tlog's timestamps are `epoch_unix_s` (a fixed date in the past, so the file is reproducible) plus
the simulated time, in us with the low two bits clear (MAVProxy keeps the link number there).

Sinks: `TlogSink(path)` and `LiveSink` (through `open_live_sink(url, speed)`, which the CLI's
`--mavlink URL --speed X` calls). A sink has `default_rates`, `wall_clock_heartbeat`,
`send(messages, epoch_us)` (unframed `fastrot.mavlink.Messages` in send order; the sink numbers and
frames them) and `close()` (plus `set_heartbeat` when it keeps its own heartbeat); `Telemetry` owns
its sinks and closes them. Messages are built a batch of steps at a time, per sink: a live sink's
batches span LIVE_BATCH_S of simulated time (it then sends each step's messages when the wall clock
reaches it), a log's LOG_BATCH_S; the last batch goes at `close`. Which messages are due at which
step is worked out for a whole batch at once, as is each message type's packing.
With `Telemetry(..., log_process=True)` (what `fastrot run` uses) the log sinks are written by a
process forked when the Telemetry is made (LogProcess), from the same columns in shared memory
(fastrot.shared: `start` hands it their memory files), and the loop only tells it how far the rows
go. `replay(run_dir, url, speed)` streams a finished run folder's timeseries.npz again
through the same `Telemetry`.
"""

from __future__ import annotations

import atexit
import json
import logging
import math
import os
import signal
import socket
import threading
import time
import traceback
from pathlib import Path
from typing import Callable, Iterable, Mapping

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fastrot import mavlink as mavlink_frames
from fastrot import shared
from fastrot.metrics import euler_from_dcm
from fastrot.plant import STANDARD_GRAVITY

logger = logging.getLogger(__name__)

#: 2020-01-01T00:00:00Z: the tlog clock starts here, so the same run gives the same file.
DEFAULT_EPOCH_UNIX_S = 1_577_836_800.0

SYSTEM_ID = 1
COMPONENT_ID = mavlink.MAV_COMP_ID_AUTOPILOT1

#: Defaults for a log: attitude, truth and the full-precision sensor sample at 50 Hz, slow-changing
#: things slower.
LOG_RATES: dict[str, float] = {
    "HEARTBEAT": 1.0,
    "SYS_STATUS": 1.0,
    "SYSTEM_TIME": 1.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "SIM_STATE": 50.0,
    "AHRS": 50.0,
    "AHRS2": 50.0,
    "AHRS3": 50.0,
    "NAMED_VALUE_FLOAT": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "VFR_HUD": 10.0,
    "GPS_RAW_INT": 5.0,
    "HIGHRES_IMU": 50.0,
    # the same samples again in integer units, for tools that only read these: 10 Hz keeps the log lean
    "SCALED_IMU": 10.0,
    "RAW_IMU": 10.0,
    "SERVO_OUTPUT_RAW": 10.0,
}

#: Defaults for a live view: 10 Hz attitude is smooth on screen and light on a radio-sized link.
LIVE_RATES: dict[str, float] = {
    **{name: min(rate, 10.0) for name, rate in LOG_RATES.items()},
    "NAMED_VALUE_FLOAT": 4.0,
    "GLOBAL_POSITION_INT": 5.0,
    "VFR_HUD": 5.0,
    "GPS_RAW_INT": 2.0,
    "SERVO_OUTPUT_RAW": 5.0,
}

#: NAMED_VALUE_FLOAT names (<= 10 characters, upper case: MAVExplorer finds nothing otherwise) and
#: the estimate attribute each carries; vectors are split per axis.
NAMED_VALUES: tuple[tuple[str, str, int | None], ...] = (
    ("GGAIN_X", "gyro_gain", 0),
    ("GGAIN_Y", "gyro_gain", 1),
    ("GGAIN_Z", "gyro_gain", 2),
    ("GBOOST", "gain_boost", None),
    ("SPIN_RATE", "spin_rate", None),
    ("FROZEN", "integrators_frozen", None),
    ("CALIB", "calibrating", None),
    ("REJECTED", "rejected_samples", None),
)
#: and, when the run recorded them (OPTIONAL_ESTIMATE_ATTRIBUTES), gyroCorrection's off-diagonal
#: terms (row-major index into the 3 x 3 matrix) and accelOffset
CALIBRATION_NAMED_VALUES: tuple[tuple[str, str, int | None], ...] = (
    ("GCOR_XY", "gyro_correction", 1),
    ("GCOR_XZ", "gyro_correction", 2),
    ("GCOR_YX", "gyro_correction", 3),
    ("GCOR_YZ", "gyro_correction", 5),
    ("GCOR_ZX", "gyro_correction", 6),
    ("GCOR_ZY", "gyro_correction", 7),
    ("AOFS_X", "accel_offset", 0),
    ("AOFS_Y", "accel_offset", 1),
    ("AOFS_Z", "accel_offset", 2),
)

_NAMED_VALUE_FIELDS = tuple((name.encode("ascii"), attribute, axis)
                            for name, attribute, axis in NAMED_VALUES + CALIBRATION_NAMED_VALUES)

# Sensor scale factors for RAW_IMU, from the datasheets of the parts MatrixPilot-class boards carry:
# MPU-6000 product specification rev. 3.4, tables 6.1/6.2: 16.4 LSB/(deg/s) at FS_SEL 3 (+/-2000 deg/s),
# 2048 LSB/g at AFS_SEL 3 (+/-16 g); HMC5883L datasheet, table 9: 1090 LSB/gauss at gain 1 (+/-1.3 Ga).
GYRO_COUNTS_PER_RAD_S = 16.4 * 180.0 / math.pi
ACCEL_COUNTS_PER_M_S2 = 2048.0 / STANDARD_GRAVITY
MAG_COUNTS_PER_UT = 1090.0 / 100.0  # 1 gauss = 100 uT

_TIME_TOLERANCE_S = 1e-9  # IMU times built as n * dt land a rounding error short of a due time
_UINT16_UNKNOWN = 65535

_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
)
_INERTIAL_SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_AHRS
)
_IMU_FIELDS_UPDATED = (
    mavlink.HIGHRES_IMU_UPDATED_XACC
    | mavlink.HIGHRES_IMU_UPDATED_YACC
    | mavlink.HIGHRES_IMU_UPDATED_ZACC
    | mavlink.HIGHRES_IMU_UPDATED_XGYRO
    | mavlink.HIGHRES_IMU_UPDATED_YGYRO
    | mavlink.HIGHRES_IMU_UPDATED_ZGYRO
)
_MAG_FIELDS_UPDATED = (
    mavlink.HIGHRES_IMU_UPDATED_XMAG | mavlink.HIGHRES_IMU_UPDATED_YMAG | mavlink.HIGHRES_IMU_UPDATED_ZMAG
)


def quaternion_from_dcm(dcm) -> np.ndarray:
    """(w, x, y, z) with w >= 0 of body->NED rotation matrices (..., 3, 3) -> (..., 4), by
    Shepperd's method: it divides by the largest of the four candidate components, so it stays
    accurate for every attitude."""
    r = np.asarray(dcm, dtype=float)
    r00, r01, r02 = r[..., 0, 0], r[..., 0, 1], r[..., 0, 2]
    r10, r11, r12 = r[..., 1, 0], r[..., 1, 1], r[..., 1, 2]
    r20, r21, r22 = r[..., 2, 0], r[..., 2, 1], r[..., 2, 2]
    trace = r00 + r11 + r22
    largest = np.argmax(np.stack((trace, r00, r11, r22)), axis=0)
    # 4 q_i^2 of the largest component (the others may be negative there and are not used)
    diagonal = np.choose(largest, (1.0 + trace, 1.0 + r00 - r11 - r22, 1.0 - r00 + r11 - r22, 1.0 - r00 - r11 + r22))
    s = 2.0 * np.sqrt(np.maximum(diagonal, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        candidates = (
            (0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s),
            ((r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s),
            ((r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s),
            ((r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s),
        )
    q = np.stack([np.choose(largest, [candidate[i] for candidate in candidates]) for i in range(4)], axis=-1)
    return np.where(q[..., :1] < 0.0, -q, q)


def orthonormality_error(dcm) -> np.ndarray:
    """max |R R^T - I| of matrices (..., 3, 3): 0 for an exact rotation."""
    r = np.asarray(dcm, dtype=float)
    return np.abs(r @ np.swapaxes(r, -1, -2) - np.eye(3)).max(axis=(-2, -1))


def _clamped_int(values, low: int, high: int) -> np.ndarray:
    """Round into an integer field's range; NaN (a bad sensor reading) becomes 0 rather than an
    exception, since telemetry must never end a run."""
    rounded = np.clip(np.rint(np.asarray(values, dtype=float)), low, high)
    rounded[np.isnan(rounded)] = 0.0  # (np.nan_to_num: 11-12 us a call, this whole function 3-4 us)
    return rounded.astype(np.int64)


def _int16(values) -> np.ndarray:
    return _clamped_int(values, -32768, 32767)


def _int32(values) -> np.ndarray:
    return _clamped_int(values, -(2**31), 2**31 - 1)


def _degrees_e7(angles_rad) -> np.ndarray:
    return _int32(np.degrees(angles_rad) * 1e7)


def _centidegrees_0_360(angles_rad) -> np.ndarray:
    return _clamped_int(np.mod(np.degrees(angles_rad), 360.0) * 100.0, 0, 35999)


def _pwm_us(commands) -> np.ndarray:
    return _clamped_int(1500.0 + 500.0 * np.asarray(commands, dtype=float), 1000, 2000)


def _message_class(name: str):
    return mavlink.mavlink_map[getattr(mavlink, f"MAVLINK_MSG_ID_{name}")]


#: the recorded columns telemetry reads (keys of docs/run-folder.md), besides each reported shadow's
#: `shadow__<name>__<attribute>` for the attributes of _SHADOW_ATTRIBUTES
SAMPLE_ATTRIBUTES = ("gyro", "accel", "mag", "mag_count", "airspeed", "gps_velocity", "gps_position", "gps_count")
ESTIMATE_ATTRIBUTES = (
    "q", "euler", "dcm", "gyro_gain", "gyro_drift", "spin_rate", "gain_boost",
    "error_roll_pitch", "error_yaw", "integrators_frozen", "calibrating", "rejected_samples",
)  # fmt: skip
#: estimate columns used when recorded (runs of an FMU without them have none)
OPTIONAL_ESTIMATE_ATTRIBUTES = ("gyro_correction", "accel_offset")
TRUTH_ATTRIBUTES = ("dcm", "body_rate", "specific_force", "velocity_ned", "position_ned", "latitude", "longitude", "altitude")
CONTROL_NAMES = ("aileron", "elevator", "rudder")
_SHADOW_ATTRIBUTES = ("euler", "gyro_gain", "gain_boost")  # what AHRS2 / AHRS3 carry
_REPORTED_SHADOWS = 2


def required_columns(shadow_names: Iterable[str]) -> list[str]:
    """The recorded columns a run with these shadows must have for its telemetry."""
    keys = [f"truth_{name}" for name in TRUTH_ATTRIBUTES] + [f"sensor_{name}" for name in SAMPLE_ATTRIBUTES]
    keys += [f"est_{name}" for name in ESTIMATE_ATTRIBUTES] + [f"control_{name}" for name in CONTROL_NAMES]
    for name in list(shadow_names)[:_REPORTED_SHADOWS]:
        keys += [f"shadow__{name}__{attribute}" for attribute in _SHADOW_ATTRIBUTES]
    return keys


def _unix_time_us(epoch_us: int, times_s: np.ndarray) -> np.ndarray:
    """Epoch + simulated time in whole microseconds: the messages' time fields and the tlog's stamps."""
    return epoch_us + np.rint(np.asarray(times_s) * 1e6).astype(np.int64)


class _Steps:
    """The recorded rows of the steps one batch of messages describes, column by column."""

    def __init__(self, columns: Mapping[str, np.ndarray], rows: np.ndarray, time_s: np.ndarray,
                 epoch_us: int, shadow_names: list[str]) -> None:
        self.columns, self.rows, self.epoch_us, self.shadow_names = columns, rows, epoch_us, shadow_names
        self.count = len(rows)
        self.time_s = time_s
        self.time_boot_ms = (time_s * 1000.0).astype(np.int64) & 0xFFFFFFFF
        self.time_unix_us = _unix_time_us(epoch_us, time_s)

    def take(self, indices: np.ndarray) -> "_Steps":
        return _Steps(self.columns, self.rows[indices], self.time_s[indices], self.epoch_us, self.shadow_names)

    def __getitem__(self, key: str) -> np.ndarray:
        """A recorded column on these steps, as float64 ("controls": the three surface commands)."""
        if key == "controls":
            return np.stack([self[f"control_{name}"] for name in CONTROL_NAMES], axis=-1)
        return np.asarray(self.columns[key][self.rows], dtype=float)

    def shadow(self, index: int, attribute: str) -> np.ndarray:
        return self[f"shadow__{self.shadow_names[index]}__{attribute}"]

    def estimated_rates(self) -> np.ndarray:
        """The gyro as the estimator corrects it: gyro_correction gyro + omega_I."""
        if "est_gyro_correction" not in self.columns:
            return self["sensor_gyro"] * self["est_gyro_gain"] + self["est_gyro_drift"]
        correction = self["est_gyro_correction"].reshape(-1, 3, 3)
        return np.einsum("nij,nj->ni", correction, self["sensor_gyro"]) + self["est_gyro_drift"]


class _ReportState:
    """What one sink's health flags compare with: the values of its previous report."""

    def __init__(self) -> None:
        self.rejections: float | None = None
        self.mag_count: float | None = None
        self.gps_count: float | None = None
        self.imu_mag_count: float | None = None


def _changed(values: np.ndarray, previous: float | None) -> np.ndarray:
    """Whether each value differs from the one before it (the first from `previous`; no previous
    value counts as a change)."""
    before = np.concatenate(([np.nan if previous is None else previous], values[:-1]))
    return values != before


def _heartbeat_fields(armed: bool) -> dict:
    return {
        "type": mavlink.MAV_TYPE_FIXED_WING, "autopilot": mavlink.MAV_AUTOPILOT_GENERIC,
        "base_mode": mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0, "custom_mode": 0,
        "system_status": mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY,
        "mavlink_version": 3,  # what pymavlink's heartbeat_encode puts there
    }  # fmt: skip


def _sys_status(steps: _Steps, state: _ReportState) -> list:
    rejections, mag_count, gps_count = steps["est_rejected_samples"], steps["sensor_mag_count"], steps["sensor_gps_count"]
    gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS
    present = np.where(gps_count > 0, _SENSORS, _SENSORS & ~gps)  # a GPS shows itself by its first fix
    health = present.copy()
    rejected = _changed(rejections, state.rejections) & (state.rejections is not None or np.arange(steps.count) > 0)
    health[rejected] &= ~_INERTIAL_SENSORS
    mag_silent = ~_changed(mag_count, state.mag_count)
    health[mag_silent] &= ~mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    health[~_changed(gps_count, state.gps_count)] &= ~gps
    health[~np.isfinite(steps["sensor_airspeed"])] &= ~mavlink.MAV_SYS_STATUS_SENSOR_DIFFERENTIAL_PRESSURE
    state.rejections, state.mag_count, state.gps_count = rejections[-1], mag_count[-1], gps_count[-1]
    return [{
        "onboard_control_sensors_present": present, "onboard_control_sensors_enabled": present,
        "onboard_control_sensors_health": health, "voltage_battery": _UINT16_UNKNOWN,
        "current_battery": -1, "battery_remaining": -1,
    }]  # fmt: skip


def _attitude(steps: _Steps, state) -> list:
    euler, rates = steps["est_euler"], steps.estimated_rates()
    return [{
        "time_boot_ms": steps.time_boot_ms, "roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2],
        "rollspeed": rates[:, 0], "pitchspeed": rates[:, 1], "yawspeed": rates[:, 2],
    }]  # fmt: skip


def _attitude_quaternion(steps: _Steps, state) -> list:
    q, rates = steps["est_q"], steps.estimated_rates()
    return [{
        "time_boot_ms": steps.time_boot_ms, "q1": q[:, 0], "q2": q[:, 1], "q3": q[:, 2], "q4": q[:, 3],
        "rollspeed": rates[:, 0], "pitchspeed": rates[:, 1], "yawspeed": rates[:, 2],
    }]  # fmt: skip


def _sim_state(steps: _Steps, state) -> list:
    dcm = steps["truth_dcm"]
    q, euler = quaternion_from_dcm(dcm), euler_from_dcm(dcm)
    force, rate, velocity = steps["truth_specific_force"], steps["truth_body_rate"], steps["truth_velocity_ned"]
    latitude, longitude = steps["truth_latitude"], steps["truth_longitude"]
    return [{
        "q1": q[:, 0], "q2": q[:, 1], "q3": q[:, 2], "q4": q[:, 3],
        "roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2],
        "xacc": force[:, 0], "yacc": force[:, 1], "zacc": force[:, 2],
        "xgyro": rate[:, 0], "ygyro": rate[:, 1], "zgyro": rate[:, 2],
        "lat": np.degrees(latitude), "lon": np.degrees(longitude), "alt": steps["truth_altitude"],
        "vn": velocity[:, 0], "ve": velocity[:, 1], "vd": velocity[:, 2],
        "lat_int": _degrees_e7(latitude), "lon_int": _degrees_e7(longitude),
    }]  # fmt: skip


def _ahrs(steps: _Steps, state) -> list:
    drift = steps["est_gyro_drift"]
    return [{
        "omegaIx": drift[:, 0], "omegaIy": drift[:, 1], "omegaIz": drift[:, 2],
        "renorm_val": orthonormality_error(steps["est_dcm"]),
        "error_rp": steps["est_error_roll_pitch"], "error_yaw": steps["est_error_yaw"],
    }]  # fmt: skip


def _shadow_attitude(steps: _Steps, index: int) -> dict:
    """Shadow `index`'s attitude, with the true position."""
    euler = steps.shadow(index, "euler")
    return {
        "roll": euler[:, 0], "pitch": euler[:, 1], "yaw": euler[:, 2], "altitude": steps["truth_altitude"],
        "lat": _degrees_e7(steps["truth_latitude"]), "lng": _degrees_e7(steps["truth_longitude"]),
    }


def _ahrs2(steps: _Steps, state) -> list:
    return [_shadow_attitude(steps, 0)] if steps.shadow_names else []


def _ahrs3(steps: _Steps, state) -> list:
    if len(steps.shadow_names) < 2:
        return []
    gains = steps.shadow(1, "gyro_gain")
    return [{**_shadow_attitude(steps, 1), "v1": gains[:, 0], "v2": gains[:, 1], "v3": gains[:, 2],
             "v4": steps.shadow(1, "gain_boost")}]


def _named_values(steps: _Steps, state) -> list:
    messages = []
    for name, attribute, axis in _NAMED_VALUE_FIELDS:
        if attribute in OPTIONAL_ESTIMATE_ATTRIBUTES and f"est_{attribute}" not in steps.columns:
            continue
        values = steps[f"est_{attribute}"]
        messages.append({"time_boot_ms": steps.time_boot_ms, "name": name,
                         "value": values if axis is None else values.reshape(len(values), -1)[:, axis]})
    return messages


def _ground_speed(velocity_ned: np.ndarray) -> np.ndarray:
    return np.hypot(velocity_ned[:, 0], velocity_ned[:, 1])


def _global_position_int(steps: _Steps, state) -> list:
    velocity = steps["truth_velocity_ned"]
    return [{
        "time_boot_ms": steps.time_boot_ms,
        "lat": _degrees_e7(steps["truth_latitude"]), "lon": _degrees_e7(steps["truth_longitude"]),
        "alt": _int32(steps["truth_altitude"] * 1000.0), "relative_alt": _int32(-steps["truth_position_ned"][:, 2] * 1000.0),
        "vx": _int16(velocity[:, 0] * 100.0), "vy": _int16(velocity[:, 1] * 100.0), "vz": _int16(velocity[:, 2] * 100.0),
        "hdg": _centidegrees_0_360(steps["est_euler"][:, 2]),
    }]  # fmt: skip


def _vfr_hud(steps: _Steps, state) -> list:
    return [{
        "airspeed": steps["sensor_airspeed"], "groundspeed": _ground_speed(steps["truth_velocity_ned"]),
        "heading": _centidegrees_0_360(steps["est_euler"][:, 2]) // 100,
        "alt": steps["truth_altitude"], "climb": -steps["truth_velocity_ned"][:, 2],
    }]  # fmt: skip


def _gps_raw_int(steps: _Steps, state) -> list:
    velocity, position = steps["sensor_gps_velocity"], steps["sensor_gps_position"]
    ground_speed = _ground_speed(velocity)
    have_fix = steps["sensor_gps_count"] > 0
    # course over ground is undefined when standing still (the turntable): MAVLink's "unknown"
    course = np.where(have_fix & (ground_speed > 0.1),
                      _centidegrees_0_360(np.arctan2(velocity[:, 1], velocity[:, 0])), _UINT16_UNKNOWN)
    return [{
        "time_usec": steps.time_unix_us,
        "fix_type": np.where(have_fix, mavlink.GPS_FIX_TYPE_3D_FIX, mavlink.GPS_FIX_TYPE_NO_GPS),
        "lat": _degrees_e7(position[:, 0]), "lon": _degrees_e7(position[:, 1]),
        "alt": _int32(position[:, 2] * 1000.0), "eph": _UINT16_UNKNOWN, "epv": _UINT16_UNKNOWN,
        "vel": np.where(have_fix, _clamped_int(ground_speed * 100.0, 0, 65534), _UINT16_UNKNOWN),
        "cog": course, "satellites_visible": 255,
    }]  # fmt: skip


def _highres_imu(steps: _Steps, state: _ReportState) -> list:
    mag_count = steps["sensor_mag_count"]
    # "updated since the previous HIGHRES_IMU on this link"
    fields_updated = np.where(_changed(mag_count, state.imu_mag_count), _IMU_FIELDS_UPDATED | _MAG_FIELDS_UPDATED,
                              _IMU_FIELDS_UPDATED)
    state.imu_mag_count = mag_count[-1]
    accel, gyro, mag = steps["sensor_accel"], steps["sensor_gyro"], steps["sensor_mag"] / 100.0  # uT -> gauss
    return [{
        "time_usec": steps.time_unix_us, "xacc": accel[:, 0], "yacc": accel[:, 1], "zacc": accel[:, 2],
        "xgyro": gyro[:, 0], "ygyro": gyro[:, 1], "zgyro": gyro[:, 2],
        "xmag": mag[:, 0], "ymag": mag[:, 1], "zmag": mag[:, 2], "fields_updated": fields_updated,
    }]  # fmt: skip


def _imu_fields(steps: _Steps, accel_scale: float, gyro_scale: float, mag_scale: float) -> dict:
    fields = {}
    for prefix, column, scale in (("acc", "sensor_accel", accel_scale), ("gyro", "sensor_gyro", gyro_scale),
                                  ("mag", "sensor_mag", mag_scale)):
        values = _int16(steps[column] * scale)
        for axis, letter in enumerate("xyz"):
            fields[f"{letter}{prefix}"] = values[:, axis]
    return fields


def _scaled_imu(steps: _Steps, state) -> list:
    # mG, mrad/s, mgauss (1 uT = 10 mgauss)
    return [{"time_boot_ms": steps.time_boot_ms, **_imu_fields(steps, 1000.0 / STANDARD_GRAVITY, 1000.0, 10.0)}]


def _raw_imu(steps: _Steps, state) -> list:
    fields = _imu_fields(steps, ACCEL_COUNTS_PER_M_S2, GYRO_COUNTS_PER_RAD_S, MAG_COUNTS_PER_UT)
    return [{"time_usec": steps.time_unix_us, **fields}]


def _servo_output_raw(steps: _Steps, state) -> list:
    pulses = _pwm_us(steps["controls"])
    return [{
        "time_usec": (steps.time_s * 1e6).astype(np.int64) & 0xFFFFFFFF,
        "servo1_raw": pulses[:, 0], "servo2_raw": pulses[:, 1], "servo4_raw": pulses[:, 2],
    }]  # fmt: skip


#: per message: its builder, which returns the fields of each message it sends for every step
#: (NAMED_VALUE_FLOAT sends several; AHRS2 and AHRS3 none without their shadow)
_BUILDERS = {
    "HEARTBEAT": lambda steps, state: [_heartbeat_fields(armed=True)],
    "SYS_STATUS": _sys_status,
    "SYSTEM_TIME": lambda steps, state: [{"time_unix_usec": steps.time_unix_us, "time_boot_ms": steps.time_boot_ms}],
    "ATTITUDE": _attitude,
    "ATTITUDE_QUATERNION": _attitude_quaternion,
    "SIM_STATE": _sim_state,
    "AHRS": _ahrs,
    "AHRS2": _ahrs2,
    "AHRS3": _ahrs3,
    "NAMED_VALUE_FLOAT": _named_values,
    "GLOBAL_POSITION_INT": _global_position_int,
    "VFR_HUD": _vfr_hud,
    "GPS_RAW_INT": _gps_raw_int,
    "HIGHRES_IMU": _highres_imu,
    "SCALED_IMU": _scaled_imu,
    "RAW_IMU": _raw_imu,
    "SERVO_OUTPUT_RAW": _servo_output_raw,
}
_CLASSES = {name: _message_class(name) for name in [*_BUILDERS, "STATUSTEXT"]}
# sort keys within a step: its status texts first, then the scheduled messages in LOG_RATES order
_SLOTS_PER_MESSAGE = 16
_SLOTS_PER_STEP = _SLOTS_PER_MESSAGE * (len(_BUILDERS) + 1)


def _status_text(text: str) -> dict:
    # STATUSTEXT holds 50 characters; longer text is cut rather than refused (it is a label)
    return {"severity": mavlink.MAV_SEVERITY_INFO, "text": text[:50].encode("ascii", "replace")}


def _single(name: str, fields: dict, time_s: float) -> mavlink_frames.Messages:
    """One message (heartbeats and the like), unframed."""
    data, lengths = mavlink_frames.pack(_CLASSES[name], 1, fields)
    return mavlink_frames.combine([(np.zeros(1, dtype=np.int64), _CLASSES[name], data, lengths, np.array([time_s]))])


class _Schedule:
    """When each message is next due for one sink, on simulated time."""

    def __init__(self, rates: Mapping[str, float]) -> None:
        self.names = [name for name, rate in rates.items() if rate > 0.0]
        self.periods = np.array([1.0 / rates[name] for name in self.names])
        self.next_due_s = np.full(len(self.names), -math.inf)

    def take_due(self, times_s: np.ndarray) -> np.ndarray:
        """Which messages are due at each of these non-decreasing times, a (times x names) mask. A
        message is due at the first time at or past its due time, and is then due next at the following
        whole multiple of its period: a late or slow caller skips, never bursts. Each time is judged
        against what the time before it left as next due, which is that multiple whether or not the
        message was due then (the times are non-decreasing), so all the times are judged at once."""
        shifted = times_s[:, None] + _TIME_TOLERANCE_S
        following = (np.floor(shifted / self.periods) + 1.0) * self.periods
        due = shifted >= np.vstack((self.next_due_s, following[:-1]))
        ever = due.any(axis=0)
        last_due = len(times_s) - 1 - np.argmax(due[::-1], axis=0)
        self.next_due_s[ever] = following[last_due[ever], np.flatnonzero(ever)]
        return due


def _validated_rates(rates: Mapping[str, float] | None) -> dict[str, float]:
    if rates is None:
        return {}
    checked = {}
    for name, rate in rates.items():
        if name not in LOG_RATES:
            raise ValueError(f"telemetry rates: unknown message {name!r}; known: {', '.join(LOG_RATES)}")
        if not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate < 0.0:
            raise ValueError(f"telemetry rates: {name} must be a finite rate >= 0 Hz, got {rate!r}")
        if name == "HEARTBEAT" and rate < 1.0:
            raise ValueError(
                f"telemetry rates: HEARTBEAT must be at least 1 Hz (ground stations drop the link), got {rate!r}"
            )
        checked[name] = float(rate)
    return checked


LOG_BATCH_S = 5.0  # a killed run loses at most about this much of simulated time from its tlog
# A live stream is computed this far ahead of what it shows (the sink paces each step). Built a
# step at a time, the flagship's live stream and tlog cost 4.1 s (the tlog alone 0.7 s), which
# capped a live run at 19x real time.
LIVE_BATCH_S = 0.25


_Times = float | Callable[[], np.ndarray]


class _Link:
    """One sink, its messages' schedule, and the steps it has been told of but not sent yet."""

    def __init__(self, sink, rates: Mapping[str, float]) -> None:
        self.sink = sink
        self.schedule = _Schedule(rates)
        self.state = _ReportState()
        self.batch_s = LIVE_BATCH_S if sink.wall_clock_heartbeat else LOG_BATCH_S
        self._clear()

    def _clear(self) -> None:
        self._starts: list[int] = []  # the segments told: first rows,
        self._ends: list[int] = []  # ends,
        self._times: list[_Times] = []  # and times
        self._texts: list[tuple[int, int, str]] = []  # (row, order within it, text)
        self._first_s = self._last_s = 0.0

    @property
    def end_row(self) -> int:
        """One past the last row told, 0 if none is waiting."""
        return self._ends[-1] if self._ends else 0

    def note(self, first_row: int, end_row: int, first_s: float, last_s: float, times_s: "_Times",
             texts: list[str]) -> None:
        """The rows first_row .. end_row - 1, from first_s to last_s, with texts to go out at the first
        of them. `times_s` gives their times: the time of a single row, or a function that returns
        them all (called only when the batch is built)."""
        if not self._starts:
            self._first_s = first_s
        self._starts.append(first_row)
        self._ends.append(end_row)
        self._times.append(times_s)
        self._last_s = last_s
        if texts:
            self._texts += [(first_row, order, text) for order, text in enumerate(texts)]

    def batch_is_full(self) -> bool:
        return bool(self._starts) and self._last_s - self._first_s >= self.batch_s - _TIME_TOLERANCE_S

    def send(self, columns: Mapping[str, np.ndarray], epoch_us: int, shadow_names: list[str]) -> None:
        """Build, pack and send the told steps' messages: each step's texts, then the messages due,
        in LOG_RATES order."""
        if not self._starts:
            return
        starts, lengths = np.array(self._starts), np.subtract(self._ends, self._starts)
        rows = np.arange(lengths.sum()) + np.repeat(starts - (np.cumsum(lengths) - lengths), lengths)
        if all(isinstance(times, float) for times in self._times):
            times_s = np.array(self._times)
        else:
            times_s = np.concatenate([[times] if isinstance(times, float) else times() for times in self._times])
        due = self.schedule.take_due(times_s)
        kept = due.any(axis=1)
        text_steps = np.searchsorted(rows, [row for row, _, _ in self._texts])
        kept[text_steps] = True
        steps = _Steps(columns, rows[kept], times_s[kept], epoch_us, shadow_names)
        due, text_steps = due[kept], np.cumsum(kept)[text_steps] - 1
        parts = []
        step_keys = np.arange(steps.count) * _SLOTS_PER_STEP
        for step, (_, order, text) in zip(text_steps.tolist(), self._texts):
            data, lengths = mavlink_frames.pack(_CLASSES["STATUSTEXT"], 1, _status_text(text))
            parts.append((step_keys[[step]] + order, _CLASSES["STATUSTEXT"], data, lengths, steps.time_s[[step]]))
        for slot, (name, builder) in enumerate(_BUILDERS.items(), start=1):
            if name not in self.schedule.names:
                continue
            chosen = np.flatnonzero(due[:, self.schedule.names.index(name)])
            if not len(chosen):
                continue
            for index, fields in enumerate(builder(steps.take(chosen), self.state)):
                data, lengths = mavlink_frames.pack(_CLASSES[name], len(chosen), fields)
                keys = step_keys[chosen] + slot * _SLOTS_PER_MESSAGE + index
                parts.append((keys, _CLASSES[name], data, lengths, steps.time_s[chosen]))
        self._clear()
        messages = mavlink_frames.combine(parts)
        if len(messages):
            self.sink.send(messages, epoch_us)


class Telemetry:
    """Sends a run's recorded state to its sinks at each message's rate; see the module docstring.

    The updates note, per sink, the rows told; at each batch's end the steps at which something is
    due are found and their messages built from the recorded columns and packed together
    (fastrot.mavlink): for a log every LOG_BATCH_S of simulated time (a killed run loses at most
    that much of its tlog), for a live sink every LIVE_BATCH_S, and the rest at `close`.
    """

    def __init__(
        self,
        sinks: Iterable,
        rates: Mapping[str, float] | None = None,
        epoch_unix_s: float = DEFAULT_EPOCH_UNIX_S,
        log_process: bool = False,
    ) -> None:
        self._sinks = list(sinks)
        self._rates, self._epoch_unix_s = rates, epoch_unix_s
        # logs written by a process of their own (LogProcess), where the platform can fork and hand
        # it the recorded tables
        self._log_process = log_process and hasattr(os, "fork") and shared.SHAREABLE
        self._log_writer: LogProcess | None = None
        try:
            overrides = _validated_rates(rates)
            if not (isinstance(epoch_unix_s, (int, float)) and math.isfinite(epoch_unix_s) and epoch_unix_s >= 0.0):
                raise ValueError(f"telemetry epoch_unix_s must be a finite time >= 0 s, got {epoch_unix_s!r}")
        except ValueError:
            for sink in self._sinks:  # Telemetry owns its sinks: don't leave a live sink's thread behind
                sink.close()
            raise
        self._epoch_us = int(round(epoch_unix_s * 1e6))
        mavlink_frames.framing_library()  # built and loaded here, before a log process is forked
        # the sinks a log process can take over: files, which it writes alone once forked (first,
        # before a live sink's heartbeat thread runs)
        log_sinks = [sink for sink in self._sinks if not sink.wall_clock_heartbeat and hasattr(sink, "close_copy")]
        if self._log_process and log_sinks:
            self._log_writer = LogProcess(Telemetry(log_sinks, self._rates, self._epoch_unix_s))
            self._sinks = [sink for sink in self._sinks if sink not in log_sinks]
        self._links = []
        for sink in self._sinks:
            sink_rates = {**sink.default_rates, **overrides}
            if sink.wall_clock_heartbeat:
                sink.set_heartbeat(_single("HEARTBEAT", _heartbeat_fields(armed=False), 0.0), sink_rates.pop("HEARTBEAT"))
            self._links.append(_Link(sink, sink_rates))
        self._columns: Mapping[str, np.ndarray] | None = None
        self._wait_for_rows: Callable[[int], None] | None = None
        self._shadow_names: list[str] = []
        self._texts: list[str] = []  # for the next noted step
        self._phase_name: str | None = None
        self._latest_time_s = -math.inf
        self._closed = False

    def start(self, columns: Mapping[str, np.ndarray], shadow_names: Iterable[str] = (),
              wait_for_rows: Callable[[int], None] | None = None) -> None:
        """The recorded columns `update`'s rows index (keys of docs/run-folder.md, `required_columns`),
        and the run's shadow estimators in order (the first two are reported as AHRS2 and AHRS3).
        A recorder may go on filling the columns: a row is read when its messages are built, after
        `wait_for_rows(n)` (if given) has returned for some n beyond it (the co-simulation's shadows
        are recorded by a thread of their own, fastrot.estimator.BackgroundBank)."""
        names = [str(name) for name in shadow_names]
        missing = [key for key in required_columns(names) if key not in columns]
        if missing:
            raise KeyError(f"telemetry: the recorded columns lack {', '.join(map(repr, missing))}")
        if self._columns is not None:
            raise RuntimeError("telemetry: start() called twice")
        self._columns = columns
        self._wait_for_rows = wait_for_rows
        if self._log_writer is not None:
            self._log_writer.start(columns, names, wait_for_rows)
        self._shadow_names = names[:_REPORTED_SHADOWS]
        self._texts = [f"{label} = shadow {name}" for label, name in zip(("AHRS2", "AHRS3"), self._shadow_names)]
        for sink in self._sinks:
            if sink.wall_clock_heartbeat:
                sink.set_heartbeat(_single("HEARTBEAT", _heartbeat_fields(armed=True), 0.0))

    def update(self, time_s: float, row: int, phase_name: str) -> None:
        """Step `row` of the columns, at simulated time `time_s` (non-decreasing), flown in `phase_name`."""
        time_s = float(time_s)
        self._advance(row, row + 1, time_s, time_s, phase_name, time_s)

    def update_segment(self, first_row: int, times_s: np.ndarray, phase_name: str) -> None:
        """`update` for the rows first_row, first_row + 1, ... at `times_s` (non-decreasing), all flown
        in `phase_name`."""
        times_s = np.asarray(times_s, dtype=float)
        if not len(times_s):
            return
        if not (np.isfinite(times_s).all() and (len(times_s) == 1 or (np.diff(times_s) >= 0.0).all())):
            raise ValueError(f"telemetry: time_s must be finite and non-decreasing, got {times_s!r}")
        self._advance(first_row, first_row + len(times_s), float(times_s[0]), float(times_s[-1]), phase_name,
                      lambda: times_s)

    def update_rows(self, first_row: int, end_row: int, step_s: float, phase_name: str) -> None:
        """`update` for the rows first_row .. end_row - 1, at row * step_s, all flown in `phase_name`
        (as the co-simulation records them, a segment between controller ticks at a time). A log
        process reads each row's time from the recorded `time` column, which must then hold
        row * step_s."""
        if end_row > first_row:
            self._advance(first_row, end_row, first_row * step_s, (end_row - 1) * step_s, phase_name,
                          lambda: np.arange(first_row, end_row) * step_s)

    def _advance(self, first_row: int, end_row: int, first_s: float, last_s: float, phase_name: str,
                 times_s: "_Times") -> None:
        """Note the rows first_row .. end_row - 1, at non-decreasing times from first_s to last_s
        (`times_s`: see _Link.note)."""
        if self._closed:
            raise RuntimeError("telemetry: update() after close()")
        if self._columns is None:
            raise RuntimeError("telemetry: update() before start()")
        if not (math.isfinite(first_s) and math.isfinite(last_s)) or first_s < self._latest_time_s:
            raise ValueError(
                f"telemetry: time_s must be finite and non-decreasing, got {first_s!r} after {self._latest_time_s!r}"
            )
        if self._log_writer is not None:
            self._log_writer.note(first_row, end_row, phase_name)
        self._latest_time_s = last_s  # also the closing heartbeat's stamp
        if phase_name != self._phase_name:
            self._phase_name = phase_name
            self._texts.append(f"phase: {phase_name}")
        for link in self._links:
            link.note(first_row, end_row, first_s, last_s, times_s, self._texts)
            if link.batch_is_full():
                self._send(link)
        self._texts = []

    def flush(self) -> None:
        """Send what is noted now, without waiting for the batches to fill."""
        for link in self._links:
            self._send(link)

    def close(self) -> None:
        """Send what is noted, report the vehicle disarmed, then close every sink. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._log_writer is not None:
                self._log_writer.finish()
            self.flush()
        finally:
            last_time_s = max(self._latest_time_s, 0.0)
            for sink in self._sinks:
                if sink.wall_clock_heartbeat:
                    sink.set_heartbeat(_single("HEARTBEAT", _heartbeat_fields(armed=False), last_time_s))
                elif self._columns is not None:
                    sink.send(_single("HEARTBEAT", _heartbeat_fields(armed=False), last_time_s), self._epoch_us)
                sink.close()

    def _send(self, link: _Link) -> None:
        if link.end_row and self._wait_for_rows is not None:
            self._wait_for_rows(link.end_row)
        link.send(self._columns, self._epoch_us, self._shadow_names)

    def __enter__(self) -> "Telemetry":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


# A log process is told of this many more recorded rows at a time (5 s at 200 Hz), up to this many
# rows behind the loop: each time the loop waits for the shadows' thread to have stepped them
# (fastrot.estimator.BackgroundBank), which, handed rows every 100 (fastrot.cosim), has done so
# by then. Told of the newest rows, the loop waited 0.6 ms a time for the thread (9 ms a flagship).
LOG_PROCESS_ROWS = 1000
LOG_PROCESS_LAG_ROWS = 250


class LogProcess:
    """A Telemetry of log sinks (tlogs) run by a process of its own, forked when the Telemetry is made
    (before the models are loaded: the fewer of the loop's pages it shares, the fewer the loop copies
    on writing them, and a fork after loading cost the flagship's flight 6 ms). `start` sends it the
    recorded columns' memory files (fastrot.shared; the recorder's tables are made in them), which
    it maps; from then on the loop only tells it, over a socket, how many rows are recorded and
    where each phase starts (a JSON line each), and it writes each hand-over at once. The flagship's
    flight with its tlog then takes 0.99-1.18x the time without one, against 1.26-1.42x with the tlog
    built in the loop's process (benchmarks/bench_cosim.py, three runs).

    The process ignores Ctrl-C and SIGTERM (the loop's own handlers end the run, which then closes
    the socket), writes every row it was told of when the socket closes, also when the loop's
    process is killed, and leaves by os._exit (none of the loop's exit handlers run twice).
    """

    def __init__(self, telemetry: "Telemetry") -> None:
        self._wait_for_rows: Callable[[int], None] | None = None
        self._started = False
        self._rows = self._sent_rows = 0
        self._failed = False
        self._phase_name: str | None = None
        self._phase_starts: list[tuple[int, str]] = []  # (first row, name) not told yet
        _reap_log_processes()
        loop_end, process_end = socket.socketpair()
        self.pid = os.fork()
        if self.pid == 0:
            loop_end.close()
            _serve_log(telemetry, process_end)  # never returns
        process_end.close()
        self._socket: socket.socket | None = loop_end
        for sink in telemetry._sinks:
            sink.close_copy()  # the process writes them now; nothing is buffered here yet

    def start(self, columns: Mapping[str, np.ndarray], shadow_names: list[str],
              wait_for_rows: Callable[[int], None] | None) -> None:
        """Send the process the columns (their memory files, and where each column lies in its file)
        and the run's shadows."""
        self._wait_for_rows = wait_for_rows
        # (the copies of columns that were not in memory files must live until their files are sent)
        descriptors, layout, _copies = shared.describe_columns(dict(columns))
        header = (json.dumps({"shadow_names": shadow_names, "layout": layout}) + "\n").encode()
        self._started = True
        self._send(header, descriptors)

    def note(self, first_row: int, end_row: int, phase_name: str) -> None:
        """The rows first_row .. end_row - 1 are recorded, flown in `phase_name`."""
        if phase_name != self._phase_name:
            self._phase_name = phase_name
            self._phase_starts.append((first_row, phase_name))
        self._rows = end_row
        if self._rows - self._sent_rows >= LOG_PROCESS_ROWS + LOG_PROCESS_LAG_ROWS:
            self._tell(self._rows - LOG_PROCESS_LAG_ROWS)

    def _tell(self, rows: int) -> None:
        if self._wait_for_rows is not None:
            self._wait_for_rows(rows)
        told = [start for start in self._phase_starts if start[0] < rows]
        self._phase_starts = self._phase_starts[len(told):]
        message = "".join(json.dumps(["phase", row, name]) + "\n" for row, name in told)
        self._sent_rows = rows
        self._send((message + json.dumps(["rows", rows]) + "\n").encode())

    def _send(self, message: bytes, descriptors: Iterable[int] = ()) -> None:
        if self._socket is None or self._failed:
            return
        try:
            sent = socket.send_fds(self._socket, [message], list(descriptors)) if descriptors else 0
            self._socket.sendall(message[sent:])
        except OSError:  # the process ended early; finish() reports how
            self._failed = True

    def finish(self) -> None:
        """Tell the process of the last rows, close the socket's sending side and wait for the process
        to have written them and closed its logs. The process is then left to exit on its own
        (tearing down a copy of the loop's address space takes it 3-6 ms) and is reaped later
        (_reap_log_processes; a thread waiting for it took 1-4 ms to start)."""
        if self._socket is None:
            return
        try:
            if self._started:
                self._tell(self._rows)
        finally:
            reply = b""
            try:
                self._socket.shutdown(socket.SHUT_WR)
                while len(reply) < len(_LOGS_CLOSED) and (chunk := self._socket.recv(len(_LOGS_CLOSED))):
                    reply += chunk
            except OSError:
                pass
            self._socket.close()
            self._socket = None
            if reply == _LOGS_CLOSED:
                _exiting_log_processes.append(self.pid)
            else:
                _, status = os.waitpid(self.pid, 0)
                logger.error("telemetry: the log process failed (wait status %d); the tlog may be incomplete", status)


_LOGS_CLOSED = b"closed"
_exiting_log_processes: list[int] = []  # finished log processes, not reaped yet


def _reap_log_processes() -> None:
    """Reap the finished log processes that have exited (when the next one is forked, and at exit)."""
    for pid in list(_exiting_log_processes):
        try:
            reaped, _ = os.waitpid(pid, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere
            reaped = pid
        if reaped:
            _exiting_log_processes.remove(pid)


atexit.register(_reap_log_processes)
_MAX_COLUMN_FILES = 1024  # memory files a start message may carry (a recorder has a few dozen tables)


def _serve_log(telemetry: "Telemetry", connection: socket.socket) -> None:
    """The log process: start `telemetry` on the columns the first message lays out, feed it the rows
    the later ones announce, close it when the socket closes and say so."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    status = 0
    try:
        buffered, descriptors, _, _ = socket.recv_fds(connection, 65536, _MAX_COLUMN_FILES)
        chunk = buffered
        while chunk and b"\n" not in buffered:
            chunk = connection.recv(65536)
            buffered += chunk
        if b"\n" in buffered:  # started (else closed before start: the logs stay empty)
            header, buffered = buffered.split(b"\n", 1)
            started = json.loads(header)
            columns = shared.attach_columns(descriptors, started["layout"])
            telemetry.start(columns, started["shadow_names"])
            times = columns["time"]
            phase_name, done = "", 0
            phase_starts: list[tuple[int, str]] = []  # (first row, name) announced, not yet reached
            while True:
                *lines, buffered = buffered.split(b"\n")
                for line in lines:
                    kind, *fields = json.loads(line)
                    if kind == "phase":
                        phase_starts.append((fields[0], fields[1]))
                        continue
                    rows = fields[0]
                    while done < rows:  # a segment a phase
                        while phase_starts and phase_starts[0][0] <= done:
                            phase_name = phase_starts.pop(0)[1]
                        end = min(rows, phase_starts[0][0]) if phase_starts else rows
                        telemetry.update_segment(done, times[done:end], phase_name)
                        done = end
                    telemetry.flush()  # a batch a hand-over: at the end only the last one is left to build
                chunk = connection.recv(65536)
                if not chunk:
                    break
                buffered += chunk
        telemetry.close()
        try:
            connection.sendall(_LOGS_CLOSED)
        except OSError:  # the loop's process is gone (killed): nobody waits
            pass
    except BaseException:
        traceback.print_exc()
        status = 1
    finally:
        os._exit(status)


class TlogSink:
    """A tlog file: each packet preceded by its 8-byte big-endian us timestamp (epoch + simulated
    time), flushed after every batch so an interrupted run leaves a readable file."""

    default_rates = LOG_RATES
    wall_clock_heartbeat = False

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._sequence = 0

    def close_copy(self) -> None:
        """Close this process's copy of the file, for a LogProcess that writes it (nothing is
        buffered: it is handed over before the first batch)."""
        self._file.close()

    def send(self, messages: mavlink_frames.Messages, epoch_us: int) -> None:
        # the low two bits of the stamp hold MAVProxy's link number
        stamps = _unix_time_us(epoch_us, messages.times_s) & ~3
        data, _ = mavlink_frames.frame(messages, self._sequence, SYSTEM_ID, COMPONENT_ID, stamps_us=stamps)
        self._sequence = (self._sequence + len(messages)) % 256
        self._file.write(data)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


class LiveSink:
    """A live MAVLink stream over UDP (`udpout:HOST:PORT` sends to a ground station listening there,
    `udpin:HOST:PORT` listens and answers the first ground station that sends to it), paced to the wall clock `speed`
    times faster than real time. Heartbeats go out on wall time from a background thread. Send
    errors and a missing listener are logged as warnings; the run goes on."""

    default_rates = LIVE_RATES
    wall_clock_heartbeat = True

    _POLL_INTERVAL_S = 0.05
    _RECOVERY_QUIET_S = 3.0  # with no listener every other UDP send fails: this long without error = back
    _GROUND_STATION_GRACE_S = 3.0  # udpin: how long a ground station may take to say hello
    _PEER_SILENCE_S = 10.0  # udpin: how long the answered ground station may be silent before another is
    _MAX_LAG_S = 0.25  # further behind the wall clock than this, pacing restarts from now (no catch-up burst)

    def __init__(self, url: str, speed: float = 1.0) -> None:
        if not (isinstance(speed, (int, float)) and math.isfinite(speed) and speed > 0.0):
            raise ValueError(f"live telemetry speed must be a finite factor > 0, got {speed!r}")
        scheme, separator, address = url.partition(":")
        host, _, port_text = address.rpartition(":")
        port_valid = port_text.isdigit() and 0 < int(port_text) < 65536
        if scheme not in ("udpout", "udpin") or not separator or not host or not port_valid:
            raise ValueError(f"live telemetry URL must be udpout:HOST:PORT or udpin:HOST:PORT, got {url!r}")
        self.url = url
        self.speed = float(speed)
        self._listening = scheme == "udpin"
        try:
            self._connection = mavutil.mavlink_connection(
                url, source_system=SYSTEM_ID, source_component=COMPONENT_ID
            )
            if not self._listening:
                # a connected UDP socket reports "port unreachable" as ConnectionRefusedError on a later
                # send, which is how a missing listener is noticed (pymavlink's own write hides errors)
                self._connection.port.connect((socket.gethostbyname(host), int(port_text)))
        except OSError as error:
            raise OSError(f"live telemetry: cannot open {url}: {error}") from error
        self._sequence = 0
        self._lock = threading.Lock()
        self._wall_anchor_s: float | None = None
        self._sim_anchor_s = 0.0
        self._failing_since: float | None = None
        self._last_failure_wall_s = 0.0
        self._warned_no_ground_station = False
        self._ground_stations: set = set()
        self._heartbeat = None
        self._heartbeat_period_s = 1.0
        self._last_heartbeat_wall_s = -math.inf
        self._opened_wall_s = time.monotonic()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._keep_alive, name=f"telemetry {url}", daemon=True)
        self._thread.start()

    def set_heartbeat(self, message: mavlink_frames.Messages, rate_hz: float | None = None) -> None:
        """The heartbeat to repeat on wall time (sent at once, so a state change shows promptly)."""
        if rate_hz is not None:
            self._heartbeat_period_s = 1.0 / rate_hz
        self._heartbeat = message
        self._send_heartbeat()

    def _write(self, messages: mavlink_frames.Messages) -> None:
        """Number and send `messages`, one datagram per packet (under `self._lock`)."""
        data, offsets = mavlink_frames.frame(messages, self._sequence, SYSTEM_ID, COMPONENT_ID)
        self._sequence = (self._sequence + len(messages)) % 256
        for start, end in zip(offsets[:-1].tolist(), offsets[1:].tolist()):
            self._write_packet(data[start:end])

    def _write_packet(self, packet: bytes) -> None:
        try:
            if self._listening:
                self._connection.write(packet)  # pymavlink sends to every ground station heard from
            else:
                self._connection.port.send(packet)
        except OSError as error:
            self._note_failure(error)

    def send(self, messages: mavlink_frames.Messages, epoch_us: int) -> None:
        """Each step's messages when the wall clock reaches its (scaled) simulated time."""
        times = messages.times_s
        starts = np.flatnonzero(np.concatenate(([True], times[1:] != times[:-1])))
        for start, end in zip(starts.tolist(), [*starts[1:].tolist(), len(times)]):
            self._pace(float(times[start]))
            with self._lock:
                self._write(messages.select(slice(start, end)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._connection.close()

    def _pace(self, time_s: float) -> None:
        now = time.monotonic()
        if self._wall_anchor_s is None:
            self._wall_anchor_s, self._sim_anchor_s = now, time_s
        wait_s = self._wall_anchor_s + (time_s - self._sim_anchor_s) / self.speed - now
        if wait_s > 0.0:
            time.sleep(wait_s)
        elif wait_s < -self._MAX_LAG_S:
            self._wall_anchor_s -= wait_s

    def _send_heartbeat(self) -> None:
        if self._heartbeat is None:
            return  # Telemetry hands over the first one right after construction
        with self._lock:
            self._write(self._heartbeat)
        now = time.monotonic()
        self._last_heartbeat_wall_s = now
        if (
            self._listening
            and not self._ground_stations
            and not self._warned_no_ground_station
            and now - self._opened_wall_s >= self._GROUND_STATION_GRACE_S
        ):
            self._warned_no_ground_station = True
            logger.warning(
                "telemetry: no ground station has contacted %s yet; the run continues and streams once one does",
                self.url,
            )

    def _note_failure(self, error: OSError) -> None:
        self._last_failure_wall_s = time.monotonic()
        if self._failing_since is None:
            self._failing_since = self._last_failure_wall_s
            reason = "no listener" if isinstance(error, ConnectionRefusedError) else "send failed"
            logger.warning("telemetry: %s at %s (%s); the run continues", reason, self.url, error)

    def _poll_ground_stations(self) -> None:
        """Drain what ground stations send us, and answer the first of them only: pymavlink would send
        the stream to every address that ever sent a datagram, which on a public bind is a reflector
        (a few bytes from a forged address buy a stream of telemetry). Another sender is taken on only
        once the first has been silent for _PEER_SILENCE_S (a ground station restarted on a new port)."""
        # under the lock: pymavlink's write iterates over the set of senders that recv() grows
        with self._lock:
            try:
                while self._connection.recv():
                    pass
            except OSError as error:
                logger.warning("telemetry: receiving on %s failed (%s); the run continues", self.url, error)
            heard = self._connection.clients_last_alive
            peers = self._ground_stations
            if not peers or time.time() - max(heard.get(peer, 0.0) for peer in peers) > self._PEER_SILENCE_S:
                peers = {min(heard, key=heard.get)} if heard else set()  # the earliest heard that is still heard
            self._connection.clients.intersection_update(peers)
            for address in set(heard) - peers:
                heard.pop(address)
            new_ground_stations = peers - self._ground_stations
            self._ground_stations = set(peers)
        for address in new_ground_stations:
            logger.info("telemetry: ground station %s:%d connected to %s", *address, self.url)
        if new_ground_stations:
            self._send_heartbeat()  # a newcomer sees the vehicle at once, not at the next beat

    def _keep_alive(self) -> None:
        while not self._stop.wait(self._POLL_INTERVAL_S):
            if self._listening:
                self._poll_ground_stations()
            now = time.monotonic()
            if now - self._last_heartbeat_wall_s >= self._heartbeat_period_s:
                self._send_heartbeat()
            if self._failing_since is not None and now - self._last_failure_wall_s > self._RECOVERY_QUIET_S:
                self._failing_since = None
                logger.info("telemetry: sends to %s succeed again", self.url)


def open_live_sink(url: str, speed: float = 1.0) -> LiveSink:
    """The live sink for `fastrot run ... --mavlink URL --speed X`."""
    return LiveSink(url, speed)


def replay(
    run_dir: str | Path,
    url: str,
    speed: float = 1.0,
    rates: Mapping[str, float] | None = None,
    epoch_unix_s: float = DEFAULT_EPOCH_UNIX_S,
) -> int:
    """Stream a finished run folder's `timeseries.npz` live again (`fastrot replay RUN_DIR --mavlink URL`)
    through the same `Telemetry` a run uses; returns the number of steps streamed."""
    path = Path(run_dir) / "timeseries.npz"
    if not path.is_file():
        raise FileNotFoundError(f"replay: {path} not found (is {run_dir} a run folder?)")
    with np.load(path, allow_pickle=False) as archive:
        recorded = {key: archive[key] for key in archive.files}
    for key in ("time", "phase_names", "phase_index"):
        if key not in recorded:
            raise KeyError(f"replay: {path} has no {key!r} (format: docs/run-folder.md)")
    times = recorded["time"]
    shadow_names = [str(name) for name in recorded.get("shadow_names", [])]
    for key in ["phase_index", *required_columns(shadow_names)]:
        if key not in recorded:
            raise KeyError(f"replay: {path} has no {key!r} (format: docs/run-folder.md)")
        if len(recorded[key]) != len(times):
            raise ValueError(f"replay: {path}: {key!r} has {len(recorded[key])} rows, 'time' has {len(times)}")
    phase_names = [str(name) for name in recorded["phase_names"]]
    phase_index = recorded["phase_index"]
    if len(phase_index) and not (0 <= phase_index.min() and phase_index.max() < len(phase_names)):
        raise ValueError(f"replay: {path}: 'phase_index' points outside 'phase_names' ({len(phase_names)} names)")

    telemetry = Telemetry([open_live_sink(url, speed)], rates=rates, epoch_unix_s=epoch_unix_s)
    try:
        telemetry.start(recorded, shadow_names)
        # segments of one phase within one live batch's span (the sink paces each step's messages)
        batch = np.floor(np.asarray(times, dtype=float) / LIVE_BATCH_S)
        starts = np.flatnonzero((np.diff(batch) != 0) | (np.diff(phase_index) != 0)) + 1
        for first, end in zip([0, *starts.tolist()], [*starts.tolist(), len(times)]):
            if end > first:
                telemetry.update_segment(first, times[first:end], phase_names[int(phase_index[first])])
    finally:
        telemetry.close()
    return len(times)
