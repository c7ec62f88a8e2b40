"""The run report: PNG plots in the style of the seed's figures and a short `summary.md`.

`write_report(run_dir)` reads a run folder (docs/run-folder.md): `timeseries.npz` and, if present,
`metrics.json`. It draws with Matplotlib's object API on the Agg canvas (no pyplot, so no global
backend switch and no GUI), and decimates long runs before drawing: a run can hold 100k rows and a
plot gains nothing from more points than it has pixels. Attitude errors come from
`fastrot.metrics`, the one place that defines them (docs/conventions.md).
"""

from __future__ import annotations

import json
import math
import os
import traceback
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from fastrot.metrics import after_first_estimate, attitude_error_deg

#: points per plotted line; ~2x the pixel width of a plot, so decimation is invisible
MAX_PLOT_POINTS = 4000
#: fewer estimator steps than this make no plot worth drawing
MIN_PLOT_ROWS = 2

AXIS_NAMES = ("x (roll)", "y (pitch)", "z (yaw)")
AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")

REQUIRED_KEYS = (
    "time",
    "phase_index",
    "phase_names",
    "truth_dcm",
    "truth_body_rate",
    "est_dcm",
    "est_gyro_gain",
    "est_gyro_drift",
)

PLOT_FILES = {
    "attitude_error": "attitude_error.png",
    "dcm_bottom_row": "dcm_bottom_row.png",
    "roll_pitch_trajectory": "roll_pitch_trajectory.png",
    "gyro_gains": "gyro_gains.png",
    "integrators": "integrators.png",
    "body_rates": "body_rates.png",
}


def write_report(run_dir: str | Path, metrics: dict | None = None) -> dict[str, Path]:
    """Write the PNG plots and `summary.md` into `run_dir`; return {plot or "summary": path}.

    `metrics` defaults to the folder's `metrics.json` (a run without one still gets its plots).
    """
    run_dir = Path(run_dir)
    series = load_timeseries(run_dir)
    if metrics is None:
        metrics = load_metrics(run_dir)
    rows = len(series["time"])
    if rows < MIN_PLOT_ROWS:
        # a run that ended at its first steps still gets its summary, which says why it ended
        note = f"The run recorded {rows} estimator step(s): too few to plot."
        written = {}
    else:
        note = None
        truth_gains = truth_gyro_gains(metrics)
        written = draw_plots({
            "attitude_error": lambda path: plot_attitude_error(series, path),
            "dcm_bottom_row": lambda path: plot_dcm_bottom_row(series, path),
            "roll_pitch_trajectory": lambda path: plot_roll_pitch_trajectory(series, path),
            "gyro_gains": lambda path: plot_gyro_gains(series, truth_gains, path),
            "integrators": lambda path: plot_integrators(series, path),
            "body_rates": lambda path: plot_body_rates(series, path),
        }, run_dir)
    summary_path = run_dir / "summary.md"
    summary_path.write_text(summary_markdown(metrics, written, note))
    written["summary"] = summary_path
    return written


#: the plots a forked process draws where there is a second core: about half of the time (the
#: flagship's, measured: these four 0.80 s, the other two 0.69 s; all six one after another 1.5 s)
FORKED_PLOTS = ("dcm_bottom_row", "roll_pitch_trajectory", "gyro_gains", "body_rates")


def draw_plots(plotters: dict, run_dir: Path) -> dict[str, Path]:
    """Draw each plot (name -> function of its PNG path) into run_dir; the plots are independent,
    so where the machine has a second core a forked process draws FORKED_PLOTS meanwhile. Should it
    fail, they are drawn here again, where the error is raised and named."""
    paths = {name: run_dir / PLOT_FILES[name] for name in plotters}
    forked = [name for name in plotters if name in FORKED_PLOTS] if hasattr(os, "fork") and (os.cpu_count() or 1) > 1 else []
    child = os.fork() if forked else -1
    if child == 0:
        status = 0
        try:
            for name in forked:
                plotters[name](paths[name])
        except BaseException:
            traceback.print_exc()
            status = 1
        finally:
            os._exit(status)
    for name in plotters:
        if name not in forked:
            plotters[name](paths[name])
    if forked and os.waitpid(child, 0)[1] != 0:
        for name in forked:
            plotters[name](paths[name])
    return paths


