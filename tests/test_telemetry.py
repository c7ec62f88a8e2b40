"""MAVLink telemetry against real clients on 127.0.0.1: mavlogdump, a pymavlink listener, MAVProxy.

Inputs are synthetic: a body spinning about a tilted axis, an estimate that lags it by a known
rotation, and shadow estimates with their own offsets, so every decoded field has a known value.
"""

from __future__ import annotations

import json
import logging
import math
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from fastrot.metrics import euler_from_dcm
from fastrot.plant import Truth
from fastrot.shared import shared_zeros
from fastrot.telemetry import (
    LIVE_RATES,
    LOG_PROCESS_LAG_ROWS,
    LOG_RATES,
    NAMED_VALUES,
    LiveSink,
    Telemetry,
    TlogSink,
    open_live_sink,
    orthonormality_error,
    quaternion_from_dcm,
    replay,
    required_columns,
)

EPOCH_UNIX_S = 1_500_000_000.0
IMU_RATE_HZ = 200.0
SPIN_AXIS = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
SPIN_RATE = math.radians(500.0)
LATITUDE, LONGITUDE = math.radians(47.4), math.radians(8.5)
SHADOW_OFFSETS_DEG = {"dcm2010": 7.0, "no_boost": 3.0}  # each shadow off the truth by this much pitch
PITCH_AXIS = np.array([0.0, 1.0, 0.0])


def rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues' formula: rotation by `angle` about the unit vector `axis`."""
    x, y, z = axis
    skew = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(angle) * skew + (1.0 - math.cos(angle)) * skew @ skew


def dcm_from_quaternion(q) -> np.ndarray:
    w, x, y, z = q
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def fake_estimate(dcm: np.ndarray, step: int) -> SimpleNamespace:
    """An estimate with every attribute Telemetry reads; q is derived independently of the code under test."""
    angle = math.acos(max(-1.0, min(1.0, (np.trace(dcm) - 1.0) / 2.0)))
    axis = np.array([dcm[2, 1] - dcm[1, 2], dcm[0, 2] - dcm[2, 0], dcm[1, 0] - dcm[0, 1]])
    axis = axis / np.linalg.norm(axis) if np.linalg.norm(axis) > 1e-12 else np.array([1.0, 0.0, 0.0])
    q = np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * axis))
    return SimpleNamespace(
        q=q,
        euler=euler_from_dcm(dcm),
        dcm=dcm,
        gyro_gain=np.array([1.0, 1.0 - 1e-4 * step, 1.0 / 1.05]),
        gyro_drift=np.array([1e-3, -2e-3, 3e-3]),
        feedback=np.array([0.01, 0.02, -0.03]),
        spin_rate=SPIN_RATE,
        gain_boost=10.0,
        error_roll_pitch=0.02,
        error_yaw=0.05,
        integrators_frozen=True,
        calibrating=step % 2 == 0,
        rejected_samples=0,
    )


