"""The run report: plots and summary from a synthetic run folder (docs/run-folder.md)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from matplotlib.image import imread

from fastrot.report import PLOT_FILES, decimate_peaks, roll_pitch_error_deg, write_report

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def rotation_z(angle: np.ndarray) -> np.ndarray:
    cos, sin = np.cos(angle), np.sin(angle)
    zero, one = np.zeros_like(angle), np.ones_like(angle)
    return np.stack(
        (np.stack((cos, -sin, zero), -1), np.stack((sin, cos, zero), -1), np.stack((zero, zero, one), -1)),
        axis=-2,
    )


def rotation_x(angle: float) -> np.ndarray:
    cos, sin = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, cos, -sin], [0.0, sin, cos]])


def rotation_about(axis_angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a stack of rotation vectors (N, 3)."""
    angle = np.linalg.norm(axis_angle, axis=-1)[:, None, None]
    x, y, z = (axis_angle / np.maximum(angle[:, :, 0], 1e-300)).T
    zero = np.zeros_like(x)
    skew = np.stack((np.stack((zero, -z, y), -1), np.stack((z, zero, -x), -1), np.stack((-y, x, zero), -1)), -2)
    return np.eye(3) + np.sin(angle) * skew + (1.0 - np.cos(angle)) * skew @ skew


def synthetic_run(run_dir, rows: int = 3000, with_metrics: bool = True) -> None:
    """A board spinning about the vertical at 78 RPM, one shadow.

    The estimate's tilt error spirals out to 1.5 deg (the seed's Figure 5 shape), the shadow's sits at 10 deg.
    """
    time = np.linspace(0.0, 30.0, rows)
    spinning = (time > 5.0) & (time < 25.0)
    rate = np.where(spinning, 78.0 * 2.0 * np.pi / 60.0, 0.0)
    heading = np.cumsum(rate) * (time[1] - time[0])
    truth_dcm = rotation_z(heading)
    tilt = np.radians(1.5) * (1.0 - np.exp(-time / 5.0))
    est_dcm = truth_dcm @ rotation_about(np.stack((tilt * np.cos(time), tilt * np.sin(time), 0.0 * time), -1))
    shadow_dcm = truth_dcm @ rotation_x(np.radians(10.0))
    gains = np.ones((rows, 3))
    gains[:, 2] = 1.0 - 0.05 * np.clip((time - 5.0) / 20.0, 0.0, 1.0)
    drift = np.zeros((rows, 3))
    drift[:, 0] = 0.01 * np.sin(0.2 * time)
    phase_index = np.select([time < 5.0, time < 25.0], [0, 1], 2)
    np.savez(
        run_dir / "timeseries.npz",
        time=time,
        phase_index=phase_index,
        phase_names=np.array(["still", "spin", "stop"]),
        truth_dcm=truth_dcm,
        truth_body_rate=np.stack((np.zeros(rows), np.zeros(rows), rate), -1),
        est_dcm=est_dcm,
        est_gyro_gain=gains,
        est_gyro_drift=drift,
        shadow_names=np.array(["dcm_2010"]),
        shadow__dcm_2010__dcm=shadow_dcm,
        shadow__dcm_2010__gyro_drift=2.0 * drift,
    )
    if with_metrics:
        metrics = {
            "status": "completed",
            "sim_time_s": 30.0,
            "wall_time_s": 0.2,
            "realtime_factor": 150.0,
            "max_body_rate_dps": 468.0,
            "attitude_error_deg": {
                "max": 1.5,
                "rms": 1.4,
                "rotation_settled": {"max": 1.5, "rms": 1.45},
                "by_phase": {"spin": {"max": 1.5, "rms": 1.5}},
            },
            "tilt_error_deg": {"max": 1.25, "rms": 1.2, "by_phase": {"spin": {"max": 1.25, "rms": 1.25}}},
            "dizziness_deg": 1.5,
            "gyro_gain": {"truth": [1.0, 1.0, 1 / 1.05], "final": [1.0, 1.0, 0.95], "error_pct": [0, 0, -0.25]},
            "stabilization": {
                "estimate": {"recovered": True, "time_to_level_s": 2.1, "altitude_loss_m": 33.0},
                "truth": {"recovered": True, "time_to_level_s": 2.0, "altitude_loss_m": 30.0},
                "altitude_loss_ratio": 1.1,
            },
            "shadows": {"dcm_2010": {"attitude_error_deg": {"max": 10.0, "rms": 10.0}, "dizziness_deg": 10.0}},
            "thresholds": [
                {"metric": "attitude_error_deg.max", "max": 3.0, "value": 1.5, "passed": True, "note": ""},
                {"metric": "dizziness_deg", "max": 1.0, "value": 1.5, "passed": False, "note": ""},
            ],
            "passed": False,
        }
        (run_dir / "metrics.json").write_text(json.dumps(metrics))