# ----------------------------------------------------------------------------------------------
# Reading the run folder


def load_timeseries(run_dir: Path) -> dict[str, np.ndarray]:
    """The run's time series as a dict of arrays, checked for the keys the plots need."""
    path = run_dir / "timeseries.npz"
    if not path.is_file():
        raise FileNotFoundError(f"no time series to report on: {path} does not exist")
    with np.load(path, allow_pickle=False) as archive:
        series = {key: archive[key] for key in archive.files}
    missing = [key for key in REQUIRED_KEYS if key not in series]
    if missing:
        raise ValueError(f"{path} lacks the key(s) {', '.join(missing)} (see docs/run-folder.md)")
    # row 0 holds the estimators' outputs before their first step (fastrot.metrics measures the same rows)
    return after_first_estimate(series) if len(series["time"]) else series


def load_metrics(run_dir: Path) -> dict:
    """`metrics.json` of the run, or an empty dict when the run has none."""
    path = run_dir / "metrics.json"
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not valid JSON: {error}") from error


def shadow_names(series: dict[str, np.ndarray]) -> list[str]:
    """Names of the shadow estimators whose DCM the run recorded."""
    names = [str(name) for name in series.get("shadow_names", ())]
    return [name for name in names if f"shadow__{name}__dcm" in series]


def truth_gyro_gains(metrics: dict) -> list[float] | None:
    """The calibrated gains 1/(1+s) per axis, metrics["gyro_gain"]["truth"], or None if absent."""
    truth = (metrics.get("gyro_gain") or {}).get("truth")
    if isinstance(truth, (list, tuple)) and len(truth) == 3:
        return [float(value) for value in truth]
    return None


# ----------------------------------------------------------------------------------------------
# Decimation and phase marks


def decimation_stride(rows: int) -> int:
    return max(1, math.ceil(rows / MAX_PLOT_POINTS))


def decimate(values: np.ndarray, stride: int) -> np.ndarray:
    """Every `stride`-th row."""
    return values[::stride]