def synthetic_step(step: int, shadow_names=tuple(SHADOW_OFFSETS_DEG)):
    """(time, truth, sample, estimate, shadows, controls, phase) of IMU step `step`."""
    time_s = step / IMU_RATE_HZ
    truth = Truth()
    truth.time = time_s
    truth.dcm[...] = rotation(SPIN_AXIS, SPIN_RATE * time_s)
    truth.body_rate[...] = SPIN_RATE * SPIN_AXIS
    truth.specific_force[...] = (0.5, -0.25, -9.0)
    truth.velocity_ned[...] = (30.0, 10.0, 20.0)
    truth.position_ned[...] = truth.velocity_ned * time_s
    truth.latitude = LATITUDE + truth.position_ned[0] / 6.371e6
    truth.longitude = LONGITUDE
    truth.altitude = 500.0 - truth.position_ned[2]
    truth.airspeed = 37.0
    sample = SimpleNamespace(
        gyro=1.02 * truth.body_rate,
        accel=truth.specific_force.copy(),
        mag=np.array([21.0, 1.5, 43.0]),
        mag_count=step // 50,  # 4 Hz
        airspeed=36.5,
        # a 4 Hz receiver whose first fix comes at 0.5 s; it reads a little off the truth
        gps_velocity=np.array([29.5, 10.5, 19.75]) if step >= 100 else np.zeros(3),
        # and its position 2 m north of and 3 m below the truth (0.1 s old and off by a few metres)
        gps_position=(np.array([truth.latitude + 2.0 / 6.371e6, LONGITUDE, truth.altitude - 3.0])
                      if step >= 100 else np.zeros(3)),
        gps_count=max(0, step // 50 - 1),
    )
    lag = rotation(np.array([1.0, 0.0, 0.0]), math.radians(2.0))
    estimate = fake_estimate(truth.dcm @ lag, step)
    shadows = {
        name: fake_estimate(truth.dcm @ rotation(PITCH_AXIS, math.radians(SHADOW_OFFSETS_DEG[name])), step)
        for name in shadow_names
    }
    phase = "glide" if time_s < 1.0 else "roll"
    return time_s, truth, sample, estimate, shadows, (0.5, -0.25, 0.1), phase


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def synthetic_columns(steps: int, shadow_names=tuple(SHADOW_OFFSETS_DEG)) -> tuple[dict, list]:
    """The recorded columns (keys of docs/run-folder.md) of synthetic steps 0 .. steps-1, and the steps."""
    rows = [synthetic_step(step, shadow_names) for step in range(steps)]
    series = {
        "time": np.array([row[0] for row in rows]),
        "phase_names": np.array(["glide", "roll"]),
        "phase_index": np.array([0 if row[6] == "glide" else 1 for row in rows]),
        "shadow_names": np.array(shadow_names, dtype=str),
    }
    for attribute in ("dcm", "body_rate", "specific_force", "velocity_ned", "position_ned",
                      "latitude", "longitude", "altitude", "airspeed", "alpha", "beta"):  # fmt: skip
        series[f"truth_{attribute}"] = np.array([np.copy(getattr(row[1], attribute)) for row in rows])
    for attribute in ("gyro", "accel", "mag", "mag_count", "airspeed", "gps_velocity", "gps_position", "gps_count"):
        series[f"sensor_{attribute}"] = np.array([getattr(row[2], attribute) for row in rows])
    for index, name in enumerate(("aileron", "elevator", "rudder")):
        series[f"control_{name}"] = np.array([row[5][index] for row in rows])
    for attribute in vars(rows[0][3]):
        series[f"est_{attribute}"] = np.array([getattr(row[3], attribute) for row in rows])
        for name in shadow_names:
            series[f"shadow__{name}__{attribute}"] = np.array([getattr(row[4][name], attribute) for row in rows])
    return series, rows


def feed(telemetry: Telemetry, series: dict) -> None:
    """Start `telemetry` on the columns and tell it of every row, in order."""
    telemetry.start(series, [str(name) for name in series["shadow_names"]])
    for row, time_s in enumerate(series["time"].tolist()):
        telemetry.update(time_s, row, str(series["phase_names"][series["phase_index"][row]]))


def run_steps(telemetry: Telemetry, steps: int) -> dict[int, tuple]:
    """Feed `steps` synthetic steps; returns them keyed by time in ms (how MAVLink stamps them)."""
    series, rows = synthetic_columns(steps)
    feed(telemetry, series)
    return {round(row[0] * 1000): row for row in rows}


def mavlogdump_json(path: Path) -> list[dict]:
    result = subprocess.run(
        [sys.executable, "-m", "pymavlink.tools.mavlogdump", "--format", "json", "--show-source", str(path)],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    return [json.loads(line) for line in result.stdout.splitlines() if line.startswith("{")]


def count_tlog_records(path: Path) -> int:
    """Walk the tlog's framing independently of pymavlink: 8-byte stamp, then one MAVLink 2 packet."""
    data = path.read_bytes()
    offset = records = 0
    while offset < len(data):
        assert data[offset + 8] == 0xFD, f"no MAVLink 2 start byte after the timestamp at byte {offset}"
        payload_length = data[offset + 9]
        offset += 8 + 10 + payload_length + 2
        records += 1
    assert offset == len(data), "the file ends inside a record"
    return records


def assert_attitude_matches(decoded: dict, fed: dict) -> None:
    _, truth, sample, estimate, *_ = fed[decoded["time_boot_ms"]]
    np.testing.assert_allclose(
        [decoded["roll"], decoded["pitch"], decoded["yaw"]], estimate.euler, atol=1e-6
    )
    expected_rates = sample.gyro * estimate.gyro_gain + estimate.gyro_drift
    np.testing.assert_allclose(
        [decoded["rollspeed"], decoded["pitchspeed"], decoded["yawspeed"]], expected_rates, rtol=1e-6
    )


def test_tlog_reads_clean_with_mavlogdump_and_matches_the_inputs(tmp_path):
    path = tmp_path / "telemetry.tlog"
    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S)
    fed = run_steps(telemetry, 400)  # 2 s at 200 Hz
    telemetry.close()

    records = mavlogdump_json(path)
    types = [record["meta"]["type"] for record in records]
    assert "BAD_DATA" not in types
    assert len(records) == count_tlog_records(path)
    assert set(LOG_RATES) <= set(types) | {"HEARTBEAT"}
    assert {(r["meta"]["srcSystem"], r["meta"]["srcComponent"]) for r in records} == {(1, 1)}

    # every message at its rate: 2 s of 50 Hz attitude = 100, heartbeats at 0 s and 1 s plus the closing one
    assert types.count("ATTITUDE") == 100
    assert types.count("NAMED_VALUE_FLOAT") == 20 * len(NAMED_VALUES)
    assert types.count("HEARTBEAT") == 3

    timestamps = np.array([record["meta"]["timestamp"] for record in records])
    assert np.all(np.diff(timestamps) >= 0.0)
    for record in records:
        data = record["data"]
        if record["meta"]["type"] == "ATTITUDE":
            assert_attitude_matches(data, fed)
            assert record["meta"]["timestamp"] == pytest.approx(EPOCH_UNIX_S + data["time_boot_ms"] / 1000.0, abs=5e-6)
        if record["meta"]["type"] == "SYSTEM_TIME":
            assert data["time_unix_usec"] == EPOCH_UNIX_S * 1e6 + data["time_boot_ms"] * 1000
    assert timestamps[-1] == pytest.approx(EPOCH_UNIX_S + 399 / IMU_RATE_HZ, abs=5e-6)

    # SIM_STATE carries the truth fed at the same instant (SIM_STATE has no time field: use the stamp)
    sim_states = [r for r in records if r["meta"]["type"] == "SIM_STATE"]
    assert len(sim_states) == 100
    for record in sim_states:
        data = record["data"]
        time_ms = round((record["meta"]["timestamp"] - EPOCH_UNIX_S) * 1000)
        truth = fed[time_ms][1]
        q = [data["q1"], data["q2"], data["q3"], data["q4"]]
        np.testing.assert_allclose(dcm_from_quaternion(q), truth.dcm, atol=1e-6)
        np.testing.assert_allclose([data["roll"], data["pitch"], data["yaw"]], euler_from_dcm(truth.dcm), atol=1e-6)
        np.testing.assert_allclose([data["xgyro"], data["ygyro"], data["zgyro"]], truth.body_rate, rtol=1e-6)
        np.testing.assert_allclose([data["vn"], data["ve"], data["vd"]], truth.velocity_ned, rtol=1e-6)
        assert data["lat_int"] == round(math.degrees(truth.latitude) * 1e7)
        assert data["lon_int"] == round(math.degrees(truth.longitude) * 1e7)
        assert data["lat"] == pytest.approx(math.degrees(truth.latitude), abs=1e-5)
        assert data["alt"] == pytest.approx(truth.altitude, abs=1e-3)

    # the shadows, in order, as AHRS2 and AHRS3; gains and boost as named values
    texts = [r["data"]["text"] for r in records if r["meta"]["type"] == "STATUSTEXT"]
    for message_type, name in zip(("AHRS2", "AHRS3"), SHADOW_OFFSETS_DEG):
        assert f"{message_type} = shadow {name}" in texts
        shadow_records = [r for r in records if r["meta"]["type"] == message_type]
        assert len(shadow_records) == 100
        for record in shadow_records:
            data = record["data"]
            shadow = fed[round((record["meta"]["timestamp"] - EPOCH_UNIX_S) * 1000)][4][name]
            np.testing.assert_allclose([data["roll"], data["pitch"], data["yaw"]], shadow.euler, atol=1e-6)
    named = {r["data"]["name"]: r["data"]["value"] for r in records if r["meta"]["type"] == "NAMED_VALUE_FLOAT"}
    assert named["GGAIN_Z"] == pytest.approx(1.0 / 1.05, rel=1e-6)
    assert named["GBOOST"] == pytest.approx(10.0)
    assert [t for t in texts if t.startswith("phase")] == ["phase: glide", "phase: roll"]


def receive(listener, message_type: str, timeout_s: float = 10.0):
    message = listener.recv_match(type=message_type, blocking=True, timeout=timeout_s)
    assert message is not None, f"no {message_type} within {timeout_s} s"
    return message


class Collector:
    """A pymavlink udpin listener that drains its socket from a thread while the stream runs
    (a loopback UDP buffer holds only a few hundred small datagrams)."""

    def __init__(self) -> None:
        self.port = free_udp_port()
        self.url = f"udpout:127.0.0.1:{self.port}"
        self._listener = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", dialect="ardupilotmega")
        self.messages: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._drain, daemon=True)
        self._thread.start()

    def _drain(self) -> None:
        while not self._stop.is_set():
            message = self._listener.recv_match(blocking=True, timeout=0.05)
            if message is not None:
                self.messages.append(message)

    def stop(self, linger_s: float = 0.3) -> list:
        time.sleep(linger_s)  # the last datagrams are still in flight
        self._stop.set()
        self._thread.join()
        self._listener.close()
        return self.messages

    def of_type(self, message_type: str) -> list:
        return [message for message in self.messages if message.get_type() == message_type]