def test_every_plot_is_a_non_trivial_png_and_the_summary_judges_each_threshold(tmp_path):
    synthetic_run(tmp_path)
    written = write_report(tmp_path)

    for name, file_name in PLOT_FILES.items():
        path = tmp_path / file_name
        assert written[name] == path
        assert path.read_bytes()[:8] == PNG_SIGNATURE
        image = imread(path)
        height, width = image.shape[:2]
        assert width >= 600 and height >= 300
        # axes, grid and text are grey; only drawn data is coloured (an empty plot has none)
        saturation = image[..., :3].max(axis=-1) - image[..., :3].min(axis=-1)
        assert (saturation > 0.25).mean() > 0.001

    summary = (tmp_path / "summary.md").read_text()
    assert "Status: **completed** — verdict: **FAIL**" in summary
    assert "| attitude_error_deg.max | ≤ 3 | 1.5 | PASS |" in summary
    assert "| dizziness_deg | ≤ 1 | 1.5 | FAIL |" in summary
    assert "| truth | yes | 2 | 30 |" in summary
    assert "| dcm_2010 | 10 | 10 | 10 |" in summary
    assert "| spin | 1.5 | 1.5 | 1.25 | 1.25 |" in summary
    assert "| *rotation_settled* | 1.5 | 1.45 | – | – |" in summary
    for file_name in PLOT_FILES.values():
        assert f"({file_name})" in summary


def test_a_run_without_metrics_still_gets_plots_and_says_its_status_is_unknown(tmp_path):
    synthetic_run(tmp_path, with_metrics=False)
    write_report(tmp_path)
    assert all((tmp_path / file_name).is_file() for file_name in PLOT_FILES.values())
    assert "unknown" in (tmp_path / "summary.md").read_text()


def test_missing_timeseries_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="timeseries.npz"):
        write_report(tmp_path)


def test_timeseries_lacking_a_required_key_names_it(tmp_path):
    np.savez(tmp_path / "timeseries.npz", time=np.arange(10.0), phase_index=np.zeros(10, int))
    with pytest.raises(ValueError, match="truth_dcm"):
        write_report(tmp_path)


def test_a_run_that_ended_at_once_gets_a_summary_and_no_plots(tmp_path):
    synthetic_run(tmp_path, rows=2)
    metrics = {"status": "ground_impact", "status_reason": "plant stopped at t = 0.005 s: ground_impact"}
    written = write_report(tmp_path, metrics)
    assert list(written) == ["summary"]
    summary = (tmp_path / "summary.md").read_text()
    assert "ground_impact" in summary and "too few to plot" in summary
    assert not any((tmp_path / file_name).exists() for file_name in PLOT_FILES.values())


def test_peak_decimation_keeps_a_one_sample_spike():
    values = np.zeros(100_001)
    values[54_321] = 42.0
    decimated = decimate_peaks(values, 25)
    assert len(decimated) == 4001
    assert decimated.max() == 42.0


def test_roll_pitch_error_of_a_level_board_is_its_roll_and_pitch_error():
    # estimate rolled by 2 deg relative to a level truth: X = 2 deg roll error, Y = 0 pitch error
    truth = np.eye(3)[None]
    estimate = rotation_x(np.radians(2.0))[None]
    np.testing.assert_allclose(roll_pitch_error_deg(estimate, truth), [[2.0, 0.0]], atol=1e-9)


def test_plots_drawn_in_a_forked_process_that_fails_are_drawn_again_here(tmp_path, monkeypatch):
    """A second core draws half the plots (report.FORKED_PLOTS) in a forked process. If it fails,
    the caller draws them itself: the error is raised where it can be seen, with its name."""
    from fastrot import report

    synthetic_run(tmp_path)
    calls = []
    original = report.plot_gyro_gains

    def failing(series, truth, path):
        calls.append(path.name)  # counted in this process only: the forked one's calls are lost
        raise RuntimeError("gyro gains plot broke")

    monkeypatch.setattr(report, "plot_gyro_gains", failing)
    with pytest.raises(RuntimeError, match="gyro gains plot broke"):
        write_report(tmp_path)
    assert calls == ["gyro_gains.png"]  # drawn (and failed) here once more
    monkeypatch.setattr(report, "plot_gyro_gains", original)
    written = write_report(tmp_path)
    assert all(path.read_bytes().startswith(PNG_SIGNATURE) for name, path in written.items() if name != "summary")
