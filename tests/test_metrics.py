"""The measures behind metrics.json, checked on series whose answers are known in closed form."""

import numpy as np
import pytest

from fastrot.metrics import (
    attitude_error_deg,
    check_thresholds,
    dizziness_deg,
    euler_error_deg,
    gyro_gain_metrics,
)
from fastrot.scenario import Threshold


def rotation_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def rotation_about(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.mark.parametrize("angle_deg", [1e-6, 0.01, 1.0, 45.0, 179.0])
def test_attitude_error_is_the_relative_rotation_angle(angle_deg):
    truth = rotation_about([0.3, -0.5, 0.8], 1.1)
    estimate = truth @ rotation_about([1, 2, 3], np.radians(angle_deg))
    assert attitude_error_deg(estimate, truth) == pytest.approx(angle_deg, rel=1e-9, abs=1e-12)


def test_attitude_error_vectorises_and_heading_difference_wraps():
    truth = np.stack([rotation_z(np.radians(179.0))] * 4)
    estimate = np.stack([rotation_z(np.radians(-179.0))] * 4)
    assert np.allclose(attitude_error_deg(estimate, truth), 2.0)
    assert np.allclose(euler_error_deg(estimate, truth)[:, 2], 2.0)


def series_with_phases(time, names, starts):
    return {"time": time, "phase_names": np.array(names), "phase_start_s": np.array(starts)}


def test_dizziness_is_worst_error_in_ten_seconds_after_fast_phase():
    time = np.arange(0, 40, 0.1)
    error = np.zeros_like(time)
    error[(time > 21) & (time < 22)] = 5.0  # inside the window after the roll ends at 20 s
    error[time > 31] = 50.0  # outside it
    series = series_with_phases(time, ["roll", "glide"], [0.0, 20.0])
    assert dizziness_deg(error, series, {"roll"}) == 5.0
    assert dizziness_deg(error, series, set()) is None


def test_gyro_gain_times_to_stay_within_bounds():
    time = np.arange(0, 100, 1.0)
    scale = np.array([0.05, 0.0, -0.03])
    truth = 1 / (1 + scale)
    # error decays from 2 % by 10 %/s (relative): below 0.5 % after 14 s, below 0.1 % after 29 s
    error = 0.02 * 0.9**time
    gains = truth * (1 + error[:, None] * np.array([1.0, 0.5, -2.0]))  # axis 0 as above; the others differ
    # still in the early phase, a spin at 200 deg/s about an axis turned 40 deg from body z towards x
    axis = np.array([np.sin(np.radians(40.0)), 0.0, np.cos(np.radians(40.0))])
    rate = np.where((time >= 50)[:, None], np.radians(200.0) * axis, 0.0)
    series = {"time": time, "phase_index": (time >= 50).astype(int), "phase_names": np.array(["early", "late"]),
              "truth_body_rate": rate}
    result = gyro_gain_metrics(gains, scale, series, since=0.0)
    assert result["truth"] == pytest.approx(list(truth))
    assert result["time_to_0_5pct_s"][0] == 14.0
    assert result["time_to_0_1pct_s"][0] == 29.0
    assert result["error_pct"][0] == pytest.approx(100 * error[-1], rel=1e-6)
    assert result["by_phase"]["early"]["error_pct"][0] == pytest.approx(100 * error[49], rel=1e-6)
    assert result["by_phase"]["late"]["abs_error_pct"] == result["abs_error_pct"]
    # the combination the spin measures: the errors weighted by n o n
    late = result["by_phase"]["late"]
    assert late["excited_weights"] == pytest.approx(list(axis**2))
    assert late["excited_error_pct"] == pytest.approx(float(axis**2 @ np.array(result["error_pct"])))
    assert late["abs_excited_error_pct"] == abs(late["excited_error_pct"])
    assert "excited_weights" not in result["by_phase"]["early"]  # no rotation above 50 deg/s


def test_thresholds_pass_fail_and_missing():
    metrics = {"a": {"b": 2.0}, "ok": True, "none": None, "list": [1.0, 5.0]}
    verdicts, passed = check_thresholds(
        metrics,
        [
            Threshold("a.b", "max", 3.0),
            Threshold("list.1", "min", 4.0),
            Threshold("ok", "equals", True),
            Threshold("a.b", "max_metric", "list.1"),
        ],
    )
    assert passed and all(v["passed"] for v in verdicts)
    verdicts, passed = check_thresholds(metrics, [Threshold("a.b", "max", 1.0)])
    assert not passed
    verdicts, passed = check_thresholds(metrics, [Threshold("list.1", "max_metric", "a.b")])
    assert not passed and verdicts[0]["note"] == "a.b = 2.0"
    verdicts, passed = check_thresholds(metrics, [Threshold("a.b", "max_metric", "a.nothing")])
    assert not passed
    verdicts, passed = check_thresholds(metrics, [Threshold("list.1", "max_metric", "a.b", margin=3.0)])
    assert passed and verdicts[0]["note"] == "a.b = 2.0 + 3"
    verdicts, passed = check_thresholds(metrics, [Threshold("a.c", "max", 1.0), Threshold("none", "max", 1.0)])
    assert not passed and [v["note"] for v in verdicts] == ["metric not found", "metric not measured in this run"]


def test_tilt_error_ignores_heading_and_sees_roll():
    from fastrot.metrics import tilt_error_deg

    truth = rotation_about([0.2, 0.1, 1.0], 0.7)
    assert tilt_error_deg(rotation_z(0.5) @ truth, truth) == pytest.approx(0.0, abs=1e-9)
    level = rotation_z(0.7)  # body x horizontal: a roll about it tilts "down" by the roll angle
    rolled = level @ rotation_about([1, 0, 0], np.radians(2.0))
    assert tilt_error_deg(rolled, level) == pytest.approx(2.0, rel=1e-9)


def test_stabilization_takes_the_worst_of_several_recoveries():
    from fastrot.metrics import stabilization_metrics

    time = np.arange(0.0, 30.0, 0.5)
    altitude = 1000.0 - 2.0 * time  # sinking 2 m/s throughout
    series = {"time": time, "truth_altitude": altitude}
    result = stabilization_metrics(series, [(5.0, 7.0, 10.0), (20.0, 24.0, 29.5)])
    assert result["recovered"] is True
    assert result["time_to_level_s"] == 4.0
    # each recovery's loss runs from its command to its end: 5..10 s and 20..29.5 s
    assert [r["altitude_loss_m"] for r in result["recoveries"]] == [10.0, 19.0]
    assert result["altitude_loss_m"] == 19.0
    failed = stabilization_metrics(series, [(5.0, 7.0, 10.0), (20.0, None, 29.5)])
    assert failed["recovered"] is False and failed["time_to_level_s"] is None
    assert stabilization_metrics(series, [])["recovered"] is None