def test_live_udpout_reaches_a_pymavlink_listener():
    collector = Collector()
    try:
        telemetry = Telemetry([open_live_sink(collector.url, speed=20.0)])
        fed = run_steps(telemetry, 200)
        telemetry.close()
    finally:
        collector.stop()
    heartbeats = collector.of_type("HEARTBEAT")
    for heartbeat in heartbeats:
        assert (heartbeat.get_srcSystem(), heartbeat.get_srcComponent()) == (1, 1)
        assert heartbeat.type == mavlink.MAV_TYPE_FIXED_WING
        assert heartbeat.autopilot == mavlink.MAV_AUTOPILOT_GENERIC
    armed = [bool(heartbeat.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED) for heartbeat in heartbeats]
    # standby before the first step, armed while flying, disarmed after close
    assert armed[0] is False and True in armed and armed[-1] is False
    attitudes = collector.of_type("ATTITUDE")
    assert len(attitudes) == 10  # 1 s at the 10 Hz live default
    for attitude in attitudes:
        assert_attitude_matches(attitude.to_dict(), fed)
    quaternions = collector.of_type("ATTITUDE_QUATERNION")
    for quaternion in quaternions:
        estimate = fed[quaternion.time_boot_ms][3]
        np.testing.assert_allclose([quaternion.q1, quaternion.q2, quaternion.q3, quaternion.q4], estimate.q, atol=1e-6)


def test_live_stream_is_paced_and_heartbeats_run_on_wall_time():
    collector = Collector()
    try:
        telemetry = Telemetry([open_live_sink(collector.url, speed=4.0)])
        start = time.monotonic()
        run_steps(telemetry, 401)  # 2 s of simulated time at 4x: 0.5 s of wall time
        streamed_s = time.monotonic() - start
        time.sleep(2.2)  # the run "pauses": no update() calls, heartbeats must keep coming
        telemetry.close()
    finally:
        collector.stop()
    assert 0.45 <= streamed_s <= 1.5  # unpaced, the 401 calls take under 0.1 s
    assert len(collector.of_type("ATTITUDE")) == 21  # 10 Hz live default over 0..2 s
    assert len(collector.of_type("HEARTBEAT")) >= 4  # opening, armed, >= 2 during the pause, closing


def test_live_udpin_answers_a_ground_station_that_calls_in():
    port = free_udp_port()
    telemetry = Telemetry([open_live_sink(f"udpin:127.0.0.1:{port}", speed=1.0)])
    ground_station = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", dialect="ardupilotmega", source_system=255)
    try:
        ground_station.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        heartbeat = receive(ground_station, "HEARTBEAT", timeout_s=5.0)
        assert (heartbeat.get_srcSystem(), heartbeat.get_srcComponent()) == (1, 1)
        fed = run_steps(telemetry, 100)  # 0.5 s: past the first live batch (LIVE_BATCH_S)
        assert_attitude_matches(receive(ground_station, "ATTITUDE").to_dict(), fed)
    finally:
        telemetry.close()
        ground_station.close()


