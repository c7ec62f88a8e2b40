"""Measures of estimator quality: attitude error, gyro-gain calibration, dizziness, stabilization.

Everything here works on whole time series (NumPy arrays with time along the first axis), so the
co-simulation loop only records and this module measures. Conventions: docs/conventions.md.
"""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Wrap angles (rad) to (-pi, pi]."""
    wrapped = np.remainder(angle + np.pi, 2.0 * np.pi) - np.pi
    return np.where(wrapped == -np.pi, np.pi, wrapped)


def attitude_error_rad(dcm_est: np.ndarray, dcm_true: np.ndarray) -> np.ndarray:
    """Angle of R_est^T R_true (rad) for stacks of rotation matrices of shape (..., 3, 3).

    Computed from the trace for large angles and from the skew part for small ones, where the
    trace formula loses precision (arccos near 1). Only those six elements of R_est^T R_true are
    formed, column by column, on the recorded tables' strided views: a campaign pays this for
    every estimator of every run, and it is four times faster than the whole product.
    """

    def relative(i: int, k: int) -> np.ndarray:
        return (dcm_est[..., 0, i] * dcm_true[..., 0, k] + dcm_est[..., 1, i] * dcm_true[..., 1, k]
                + dcm_est[..., 2, i] * dcm_true[..., 2, k])

    cos_angle = np.clip((relative(0, 0) + relative(1, 1) + relative(2, 2) - 1.0) * 0.5, -1.0, 1.0)
    skew_x = relative(2, 1) - relative(1, 2)
    skew_y = relative(0, 2) - relative(2, 0)
    skew_z = relative(1, 0) - relative(0, 1)
    sin_angle = 0.5 * np.sqrt(skew_x * skew_x + skew_y * skew_y + skew_z * skew_z)
    return np.arctan2(sin_angle, cos_angle)


def attitude_error_deg(dcm_est: np.ndarray, dcm_true: np.ndarray) -> np.ndarray:
    """Angle of R_est^T R_true in degrees, vectorised over leading axes."""
    return np.degrees(attitude_error_rad(dcm_est, dcm_true))


def tilt_error_deg(dcm_est: np.ndarray, dcm_true: np.ndarray) -> np.ndarray:
    """Angle between the estimated and true earth "down" axes in body coordinates (the DCM's bottom
    rows, rmat[6..8] of the seed's Figures 1, 8 and 15), in degrees: the roll-pitch part of the error."""
    down_est = dcm_est[..., 2, :]
    down_true = dcm_true[..., 2, :]
    sin_angle = np.linalg.norm(np.cross(down_est, down_true), axis=-1)
    cos_angle = np.einsum("...i,...i->...", down_est, down_true)
    return np.degrees(np.arctan2(sin_angle, cos_angle))


def euler_from_dcm(dcm: np.ndarray) -> np.ndarray:
    """Aerospace ZYX Euler angles (roll, pitch, yaw) in rad of stacks of body->NED matrices."""
    roll = np.arctan2(dcm[..., 2, 1], dcm[..., 2, 2])
    pitch = -np.arcsin(np.clip(dcm[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(dcm[..., 1, 0], dcm[..., 0, 0])
    return np.stack((roll, pitch, yaw), axis=-1)


def euler_error_deg(dcm_est: np.ndarray, dcm_true: np.ndarray) -> np.ndarray:
    """Roll, pitch and heading differences (estimate - truth) in degrees, wrapped to (-180, 180]."""
    return np.degrees(wrap_angle(euler_from_dcm(dcm_est) - euler_from_dcm(dcm_true)))


# Dizziness is the worst attitude error in this window after a fast-rotation phase ends .
DIZZINESS_WINDOW_S = 10.0
# The first seconds of a sustained rotation are the gyro gains' calibration transient; the settled
# error is measured from this long after the start of a fast-rotation phase.
SETTLING_TIME_S = 10.0


def _max_rms(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"max": None, "rms": None}
    return {"max": float(np.max(values)), "rms": float(np.sqrt(np.mean(values**2)))}


def phase_spans(series: dict) -> list[tuple[str, float, float]]:
    """(name, start, end) of each phase that was flown, from the recorded time series."""
    time = series["time"]
    names = [str(name) for name in series["phase_names"]]
    starts = [float(s) for s in series["phase_start_s"]]
    end_time = float(time[-1]) if time.size else 0.0
    spans = []
    for index, start in enumerate(starts):
        end = starts[index + 1] if index + 1 < len(starts) else end_time
        spans.append((names[index], start, end))
    return spans


def attitude_error_metrics(error_deg: np.ndarray, series: dict, fast_phases: set[str]) -> dict:
    """max/rms overall, per phase, and over the fast-rotation phases (transient and settled)."""
    time = series["time"]
    phase_index = series["phase_index"]
    names = [str(name) for name in series["phase_names"]]
    by_phase = {}
    for index in np.unique(phase_index):
        by_phase[names[index]] = _max_rms(error_deg[phase_index == index])
    transient = np.zeros(time.size, dtype=bool)
    settled = np.zeros(time.size, dtype=bool)
    for name, start, end in phase_spans(series):
        if name in fast_phases:
            in_phase = (time >= start) & (time < end)
            transient |= in_phase & (time < start + SETTLING_TIME_S)
            settled |= in_phase & (time >= start + SETTLING_TIME_S)
    result = _max_rms(error_deg)
    result["by_phase"] = by_phase
    result["rotation_transient"] = _max_rms(error_deg[transient])
    result["rotation_settled"] = _max_rms(error_deg[settled])
    return result


def dizziness_deg(error_deg: np.ndarray, series: dict, fast_phases: set[str]) -> float | None:
    """Worst attitude error in the DIZZINESS_WINDOW_S after each fast-rotation phase ends."""
    time = series["time"]
    worst = None
    for name, _, end in phase_spans(series):
        if name not in fast_phases:
            continue
        window = error_deg[(time >= end) & (time < end + DIZZINESS_WINDOW_S)]
        if window.size:
            worst = max(worst or 0.0, float(np.max(window)))
    return worst


def _time_to_stay_within(time: np.ndarray, error_pct: np.ndarray, bound: float, since: float) -> float | None:
    """Time from `since` after which |error| stays below `bound` to the end of the run."""
    outside = np.nonzero(np.abs(error_pct) >= bound)[0]
    if outside.size == 0:
        return 0.0
    last = outside[-1]
    if last + 1 >= time.size:
        return None
    return max(0.0, float(time[last + 1]) - since)


# The body rate above which a phase counts as exciting the gyro gains: the estimator's default
# gyroCalibrationMinRate, above which Eq. 7 calibrates.
EXCITATION_RATE_DPS = 50.0


def gyro_gain_metrics(gains: np.ndarray, true_scale: np.ndarray, series: dict, since: float) -> dict:
    """Calibration per axis: truth 1/(1+s), final gain, error in percent, times to 0.5 % and 0.1 %
    (from `since`), and the gain at the end of each phase. A phase that turns faster than
    EXCITATION_RATE_DPS also gets the combination of gain errors its rotation measures: a rotation
    about the body axis n sees the errors weighted by a = n o n (its `excited_weights`, the mean over
    the phase's rows above that rate, summing to 1), and `excited_error_pct` is a . error (a spin
    about an axis 43 deg from body z measures one combination of the roll and the yaw gain)."""
    true_scale = np.asarray(true_scale, dtype=float)
    time = series["time"]
    error_pct = 100.0 * (gains * (1.0 + true_scale) - 1.0)
    rate = series["truth_body_rate"]
    speed = np.linalg.norm(rate, axis=1)
    excited = speed > math.radians(EXCITATION_RATE_DPS)

    def at(row: int) -> dict:
        return {
            "final": [float(v) for v in gains[row]],
            "error_pct": [float(v) for v in error_pct[row]],
            "abs_error_pct": [abs(float(v)) for v in error_pct[row]],
        }

    by_phase = {}
    for index in np.unique(series["phase_index"]):
        rows = series["phase_index"] == index
        last_row = int(np.nonzero(rows)[0][-1])
        phase = by_phase[str(series["phase_names"][index])] = at(last_row)
        rotating = rows & excited
        if rotating.any():
            weights = np.mean((rate[rotating] / speed[rotating, None]) ** 2, axis=0)
            combination = float(weights @ error_pct[last_row])
            phase.update(excited_weights=[float(v) for v in weights], excited_error_pct=combination,
                         abs_excited_error_pct=abs(combination))
    return {
        "truth": [float(v) for v in 1.0 / (1.0 + true_scale)],
        **at(-1),
        "time_to_0_5pct_s": [_time_to_stay_within(time, error_pct[:, i], 0.5, since) for i in range(3)],
        "time_to_0_1pct_s": [_time_to_stay_within(time, error_pct[:, i], 0.1, since) for i in range(3)],
        "by_phase": by_phase,
    }


def estimator_metrics(series: dict, prefix: str, fast_phases: set[str], true_scale: np.ndarray) -> dict:
    """Attitude error, dizziness and calibration of one estimator (prefix "est_" or "shadow__NAME__")."""
    error = attitude_error_deg(series[f"{prefix}dcm"], series["truth_dcm"])
    tilt = tilt_error_deg(series[f"{prefix}dcm"], series["truth_dcm"])
    rotation_start = min(
        (start for name, start, _ in phase_spans(series) if name in fast_phases), default=0.0
    )
    return {
        "attitude_error_deg": attitude_error_metrics(error, series, fast_phases),
        "tilt_error_deg": attitude_error_metrics(tilt, series, fast_phases),
        "dizziness_deg": dizziness_deg(error, series, fast_phases),
        "dizziness_tilt_deg": dizziness_deg(tilt, series, fast_phases),
        "gyro_gain": gyro_gain_metrics(series[f"{prefix}gyro_gain"], true_scale, series, rotation_start),
    }


def stabilization_metrics(series: dict, recoveries: list[tuple[float, float | None, float]]) -> dict:
    """Whether and how fast each commanded recovery levelled the wings, and the altitude it cost
    (from the command to the lowest point before the recovery ended); the top-level values are the
    worst of them: recovered only if every one did, the longest time, the largest loss."""
    time = series["time"]
    altitude = series["truth_altitude"]
    each = []
    for command, recovered, end in recoveries:
        window = (time >= command) & (time <= end)
        each.append({
            "command_time_s": float(command),
            "recovered": recovered is not None,
            "time_to_level_s": None if recovered is None else float(recovered - command),
            "altitude_loss_m": float(altitude[window][0] - np.min(altitude[window])) if window.any() else None,
        })
    if not each:
        return {"recovered": None, "time_to_level_s": None, "altitude_loss_m": None, "recoveries": []}
    times = [r["time_to_level_s"] for r in each]
    losses = [r["altitude_loss_m"] for r in each if r["altitude_loss_m"] is not None]
    return {
        "recovered": all(r["recovered"] for r in each),
        "time_to_level_s": None if None in times else max(times),
        "altitude_loss_m": max(losses) if losses else None,
        "recoveries": each,
    }


def lookup(metrics: dict, path: str):
    """The value at dotted `path` in the nested metrics ("a.b.0" indexes lists); KeyError if absent."""
    value = metrics
    for part in path.split("."):
        if isinstance(value, list):
            value = value[int(part)]
        else:
            value = value[part]
    return value


def check_thresholds(metrics: dict, thresholds) -> tuple[list[dict], bool]:
    """Evaluate each threshold; a missing or null metric fails with a reason that says so."""
    verdicts = []
    for threshold in thresholds:
        limit = None
        try:
            value = lookup(metrics, threshold.metric)
        except (KeyError, IndexError, ValueError, TypeError):
            value, passed, note = None, False, "metric not found"
        else:
            if value is None:
                passed, note = False, "metric not measured in this run"
            elif threshold.kind == "max":
                passed, note = value <= threshold.value, ""
            elif threshold.kind == "min":
                passed, note = value >= threshold.value, ""
            elif threshold.kind == "max_metric":
                try:
                    bound = lookup(metrics, threshold.value)
                except (KeyError, IndexError, ValueError, TypeError):
                    bound = None
                passed = bound is not None and value <= bound + threshold.margin
                note = f"{threshold.value} = {bound!r}" + (f" + {threshold.margin:g}" if threshold.margin else "")
                limit = None if bound is None else bound + threshold.margin
            else:
                passed, note = value == threshold.value, ""
        verdict = {"metric": threshold.metric, threshold.kind: threshold.value, "value": value, "passed": bool(passed),
                   "note": note}
        if threshold.kind == "max_metric":  # the bound it was held to: the other metric plus the margin
            verdict["limit"] = limit if value is not None else None
        verdicts.append(verdict)
    return verdicts, all(v["passed"] for v in verdicts)


# Keys of the time series that describe the run rather than hold one row per step.
PER_RUN_KEYS = frozenset({"phase_names", "phase_start_s", "shadow_names"})


def after_first_estimate(series: dict) -> dict:
    """The series without row 0, which holds the estimators' outputs before their first step."""
    return {key: value if key in PER_RUN_KEYS else value[1:] for key, value in series.items()}


def compute_metrics(scenario, result, reference=None) -> dict:
    """metrics.json of one run: `result` flown as the scenario says, `reference` flown on truth."""
    series = after_first_estimate(result.series)
    fast_phases = {phase.name for phase in scenario.phases if phase.fast_rotation}
    measured = series["time"].size > 0
    rates = np.linalg.norm(series["truth_body_rate"], axis=1) if measured else np.zeros(1)
    main = estimator_metrics(series, "est_", fast_phases, result.true_gyro_scale) if measured else {}
    metrics = {
        "scenario": scenario.name,
        "seed": scenario.seed,
        "overrides": scenario.overrides,
        "status": result.status,
        "status_reason": result.reason,
        "sim_time_s": result.sim_time_s,
        "wall_time_s": result.wall_time_s,
        "realtime_factor": result.sim_time_s / result.wall_time_s if result.wall_time_s > 0 else None,
        "max_body_rate_dps": float(np.degrees(np.max(rates))),
        **main,
        "stabilization": {
            "estimate": stabilization_metrics(series, result.recoveries),
            "truth": None
            if reference is None
            else stabilization_metrics(after_first_estimate(reference.series), reference.recoveries),
        },
        "shadows": {
            name: estimator_metrics(series, f"shadow__{name}__", fast_phases, result.true_gyro_scale)
            for name in result.shadow_names
            if measured
        },
    }
    stab = metrics["stabilization"]
    if stab["truth"] and stab["estimate"]["altitude_loss_m"] is not None and stab["truth"]["altitude_loss_m"]:
        stab["altitude_loss_ratio"] = stab["estimate"]["altitude_loss_m"] / stab["truth"]["altitude_loss_m"]
    verdicts, passed = check_thresholds(metrics, scenario.thresholds)
    metrics["thresholds"] = verdicts
    metrics["passed"] = passed and result.status == "completed"
    return metrics