def decimate_peaks(values: np.ndarray, stride: int) -> np.ndarray:
    """The maximum of each block of `stride` rows: an error plot must not hide its spikes."""
    usable = (len(values) // stride) * stride
    blocks = values[:usable].reshape(-1, stride, *values.shape[1:]).max(axis=1)
    if usable < len(values):
        blocks = np.concatenate((blocks, values[usable:].max(axis=0, keepdims=True)))
    return blocks


def phase_spans(series: dict[str, np.ndarray]) -> list[tuple[str, float, float]]:
    """(name, start time, end time) of each contiguous stretch of one phase."""
    time = series["time"]
    index = series["phase_index"].astype(int)
    names = [str(name) for name in series["phase_names"]]
    changes = np.flatnonzero(np.diff(index)) + 1
    starts = np.concatenate(([0], changes))
    ends = np.concatenate((changes, [len(index)]))
    spans = []
    for start, end in zip(starts, ends):
        phase = index[start]
        name = names[phase] if 0 <= phase < len(names) else f"phase {phase}"
        spans.append((name, float(time[start]), float(time[end - 1])))
    return spans


def mark_phases(axes, spans: list[tuple[str, float, float]], label: bool) -> None:
    """Dashed lines at the phase boundaries; the phase names along the top of the first axes."""
    for number, (name, start, _end) in enumerate(spans):
        if number > 0:
            axes.axvline(start, color="0.4", linestyle="--", linewidth=0.8)
        if label:
            axes.annotate(
                name,
                xy=(start, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -3),
                textcoords="offset points",
                va="top",
                fontsize=8,
                color="0.3",
            )


# Margins of the stacked time plots, in inches: fixed, because matplotlib's constrained layout
# measured every tick label of every axes and took half of the report's time (0.77 of 1.5 s
# for the flagship's ten-row integrator figure, 0.34 s without).
LEFT_IN, RIGHT_IN, TOP_IN, BOTTOM_IN, GAP_IN = 0.85, 0.2, 0.45, 0.55, 0.45


def new_figure(rows: int, height_per_row: float = 2.4) -> tuple[Figure, list]:
    width, height = 10.0, 0.8 + height_per_row * rows
    figure = Figure(figsize=(width, height), dpi=100)
    FigureCanvasAgg(figure)
    axes = figure.subplots(rows, 1, sharex=True, squeeze=False)[:, 0]
    panel = (height - TOP_IN - BOTTOM_IN - GAP_IN * (rows - 1)) / rows
    figure.subplots_adjust(left=LEFT_IN / width, right=1.0 - RIGHT_IN / width, top=1.0 - TOP_IN / height,
                           bottom=BOTTOM_IN / height, hspace=GAP_IN / panel)
    return figure, list(axes)


def finish_time_axes(figure: Figure, axes: list, series: dict, path: Path) -> Path:
    spans = phase_spans(series)
    for number, axis in enumerate(axes):
        mark_phases(axis, spans, label=number == 0)
        axis.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    figure.savefig(path)
    return path


# ----------------------------------------------------------------------------------------------
# The plots


def plot_attitude_error(series: dict, path: Path) -> Path:
    """Attitude error (angle of R_est^T R_true) of the estimate and of each shadow vs time."""
    stride = decimation_stride(len(series["time"]))
    time = decimate(series["time"], stride)
    figure, (axis,) = new_figure(1, height_per_row=4.0)
    estimators = [("estimate (all extensions)", series["est_dcm"])]
    estimators += [(name, series[f"shadow__{name}__dcm"]) for name in shadow_names(series)]
    for number, (label, dcm) in enumerate(estimators):
        error = decimate_peaks(attitude_error_deg(dcm, series["truth_dcm"]), stride)
        if number == 0:  # the estimate under test: black, on top of its shadows
            axis.plot(time, error, label=label, color="k", linewidth=1.6, zorder=5)
        else:
            axis.plot(time, error, label=label, linewidth=0.9)
    axis.set_ylabel("attitude error (deg)")
    axis.set_title("Attitude error: angle of R_est^T R_true")
    axis.legend(loc="upper right", fontsize=8)
    return finish_time_axes(figure, [axis], series, path)


def plot_dcm_bottom_row(series: dict, path: Path) -> Path:
    """rmat[6..8], the earth's down axis in body axes, estimate (solid) vs truth (dashed)."""
    stride = decimation_stride(len(series["time"]))
    time = decimate(series["time"], stride)
    estimate = decimate(series["est_dcm"][:, 2, :], stride)
    truth = decimate(series["truth_dcm"][:, 2, :], stride)
    figure, axes = new_figure(3)
    for column, axis in enumerate(axes):
        axis.plot(time, estimate[:, column], color=AXIS_COLOURS[column], label="estimate")
        axis.plot(time, truth[:, column], color="k", linestyle="--", linewidth=0.9, label="truth")
        axis.set_ylabel(f"rmat[{6 + column}] = R[3,{column + 1}]")
        axis.set_ylim(-1.1, 1.1)
    axes[0].set_title("Bottom row of the direction cosine matrix (earth down in body axes)")
    axes[0].legend(loc="lower right", fontsize=8)
    return finish_time_axes(figure, axes, series, path)


def roll_pitch_error_deg(dcm_est: np.ndarray, dcm_true: np.ndarray) -> np.ndarray:
    """Roll and pitch components (deg) of the tilt error, in body axes.

    d_est x d_true of the two "down" vectors (bottom rows) is the small rotation that carries the
    estimated down onto the true one; for a level board its x and y are the estimate's roll and
    pitch error (the seed's X and Y of Figures 5 and 6). Its length is the sine of the tilt error.
    """
    cross = np.cross(dcm_est[:, 2, :], dcm_true[:, 2, :])
    return np.degrees(np.arcsin(np.clip(cross[:, :2], -1.0, 1.0)))


def plot_roll_pitch_trajectory(series: dict, path: Path) -> Path:
    """The roll-pitch error trajectory in the X-Y plane (the seed's Figures 5 and 6), per phase."""
    stride = decimation_stride(len(series["time"]))
    tilt = decimate(roll_pitch_error_deg(series["est_dcm"], series["truth_dcm"]), stride)
    phase = decimate(series["phase_index"].astype(int), stride)
    names = [str(name) for name in series["phase_names"]]
    figure = Figure(figsize=(7, 7), dpi=100, layout="constrained")
    FigureCanvasAgg(figure)
    axis = figure.subplots()
    for number in np.unique(phase):
        # a phase can occur in several stretches; NaN breaks the line between them
        inside = phase == number
        x = np.where(inside, tilt[:, 0], np.nan)
        y = np.where(inside, tilt[:, 1], np.nan)
        label = names[number] if 0 <= number < len(names) else f"phase {number}"
        axis.plot(x, y, linewidth=0.8, label=label)
    axis.plot(*tilt[0], "ko", label="start")
    axis.plot(*tilt[-1], "k*", markersize=10, label="end")
    axis.set_xlabel("roll error X (deg)")
    axis.set_ylabel("pitch error Y (deg)")
    axis.set_title("Roll-pitch trajectory of the estimate's tilt error")
    axis.set_aspect("equal", adjustable="datalim")
    axis.grid(True, alpha=0.3)
    axis.legend(loc="upper right", fontsize=8)
    figure.savefig(path)
    return path


def plot_gyro_gains(series: dict, truth: list[float] | None, path: Path) -> Path:
    """The estimator's gyroGain per axis vs time; the truth 1/(1+s) dashed when known. Runs that
    recorded gyroCorrection get a fourth panel with its cross-axis terms (%) and, when estimated,
    accelOffset (m/s^2, right-hand scale)."""
    stride = decimation_stride(len(series["time"]))
    time = decimate(series["time"], stride)
    gains = decimate(series["est_gyro_gain"], stride)
    cross = "est_gyro_correction" in series
    figure, axes = new_figure(4 if cross else 3)
    if cross:
        plot_cross_axis_terms(axes[3], time, series, stride)
    for column, axis in enumerate(axes[:3]):
        axis.plot(time, gains[:, column], color=AXIS_COLOURS[column], label="estimate")
        if truth is not None:
            axis.axhline(truth[column], color="k", linestyle="--", linewidth=0.9, label="truth 1/(1+s)")
        axis.set_ylabel(f"gyroGain {AXIS_NAMES[column]}")
        axis.ticklabel_format(axis="y", useOffset=False)
    axes[0].set_title("Gyro gains")
    axes[0].legend(loc="lower right", fontsize=8)
    return finish_time_axes(figure, axes, series, path)


def cross_axis_source(series: dict) -> tuple[str, str]:
    """(column prefix, label) of the estimator whose cross-axis terms to plot: the estimate's, or, when
    it calibrates none (the switch is off by default), the first shadow that does."""
    def calibrated(prefix):
        correction = series.get(f"{prefix}gyro_correction")
        return correction is not None and np.any(correction.reshape(len(correction), 9)[:, [1, 2, 3, 5, 6, 7]] != 0.0)
    if not calibrated("est_"):
        for name in shadow_names(series):
            if calibrated(f"shadow__{name}__"):
                return f"shadow__{name}__", f"shadow {name}"
    return "est_", "estimate"


def plot_cross_axis_terms(axis, time: np.ndarray, series: dict, stride: int) -> None:
    """gyroCorrection's off-diagonal terms in % and, if it moved, accelOffset on a second scale."""
    prefix, label = cross_axis_source(series)
    correction = decimate(series[f"{prefix}gyro_correction"], stride).reshape(len(time), 3, 3)
    for row in range(3):
        for column in range(3):
            if row != column:
                axis.plot(time, 100.0 * correction[:, row, column], linewidth=0.9,
                          label="xyz"[row] + "xyz"[column])
    axis.set_ylabel("cross-axis, %")
    axis.legend(loc="lower right", fontsize=7, ncol=6, title=label, title_fontsize=7)
    offset = series.get(f"{prefix}accel_offset")
    if offset is not None and np.any(offset != 0.0):
        twin = axis.twinx()
        offset = decimate(offset, stride)
        for column in range(3):
            twin.plot(time, offset[:, column], color=AXIS_COLOURS[column], linestyle=":", linewidth=1.0)
        twin.set_ylabel("accelOffset, m/s² (dotted)")


def plot_integrators(series: dict, path: Path) -> Path:
    """The integral feedback ωI (deg/s) of the estimate and of each shadow (the seed's Figure 4)."""
    stride = decimation_stride(len(series["time"]))
    time = decimate(series["time"], stride)
    estimators = [("estimate (all extensions)", series["est_gyro_drift"])]
    estimators += [
        (name, series[f"shadow__{name}__gyro_drift"])
        for name in shadow_names(series)
        if f"shadow__{name}__gyro_drift" in series
    ]
    figure, axes = new_figure(len(estimators), height_per_row=2.0)
    for axis, (label, drift) in zip(axes, estimators):
        drift = np.degrees(decimate(drift, stride))
        for column in range(3):
            axis.plot(time, drift[:, column], color=AXIS_COLOURS[column], label=AXIS_NAMES[column])
        axis.set_ylabel("ωI (deg/s)")
        axis.set_title(label, fontsize=9, loc="left")
    axes[0].legend(loc="lower right", fontsize=8, ncols=3)
    return finish_time_axes(figure, axes, series, path)


def plot_body_rates(series: dict, path: Path) -> Path:
    """True body rates p, q, r and the total rate |ω| (deg/s)."""
    stride = decimation_stride(len(series["time"]))
    time = decimate(series["time"], stride)
    rates = np.degrees(decimate(series["truth_body_rate"], stride))
    figure, (axis,) = new_figure(1, height_per_row=4.0)
    for column in range(3):
        axis.plot(time, rates[:, column], color=AXIS_COLOURS[column], linewidth=0.9,
                  label=f"{'pqr'[column]} {AXIS_NAMES[column]}")
    axis.plot(time, np.linalg.norm(rates, axis=1), color="k", linewidth=1.2, label="|ω|")
    axis.set_ylabel("true body rate (deg/s)")
    axis.set_title("Body rates")
    axis.legend(loc="upper right", fontsize=8)
    return finish_time_axes(figure, [axis], series, path)


# ----------------------------------------------------------------------------------------------
# summary.md


def summary_markdown(metrics: dict, plots: dict[str, Path], note: str | None = None) -> str:
    """A short human summary: status, key numbers, pass/fail per threshold, links to the plots."""
    lines = ["# fastrot run summary", ""]
    if not metrics:
        lines += ["Status: **unknown** (this run folder has no metrics.json)", ""]
    else:
        lines += summary_headline(metrics)
        lines += summary_attitude(metrics)
        lines += summary_gyro_gains(metrics.get("gyro_gain"))
        lines += summary_stabilization(metrics.get("stabilization"))
        lines += summary_shadows(metrics.get("shadows"))
        lines += summary_thresholds(metrics)
    lines += ["## Plots", ""]
    lines += [note] if note else [f"![{name}]({path.name})" for name, path in plots.items()]
    return "\n".join(lines) + "\n"


def format_number(value, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, (int, float)):
        return f"{value:.{digits}g}" if math.isfinite(value) else str(value)
    return str(value)


def table(header: list[str], rows: list[list], digits: int = 3) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(format_number(cell, digits) for cell in row) + " |" for row in rows]
    return lines + [""]