def test_live_udpin_answers_its_first_ground_station_only():
    """Datagrams from other senders get nothing back: a udpin listener is no reflector."""
    import socket

    port = free_udp_port()
    telemetry = Telemetry([open_live_sink(f"udpin:127.0.0.1:{port}", speed=1.0)])
    ground_station = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", dialect="ardupilotmega", source_system=255)
    strangers = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(5)]
    try:
        ground_station.mav.heartbeat_send(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        receive(ground_station, "HEARTBEAT", timeout_s=5.0)
        for stranger in strangers:
            stranger.bind(("127.0.0.1", 0))
            stranger.settimeout(0.05)
            stranger.sendto(b"\x07" * 7, ("127.0.0.1", port))
        run_steps(telemetry, 300)  # 1.5 s of stream, heartbeats included
        received = 0
        for stranger in strangers:
            try:
                while stranger.recv(4096):
                    received += 1
            except OSError:  # timed out: nothing (more) came
                pass
        assert received == 0
        assert receive(ground_station, "ATTITUDE") is not None  # the first one is still answered
    finally:
        telemetry.close()
        ground_station.close()
        for stranger in strangers:
            stranger.close()


@pytest.mark.parametrize("our_end, mavproxy_end", [("udpout", "udpin"), ("udpin", "udpout")])
def test_mavproxy_detects_the_vehicle(tmp_path, our_end, mavproxy_end):
    port = free_udp_port()
    command = [
        sys.executable, "-m", "MAVProxy.mavproxy", f"--master={mavproxy_end}:127.0.0.1:{port}", "--non-interactive",
        "--mav20", "--dialect=ardupilotmega", f"--state-basedir={tmp_path}", f"--logfile={tmp_path / 'mavproxy.tlog'}",
    ]  # fmt: skip
    mavproxy = subprocess.Popen(
        command, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path
    )
    output: list[str] = []
    detected = threading.Event()

    def read_output():
        for line in mavproxy.stdout:
            output.append(line)
            if "Detected vehicle 1:1" in line:
                detected.set()

    reader = threading.Thread(target=read_output, daemon=True)
    reader.start()
    telemetry = Telemetry([open_live_sink(f"{our_end}:127.0.0.1:{port}", speed=1.0)])
    series, _ = synthetic_columns(400)
    telemetry.start(series, list(SHADOW_OFFSETS_DEG))
    try:
        step, deadline = 0, time.monotonic() + 60.0
        while not detected.is_set() and time.monotonic() < deadline and mavproxy.poll() is None:
            telemetry.update(step / IMU_RATE_HZ, step % 400, "roll")
            step += 1
    finally:
        telemetry.close()
        mavproxy.terminate()
        try:
            mavproxy.wait(timeout=10)
        except subprocess.TimeoutExpired:
            mavproxy.kill()
            mavproxy.wait()
        reader.join(timeout=5)
    assert detected.is_set(), "MAVProxy never reported the vehicle:\n" + "".join(output[-30:])


def test_missing_listener_warns_and_the_run_goes_on(caplog):
    port = free_udp_port()  # nothing listens there
    caplog.set_level(logging.WARNING, logger="fastrot.telemetry")
    telemetry = Telemetry([open_live_sink(f"udpout:127.0.0.1:{port}", speed=50.0)])
    run_steps(telemetry, 400)
    telemetry.close()
    warnings = [record.getMessage() for record in caplog.records if record.levelno == logging.WARNING]
    assert len(warnings) == 1 and "no listener" in warnings[0] and str(port) in warnings[0]


def test_udpin_without_ground_station_warns_once(caplog, monkeypatch):
    monkeypatch.setattr(LiveSink, "_GROUND_STATION_GRACE_S", 0.0)
    caplog.set_level(logging.WARNING, logger="fastrot.telemetry")
    telemetry = Telemetry([open_live_sink(f"udpin:127.0.0.1:{free_udp_port()}", speed=50.0)])
    run_steps(telemetry, 100)
    telemetry.close()
    warnings = [record.getMessage() for record in caplog.records if record.levelno == logging.WARNING]
    assert len(warnings) == 1 and "no ground station" in warnings[0]


def write_until_killed(path: str, log_process: bool = False) -> None:
    """Child process of the interruption tests: stream a tlog without end, say when data is on disk
    (in process: two batches of LOG_BATCH_S = 5 s, 1000 IMU steps at 200 Hz) or
    handed to the log process (two hand-overs: 2,000 rows, told LOG_PROCESS_LAG_ROWS late)."""
    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S, log_process=log_process)
    series, _ = synthetic_columns(3000 if log_process else 400)
    telemetry.start(series, list(SHADOW_OFFSETS_DEG))
    announce = 2000 + (LOG_PROCESS_LAG_ROWS if log_process else 0)
    step = 0
    while True:
        if not log_process or step < 3000:
            telemetry.update(step / IMU_RATE_HZ, step % len(series["time"]), "roll")
        if step == announce:
            print("written", flush=True)
        if step >= announce:
            time.sleep(0.001)  # go on writing, at a pace that keeps the file small for mavlogdump
        step += 1


def kill_while_writing(path: Path, log_process: bool, linger_s: float) -> None:
    """Run write_until_killed in a child process, SIGKILL it `linger_s` after it says "written"."""
    code = (
        f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r}); "
        f"from test_telemetry import write_until_killed; write_until_killed({str(path)!r}, {log_process!r})"
    )
    child = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "written"
        time.sleep(linger_s)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()


