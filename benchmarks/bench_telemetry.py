"""Cost of telemetry per IMU step: µs per step of `Telemetry.update` plus the batched packing.

Runs 60 s of simulated time at 200 Hz (12 000 steps) through a tlog sink at the log-default rates,
with two shadow estimators (AHRS2 and AHRS3 on), and reports the mean cost per step (the calls and
every batch they send, up to and including `close`), the cost of a call with nothing due, and the
cost per message sent; best of three repetitions, since other work on the machine only ever adds
time. A live sink (udpout to a closed local port, pacing off by a huge speed factor) is measured the
same way; its "no listener" warning is expected. Each is told of the steps one at a time
(`Telemetry.update`), and as the co-simulation tells it, HAND_ON_ROWS rows at a time
(`Telemetry.update_rows`).

    PYTHONPATH=. python benchmarks/bench_telemetry.py
"""

from __future__ import annotations

import math
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from fastrot.cosim import HAND_ON_ROWS
from fastrot.telemetry import ESTIMATE_ATTRIBUTES, Telemetry, TlogSink, open_live_sink

IMU_RATE_HZ = 200.0
STEP_BUDGET_US = 1e6 / IMU_RATE_HZ
SIM_TIME_S = 60.0
SHADOWS = ("dcm2010", "no_boost")