def summary_headline(metrics: dict) -> list[str]:
    passed = metrics.get("passed")
    verdict = "PASS" if passed is True else "FAIL" if passed is False else "not judged"
    rows = [
        ["simulated time (s)", metrics.get("sim_time_s")],
        ["wall time (s)", metrics.get("wall_time_s")],
        ["real-time factor", metrics.get("realtime_factor")],
        ["max body rate (deg/s)", metrics.get("max_body_rate_dps")],
        ["dizziness (deg)", metrics.get("dizziness_deg")],
        ["dizziness, tilt only (deg)", metrics.get("dizziness_tilt_deg")],
    ]
    headline = [f"Status: **{metrics.get('status', 'unknown')}** — verdict: **{verdict}**", ""]
    if metrics.get("status_reason"):
        headline += [f"Ended: {metrics['status_reason']}", ""]
    return headline + table(
        ["quantity", "value"], rows
    )


def summary_attitude(metrics: dict) -> list[str]:
    """Attitude error and its tilt (roll-pitch) part, over the run and per phase."""
    error = metrics.get("attitude_error_deg")
    if not isinstance(error, dict):
        return []
    tilt = metrics.get("tilt_error_deg") or {}

    def row(label: str, numbers: dict, tilt_numbers: dict) -> list:
        return [label, numbers.get("max"), numbers.get("rms"), tilt_numbers.get("max"), tilt_numbers.get("rms")]

    rows = [row("whole run", error, tilt)]
    # windows fastrot.metrics measures besides the phases (e.g. rotation_transient, rotation_settled)
    rows += [
        [f"*{window}*"] + row(window, numbers, tilt.get(window) or {})[1:]
        for window, numbers in error.items()
        if isinstance(numbers, dict) and window != "by_phase"
    ]
    tilt_by_phase = tilt.get("by_phase") or {}
    for phase, numbers in (error.get("by_phase") or {}).items():
        rows.append(row(phase, numbers, tilt_by_phase.get(phase) or {}))
    return ["## Attitude error (deg)", ""] + table(["phase", "max", "rms", "tilt max", "tilt rms"], rows)