def test_an_interrupted_run_leaves_a_readable_tlog(tmp_path):
    path = tmp_path / "telemetry.tlog"
    kill_while_writing(path, log_process=False, linger_s=0.3)
    records = mavlogdump_json(path)
    types = [record["meta"]["type"] for record in records]
    assert "BAD_DATA" not in types
    assert len(records) == count_tlog_records(path)
    assert types.count("ATTITUDE") >= 40


def test_a_killed_loop_leaves_its_log_process_to_finish_the_tlog(tmp_path):
    """SIGKILL ends the loop's process at once; its log process sees the pipe close and writes every
    row it was told of (2,000: ATTITUDE at 50 Hz gives 500), then the closing heartbeat."""
    path = tmp_path / "telemetry.tlog"
    kill_while_writing(path, log_process=True, linger_s=0.0)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:  # the log process is no child of ours: watch its file
        records = mavlogdump_json(path) if path.stat().st_size else []
        if records and records[-1]["meta"]["type"] == "HEARTBEAT" and records[-1]["data"]["base_mode"] == 0:
            break
        time.sleep(0.2)
    types = [record["meta"]["type"] for record in records]
    assert types[-1] == "HEARTBEAT" and records[-1]["data"]["base_mode"] == 0  # disarmed: closed properly
    assert len(records) == count_tlog_records(path)
    assert types.count("ATTITUDE") >= 500


def write_run_folder(run_dir: Path, steps: int, shadow_names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """A small timeseries.npz in the format of docs/run-folder.md, from the synthetic steps."""
    series, _ = synthetic_columns(steps, shadow_names)
    run_dir.mkdir(parents=True, exist_ok=True)
    np.savez(run_dir / "timeseries.npz", **series)
    return series


def test_replay_streams_a_run_folder(tmp_path):
    series = write_run_folder(tmp_path / "run", steps=300, shadow_names=("dcm2010",))
    collector = Collector()
    try:
        assert replay(tmp_path / "run", collector.url, speed=30.0) == 300
    finally:
        collector.stop()
    assert collector.of_type("HEARTBEAT")
    attitudes = collector.of_type("ATTITUDE")
    assert len(attitudes) == 15  # 1.5 s at the 10 Hz live default
    for attitude in attitudes:
        row = int(np.argmin(np.abs(series["time"] - attitude.time_boot_ms / 1000.0)))
        np.testing.assert_allclose([attitude.roll, attitude.pitch, attitude.yaw], series["est_euler"][row], atol=1e-6)
    assert len(collector.of_type("AHRS2")) == 15
    # SIM_STATE has no time field: it goes out in the same batch as, and right after, the ATTITUDE of its step
    sim_states = 0
    for message in collector.messages:
        if message.get_type() == "ATTITUDE":
            row = int(np.argmin(np.abs(series["time"] - message.time_boot_ms / 1000.0)))
        elif message.get_type() == "SIM_STATE":
            sim_states += 1
            q = [message.q1, message.q2, message.q3, message.q4]
            np.testing.assert_allclose(dcm_from_quaternion(q), series["truth_dcm"][row], atol=1e-6)
            assert message.lat_int == round(math.degrees(series["truth_latitude"][row]) * 1e7)
    assert sim_states == 15
    texts = [message.text for message in collector.of_type("STATUSTEXT")]
    assert texts == ["AHRS2 = shadow dcm2010", "phase: glide", "phase: roll"]


def test_replay_names_a_missing_key(tmp_path):
    series = write_run_folder(tmp_path / "run", steps=5, shadow_names=())
    del series["est_euler"]
    np.savez(tmp_path / "run" / "timeseries.npz", **series)
    with pytest.raises(KeyError, match="est_euler"):
        replay(tmp_path / "run", f"udpout:127.0.0.1:{free_udp_port()}")
    with pytest.raises(FileNotFoundError, match="timeseries.npz"):
        replay(tmp_path / "nowhere", f"udpout:127.0.0.1:{free_udp_port()}")


def test_rates_override_the_sink_defaults(tmp_path):
    path = tmp_path / "telemetry.tlog"
    telemetry = Telemetry([TlogSink(path)], rates={"ATTITUDE": 5.0, "RAW_IMU": 0.0}, epoch_unix_s=EPOCH_UNIX_S)
    run_steps(telemetry, 400)
    telemetry.close()
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    types, sequence = [], []
    while (message := log.recv_match()) is not None:
        types.append(message.get_type())
        sequence.append(message.get_seq())
    log.close()
    assert all((later - earlier) % 256 == 1 for earlier, later in zip(sequence, sequence[1:]))  # nothing lost
    assert types.count("ATTITUDE") == 10
    assert types.count("RAW_IMU") == 0
    assert types.count("SIM_STATE") == 100


@pytest.mark.parametrize(
    "rates, complaint",
    [
        ({"ATTITUDES": 5.0}, "unknown message 'ATTITUDES'"),
        ({"ATTITUDE": -1.0}, "ATTITUDE must be a finite rate"),
        ({"VFR_HUD": float("nan")}, "VFR_HUD must be a finite rate"),
        ({"HEARTBEAT": 0.5}, "HEARTBEAT must be at least 1 Hz"),
    ],
)
def test_bad_rates_are_refused_by_name(tmp_path, rates, complaint):
    with pytest.raises(ValueError, match=complaint):
        Telemetry([TlogSink(tmp_path / "x.tlog")], rates=rates)


@pytest.mark.parametrize("url", ["tcp:127.0.0.1:5760", "udpout:127.0.0.1", "udpin::14550", "udpout:host:99999"])
def test_bad_live_urls_are_refused(url):
    with pytest.raises(ValueError, match="udpout:HOST:PORT or udpin:HOST:PORT"):
        open_live_sink(url)


def test_bad_speed_is_refused():
    with pytest.raises(ValueError, match="speed"):
        open_live_sink(f"udpout:127.0.0.1:{free_udp_port()}", speed=0.0)


def test_time_going_backwards_is_refused(tmp_path):
    telemetry = Telemetry([TlogSink(tmp_path / "x.tlog")])
    series, _ = synthetic_columns(20)
    telemetry.start(series, list(SHADOW_OFFSETS_DEG))
    telemetry.update(0.05, 10, "glide")
    with pytest.raises(ValueError, match="non-decreasing"):
        telemetry.update(0.01, 2, "glide")
    telemetry.close()


def test_missing_columns_are_named(tmp_path):
    telemetry = Telemetry([TlogSink(tmp_path / "x.tlog")])
    series, _ = synthetic_columns(5)
    del series["est_q"], series["shadow__no_boost__gyro_gain"]
    with pytest.raises(KeyError, match="'est_q', 'shadow__no_boost__gyro_gain'"):
        telemetry.start(series, list(SHADOW_OFFSETS_DEG))
    with pytest.raises(RuntimeError, match="before start"):
        telemetry.update(0.0, 0, "glide")
    telemetry.close()


def test_sys_status_health_follows_the_sensors(tmp_path):
    path = tmp_path / "telemetry.tlog"
    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S)
    series, _ = synthetic_columns(801)  # SYS_STATUS at 0, 1, 2, 3, 4 s
    series["sensor_mag_count"][300:] = 6  # the magnetometer stops delivering after 1.5 s
    series["est_rejected_samples"][700:] = 1  # a rejected sample at 3.5 s
    series["sensor_gps_count"][400:] = series["sensor_gps_count"][400]  # the receiver's last fix at 2 s
    feed(telemetry, series)
    telemetry.close()
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    health, present = [], []
    while (message := log.recv_match(type="SYS_STATUS")) is not None:
        assert message.onboard_control_sensors_present == message.onboard_control_sensors_enabled
        health.append(message.onboard_control_sensors_health)
        present.append(message.onboard_control_sensors_present)
    log.close()
    mag, gyro = mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG, mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    assert [bool(bits & mag) for bits in health] == [True, True, True, False, False]
    assert [bool(bits & gyro) for bits in health] == [True, True, True, True, False]
    gps = mavlink.MAV_SYS_STATUS_SENSOR_GPS  # its first fix comes at 0.5 s (synthetic_step)
    assert [bool(bits & gps) for bits in present] == [False, True, True, True, True]
    assert [bool(bits & gps) for bits in health] == [False, True, True, False, False]