def yaw_rotations(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    dcm = np.zeros((len(angles), 3, 3))
    dcm[:, 0, 0], dcm[:, 0, 1], dcm[:, 1, 0], dcm[:, 1, 1], dcm[:, 2, 2] = c, -s, s, c, 1.0
    return dcm


def recorded_columns(steps: int) -> dict[str, np.ndarray]:
    """A run's columns (keys of docs/run-folder.md) for a body yawing at 500 deg/s."""
    time_s = np.arange(steps) / IMU_RATE_HZ
    angles = math.radians(500.0) * time_s
    ones = np.ones(steps)
    columns = {
        "truth_dcm": yaw_rotations(angles), "truth_body_rate": np.outer(ones, [0.0, 0.0, 8.7]),
        "truth_specific_force": np.outer(ones, [0.3, 0.1, -9.5]), "truth_velocity_ned": np.outer(ones, [40.0, 5.0, 20.0]),
        "truth_position_ned": np.outer(time_s, [40.0, 5.0, 20.0]), "truth_latitude": math.radians(47.4) * ones,
        "time": time_s, "truth_longitude": math.radians(8.5) * ones, "truth_altitude": 800.0 - 20.0 * time_s,
        "sensor_gyro": np.outer(ones, [0.1, 0.2, 8.7]), "sensor_accel": np.outer(ones, [0.3, 0.1, -9.5]),
        "sensor_mag": np.outer(ones, [21.0, 1.5, 43.0]), "sensor_mag_count": np.arange(steps) // 50,
        "sensor_airspeed": 45.0 * ones, "sensor_gps_velocity": np.outer(ones, [40.1, 4.9, 20.2]),
        "sensor_gps_count": np.arange(steps) // 50 + 1,
        "sensor_gps_position": np.stack((math.radians(47.4) * ones, math.radians(8.5) * ones, 801.0 - 20.0 * time_s), axis=-1),
        "control_aileron": ones, "control_elevator": 0.1 * ones, "control_rudder": 0.0 * ones,
    }  # fmt: skip
    for prefix, offset in (("est_", 0.0), *((f"shadow__{name}__", 0.1 * (i + 1)) for i, name in enumerate(SHADOWS))):
        dcm = yaw_rotations(angles + offset)
        half = 0.5 * (angles + offset)
        estimate = {
            "q": np.stack((np.cos(half), 0 * ones, 0 * ones, np.sin(half)), axis=-1), "dcm": dcm,
            "euler": np.stack((0.01 * ones, -0.02 * ones, np.arctan2(dcm[:, 1, 0], dcm[:, 0, 0])), axis=-1),
            "gyro_gain": np.outer(ones, [1.0, 0.99, 0.95]), "gyro_drift": np.outer(ones, [1e-3, -1e-3, 2e-3]),
            "spin_rate": 8.7 * ones, "gain_boost": 10.0 * ones, "error_roll_pitch": 0.01 * ones,
            "error_yaw": 0.1 * ones, "integrators_frozen": ones, "calibrating": ones, "rejected_samples": 0 * ones,
        }  # fmt: skip
        assert set(estimate) == set(ESTIMATE_ATTRIBUTES)
        columns.update({prefix + name: values for name, values in estimate.items()})
    return columns


class CountingSink:
    """A sink that counts the messages it is handed on their way to the real one."""

    def __init__(self, sink) -> None:
        self.sink, self.sent = sink, 0
        self.default_rates, self.wall_clock_heartbeat = sink.default_rates, sink.wall_clock_heartbeat

    def send(self, messages, epoch_us) -> None:
        self.sent += len(messages)
        self.sink.send(messages, epoch_us)

    def set_heartbeat(self, message, rate_hz=None) -> None:
        self.sink.set_heartbeat(message, rate_hz)

    def close(self) -> None:
        self.sink.close()


def time_steps(telemetry: Telemetry, columns: dict, steps: int, rows_per_call: int) -> tuple[float, list[float]]:
    """Wall time of the update calls for `steps` steps and `close`, and the time of each call:
    `update` for each step (rows_per_call 1), or `update_rows` for that many at a time."""
    clock = time.perf_counter
    per_call = []
    start = clock()
    telemetry.start(columns, SHADOWS)
    for first in range(0, steps, rows_per_call):
        before = clock()
        if rows_per_call == 1:
            telemetry.update(first / IMU_RATE_HZ, first, "roll")
        else:
            telemetry.update_rows(first, min(first + rows_per_call, steps), 1.0 / IMU_RATE_HZ, "roll")
        per_call.append(clock() - before)
    telemetry.close()
    return clock() - start, per_call


def report(label: str, make_sink, rows_per_call: int, repeats: int = 3) -> None:
    steps = int(SIM_TIME_S * IMU_RATE_HZ)
    columns = recorded_columns(steps)
    time_steps(Telemetry([make_sink()]), columns, 400, rows_per_call)  # warm-up: first-call setup, imports, caches
    means, quiet, per_message = [], [], []
    for _ in range(repeats):
        sink = CountingSink(make_sink())
        total_s, per_call = time_steps(Telemetry([sink]), columns, steps, rows_per_call)
        per_call_us = np.array(per_call) * 1e6
        means.append(total_s * 1e6 / steps)
        quiet.append(np.median(per_call_us))  # most calls have nothing due
        per_message.append(total_s * 1e6 / sink.sent)
    best = int(np.argmin(means))
    all_means = ", ".join(f"{mean:.1f}" for mean in means)
    print(f"{label}: {steps} steps ({SIM_TIME_S:.0f} s simulated at {IMU_RATE_HZ:.0f} Hz), "
          f"{sink.sent / SIM_TIME_S:.0f} messages/s; best of {repeats} (all: {all_means} us)")
    share = 100 * means[best] / STEP_BUDGET_US
    print(f"  mean per step     {means[best]:8.2f} us = {share:.2f} % of a {STEP_BUDGET_US:.0f} us step")
    if rows_per_call == 1:
        print(f"  nothing due       {quiet[best]:8.2f} us (median call)")
    print(f"  per message sent  {per_message[best]:8.2f} us")


def closed_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def main() -> None:
    port = closed_udp_port()
    for rows_per_call, how in ((1, "a step per call"), (HAND_ON_ROWS, f"{HAND_ON_ROWS} rows per call, as the co-simulation")):
        with tempfile.TemporaryDirectory() as folder:
            report(f"tlog, log-default rates, {how}", lambda: TlogSink(Path(folder) / "telemetry.tlog"), rows_per_call)
        report(f"live udpout, live-default rates, no pacing, {how}",
               lambda: open_live_sink(f"udpout:127.0.0.1:{port}", speed=1e9), rows_per_call)


if __name__ == "__main__":
    main()