def summary_gyro_gains(gyro_gain) -> list[str]:
    if not isinstance(gyro_gain, dict):
        return []
    fields = ["truth", "final", "error_pct", "time_to_0_5pct_s", "time_to_0_1pct_s"]
    # each field is a list over the axes x, y, z (fastrot.metrics.gyro_gain_metrics)
    columns = [gyro_gain.get(field) or [None] * 3 for field in fields]
    rows = [[axis] + [column[number] for column in columns] for number, axis in enumerate("xyz")]
    # gains differ from truth in the fourth digit when calibration is at 0.1 %: show six
    return ["## Gyro gains", ""] + table(["axis"] + fields, rows, digits=6)


def summary_stabilization(stabilization) -> list[str]:
    """The recovery flown on the estimate and (when the scenario asked for it) on the truth."""
    if not isinstance(stabilization, dict):
        return []
    fields = ["recovered", "time_to_level_s", "altitude_loss_m"]
    rows = [
        [flown_on] + [numbers.get(field) for field in fields]
        for flown_on, numbers in stabilization.items()
        if isinstance(numbers, dict)
    ]
    if not rows:
        return []
    lines = ["## Stabilization", ""] + table(["flown on"] + fields, rows)
    ratio = stabilization.get("altitude_loss_ratio")
    if ratio is not None:
        lines += [f"Altitude loss on the estimate / on the truth: {format_number(ratio)}", ""]
    return lines