def test_gps_raw_int_reports_no_gps_until_the_receiver_has_a_fix(tmp_path):
    """The receiver's first fix comes at 0.5 s (synthetic_step); a run without a GPS never has one."""
    fix_types = {}
    for name, without_gps in (("with", False), ("without", True)):
        path = tmp_path / f"{name}.tlog"
        telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S)
        series, _ = synthetic_columns(201)  # GPS_RAW_INT at 0, 0.2, .. 1.0 s
        if without_gps:
            series["sensor_gps_count"][:] = 0
            series["sensor_gps_velocity"][:] = 0.0
        feed(telemetry, series)
        telemetry.close()
        log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
        messages = []
        while (message := log.recv_match(type="GPS_RAW_INT")) is not None:
            messages.append(message)
        log.close()
        assert all(m.vel == 65535 and m.cog == 65535 for m in messages if m.fix_type == mavlink.GPS_FIX_TYPE_NO_GPS)
        fix_types[name] = [m.fix_type for m in messages]
    no_gps, fix = mavlink.GPS_FIX_TYPE_NO_GPS, mavlink.GPS_FIX_TYPE_3D_FIX
    assert fix_types == {"with": [no_gps, no_gps, no_gps, fix, fix, fix], "without": [no_gps] * 6}


def test_bad_numbers_never_end_the_stream(tmp_path):
    """A diverged plant or a failed sensor reads NaN or infinity: floats carry them, integers become 0
    (NaN) or their limit (infinity), and the log stays readable to the end."""
    path = tmp_path / "telemetry.tlog"
    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S)
    series, _ = synthetic_columns(401)
    series["sensor_gyro"][200:] = np.nan
    series["truth_latitude"][200:] = np.inf
    series["truth_dcm"][200:] = np.nan
    feed(telemetry, series)
    telemetry.close()
    records = mavlogdump_json(path)
    assert "BAD_DATA" not in [record["meta"]["type"] for record in records]
    late = [r["data"] for r in records if r["meta"]["type"] == "RAW_IMU" and r["data"]["time_usec"] >= EPOCH_UNIX_S * 1e6 + 1.5e6]
    assert late and all(data["xgyro"] == 0 for data in late)
    late_positions = [r["data"] for r in records if r["meta"]["type"] == "GLOBAL_POSITION_INT" and r["data"]["time_boot_ms"] >= 1500]
    assert late_positions and all(data["lat"] == 2**31 - 1 for data in late_positions)
    assert math.isnan([r["data"] for r in records if r["meta"]["type"] == "SIM_STATE"][-1]["q1"])


def test_quaternion_from_dcm_rebuilds_the_rotation_for_any_attitude():
    generator = np.random.default_rng(5)
    axes = generator.normal(size=(200, 3))
    angles = np.concatenate((generator.uniform(-math.pi, math.pi, 196), [0.0, math.pi, -math.pi, 1e-9]))
    for axis, angle in zip(axes, angles):
        dcm = rotation(axis / np.linalg.norm(axis), angle)
        q = quaternion_from_dcm(dcm)
        assert q[0] >= 0.0
        assert math.isclose(sum(c * c for c in q), 1.0, rel_tol=1e-12)
        np.testing.assert_allclose(dcm_from_quaternion(q), dcm, atol=1e-12)


def test_named_value_names_follow_the_ground_station_rules():
    for name, _, _ in NAMED_VALUES:
        assert len(name) <= 10 and name == name.upper() and all(c.isalnum() or c == "_" for c in name), name
    assert LIVE_RATES["ATTITUDE"] == 10.0 and LOG_RATES["ATTITUDE"] == 50.0


def test_flight_and_sensor_messages_carry_the_inputs_in_their_units(tmp_path):
    path = tmp_path / "telemetry.tlog"
    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S)
    fed = run_steps(telemetry, 201)
    telemetry.close()
    log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    last = {}
    while (message := log.recv_match()) is not None:
        last[message.get_type()] = message
    log.close()
    # every message type's last copy went out at t = 1.0 s (all default rates divide 1 s)
    _, truth, sample, estimate, shadows, controls, _ = fed[1000]
    down = lambda vector: [float(v) for v in vector]  # noqa: E731

    position = last["GLOBAL_POSITION_INT"]
    assert position.lat == round(math.degrees(truth.latitude) * 1e7)
    assert position.alt == round(truth.altitude * 1000)
    assert position.relative_alt == round(-truth.position_ned[2] * 1000)
    assert [position.vx, position.vy, position.vz] == [round(v * 100) for v in truth.velocity_ned]
    assert position.hdg == round(math.degrees(estimate.euler[2]) % 360 * 100)

    hud = last["VFR_HUD"]
    assert hud.airspeed == pytest.approx(sample.airspeed) and hud.climb == pytest.approx(-truth.velocity_ned[2])
    assert hud.groundspeed == pytest.approx(math.hypot(*truth.velocity_ned[:2]), rel=1e-6)
    assert hud.heading == int(math.degrees(estimate.euler[2]) % 360)

    gps = last["GPS_RAW_INT"]  # the receiver's fix, not the truth
    assert gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and gps.time_usec == EPOCH_UNIX_S * 1e6 + 1e6
    assert gps.vel == round(math.hypot(*sample.gps_velocity[:2]) * 100)
    assert gps.cog == round(math.degrees(math.atan2(sample.gps_velocity[1], sample.gps_velocity[0])) * 100)
    assert gps.lat == round(math.degrees(sample.gps_position[0]) * 1e7) and gps.lat != position.lat
    assert gps.lon == round(math.degrees(sample.gps_position[1]) * 1e7)
    assert gps.alt == round(sample.gps_position[2] * 1000) and gps.alt != position.alt

    highres = last["HIGHRES_IMU"]
    np.testing.assert_allclose([highres.xgyro, highres.ygyro, highres.zgyro], down(sample.gyro), rtol=1e-6)
    np.testing.assert_allclose([highres.xacc, highres.yacc, highres.zacc], down(sample.accel), rtol=1e-6)
    np.testing.assert_allclose([highres.xmag, highres.ymag, highres.zmag], down(sample.mag / 100.0), rtol=1e-6)
    assert highres.fields_updated & mavlink.HIGHRES_IMU_UPDATED_XMAG  # mag_count ticked since 0.98 s

    scaled = last["SCALED_IMU"]
    assert [scaled.xacc, scaled.yacc, scaled.zacc] == [round(a / 9.80665 * 1000) for a in sample.accel]
    assert [scaled.xgyro, scaled.ygyro, scaled.zgyro] == [min(32767, round(g * 1000)) for g in sample.gyro]
    assert [scaled.xmag, scaled.ymag, scaled.zmag] == [round(m * 10) for m in sample.mag]
    raw = last["RAW_IMU"]
    assert [raw.xgyro, raw.ygyro, raw.zgyro] == [round(math.degrees(g) * 16.4) for g in sample.gyro]
    assert [raw.xacc, raw.yacc, raw.zacc] == [round(a / 9.80665 * 2048) for a in sample.accel]

    ahrs = last["AHRS"]
    np.testing.assert_allclose([ahrs.omegaIx, ahrs.omegaIy, ahrs.omegaIz], down(estimate.gyro_drift), rtol=1e-6)
    assert ahrs.error_rp == pytest.approx(estimate.error_roll_pitch)
    assert ahrs.error_yaw == pytest.approx(estimate.error_yaw)
    assert 0.0 <= ahrs.renorm_val < 1e-12  # the fake estimate's DCM is an exact rotation

    ahrs3 = last["AHRS3"]
    shadow = shadows["no_boost"]
    expected = [*shadow.gyro_gain, shadow.gain_boost]
    np.testing.assert_allclose([ahrs3.v1, ahrs3.v2, ahrs3.v3, ahrs3.v4], expected, rtol=1e-6)

    servos = last["SERVO_OUTPUT_RAW"]
    assert [servos.servo1_raw, servos.servo2_raw, servos.servo4_raw] == [round(1500 + 500 * c) for c in controls]


def test_orthonormality_error_measures_how_far_a_matrix_is_from_a_rotation():
    generator = np.random.default_rng(11)
    matrices = np.array([rotation(axis / np.linalg.norm(axis), angle)
                         for axis, angle in zip(generator.normal(size=(100, 3)), generator.uniform(-math.pi, math.pi, 100))])
    assert orthonormality_error(matrices).shape == (100,)
    assert np.all(orthonormality_error(matrices) < 1e-14)
    np.testing.assert_allclose(orthonormality_error(matrices * 1.001), 1.001**2 - 1.0, rtol=1e-9)