def summary_shadows(shadows) -> list[str]:
    if not isinstance(shadows, dict) or not shadows:
        return []
    rows = []
    for name, numbers in shadows.items():
        error = numbers.get("attitude_error_deg") or {}
        rows.append([name, error.get("max"), error.get("rms"), numbers.get("dizziness_deg")])
    return ["## Shadow estimators", ""] + table(
        ["shadow", "max error (deg)", "rms error (deg)", "dizziness (deg)"], rows
    )


def summary_thresholds(metrics: dict) -> list[str]:
    """One row per threshold of metrics["thresholds"] (fastrot.metrics.check_thresholds' verdicts):
    the metric, its bound ("≤ 3", "≥ 150", "= true"), the measured value and PASS / FAIL."""
    thresholds = metrics.get("thresholds")
    if not isinstance(thresholds, list) or not thresholds:
        return []
    rows = []
    for verdict in thresholds:
        bound = next(
            (f"{symbol} {format_number(verdict[kind])}" for kind, symbol in BOUND_SYMBOLS.items() if kind in verdict),
            "–",
        )
        result = "PASS" if verdict.get("passed") is True else "FAIL" if verdict.get("passed") is False else "–"
        rows.append([verdict.get("metric"), bound, verdict.get("value"), result, verdict.get("note") or ""])
    return ["## Thresholds", ""] + table(["metric", "bound", "measured", "result", "note"], rows)


BOUND_SYMBOLS = {"max": "≤", "min": "≥", "equals": "=", "max_metric": "≤"}