def test_the_same_run_gives_the_same_tlog(tmp_path):
    contents = []
    for attempt in range(2):
        path = tmp_path / f"run{attempt}.tlog"
        telemetry = Telemetry([TlogSink(path)])
        run_steps(telemetry, 250)
        telemetry.close()
        contents.append(path.read_bytes())
    assert len(contents[0]) > 10_000 and contents[0] == contents[1]


def test_the_telemetry_benchmark_feeds_every_column_telemetry_reads():
    """benchmarks/bench_telemetry.py builds its own columns; a column telemetry starts to read must
    reach it too (GPS_RAW_INT's did not, and the benchmark stopped with a KeyError)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_telemetry.py"
    spec = importlib.util.spec_from_file_location("bench_telemetry", path)
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    columns = bench.recorded_columns(10)
    assert not [key for key in required_columns(bench.SHADOWS) if key not in columns]


def test_a_log_process_writes_the_same_tlog(tmp_path):
    """With log_process the tlog is built by a forked process from the same columns (fastrot run
    does so): the file is the same, byte for byte, and the rows it waits for are asked for."""
    series, _ = synthetic_columns(1501)  # a LOG_PROCESS_ROWS hand-over, LOG_PROCESS_LAG_ROWS late, and the rest
    series["phase_names"] = np.array(["glide\tout", "roll\n2"])  # names reach the process whatever they hold
    asked = []
    files = {}
    for log_process in (False, True):
        path = tmp_path / f"{log_process}.tlog"
        telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S, log_process=log_process)
        telemetry.start(series, [str(name) for name in series["shadow_names"]], wait_for_rows=asked.append)
        for row, time_s in enumerate(series["time"].tolist()):
            telemetry.update(time_s, row, str(series["phase_names"][series["phase_index"][row]]))
        telemetry.close()
        files[log_process] = path.read_bytes()
    assert files[True] == files[False] and len(files[True]) > 10_000
    assert asked[-2:] == [1000, 1501]  # the log process's hand-overs (the in-process batches ask too)


def test_a_log_process_reads_tables_made_and_filled_after_it_was_forked(tmp_path):
    """The log process is forked when the Telemetry is made, before the recorder exists (fastrot run
    does so): it maps the recorder's tables when told to start and reads each row as the loop
    writes it afterwards, and the tlog is the one built in process from the finished columns."""
    series, _ = synthetic_columns(2400)
    names = [str(name) for name in series["shadow_names"]]
    expected_path, path = tmp_path / "in_process.tlog", tmp_path / "log_process.tlog"
    expected = Telemetry([TlogSink(expected_path)], epoch_unix_s=EPOCH_UNIX_S)
    feed(expected, series)
    expected.close()

    telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S, log_process=True)
    tables = {key: shared_zeros(np.shape(column), np.asarray(column).dtype) for key, column in series.items()
              if key in ("time", *required_columns(names))}
    telemetry.start(tables, names)
    for row, time_s in enumerate(series["time"].tolist()):
        for key, table in tables.items():  # the loop records row `row`, then tells
            table[row] = series[key][row]
        telemetry.update(time_s, row, str(series["phase_names"][series["phase_index"][row]]))
    telemetry.close()
    assert path.read_bytes() == expected_path.read_bytes() and path.stat().st_size > 10_000


@pytest.mark.parametrize("log_process", [False, True], ids=["in_process", "log_process"])
def test_rows_told_a_segment_at_a_time_give_the_same_tlog(tmp_path, log_process):
    """The co-simulation tells telemetry of its rows a controller tick's segment at a time
    (update_rows; with a log process only each segment's first and last row): the same file as
    told row by row."""
    series, _ = synthetic_columns(1501)
    step_s = 1.0 / IMU_RATE_HZ
    series["time"] = np.arange(1501) * step_s  # row * step, as the loop records its time (update_rows' times)
    files = {}
    for segmented in (False, True):
        path = tmp_path / f"{segmented}.tlog"
        telemetry = Telemetry([TlogSink(path)], epoch_unix_s=EPOCH_UNIX_S, log_process=log_process and segmented)
        telemetry.start(series, [str(name) for name in series["shadow_names"]])
        for first in range(0, 1501, 5 if segmented else 1):  # segments never span a phase change (row 200)
            end = min(first + (5 if segmented else 1), 1501)
            phase = str(series["phase_names"][series["phase_index"][first]])
            if segmented:
                telemetry.update_rows(first, end, step_s, phase)
            else:
                telemetry.update(float(series["time"][first]), first, phase)
        telemetry.close()
        files[segmented] = path.read_bytes()
    assert files[True] == files[False] and len(files[True]) > 10_000


def test_a_failing_log_process_is_reported_and_the_run_goes_on(tmp_path, caplog):
    series, _ = synthetic_columns(1201)
    times = series["time"].tolist()
    series["time"][500] = -1.0  # the log process reads time going backwards there, and stops
    telemetry = Telemetry([TlogSink(tmp_path / "t.tlog")], epoch_unix_s=EPOCH_UNIX_S, log_process=True)
    telemetry.start(series, [str(name) for name in series["shadow_names"]])
    with caplog.at_level(logging.ERROR):
        for row, time_s in enumerate(times):  # the loop's own times are right: it goes on to the end
            telemetry.update(time_s, row, "roll")
        telemetry.close()
    assert "the log process failed" in caplog.text
