"""Run a scenario into a run folder, and run a suite of scenarios (docs/run-folder.md).

`run_scenario` flies the scenario (and, when it asks, the same flight with the controller on truth
for reference), then writes the time series, the fmpy-replayable sensor CSV, metrics.json, plots and
summary.md. Whatever happens during the flight, the folder gets what was recorded.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from fastrot.cosim import RunResult, simulate
from fastrot.metrics import compute_metrics
from fastrot.scenario import Scenario, ScenarioError, load_scenario

# Column names of sensors.csv: the FMU's input variables, so `fmpy simulate --input-file` takes it.
SENSOR_CSV_COLUMNS = (
    ["time"]
    + [f"gyro[{i}]" for i in (1, 2, 3)]
    + [f"accel[{i}]" for i in (1, 2, 3)]
    + [f"mag[{i}]" for i in (1, 2, 3)]
    + ["airspeed"]
    + [f"gpsVelocity[{i}]" for i in (1, 2, 3)]
    + ["magCount", "gpsCount"]
)


class UsageError(ValueError):
    """A command-line argument that cannot be used (the CLI prints it and exits with status 2)."""


def write_sensor_csv(path: Path, series: dict) -> None:
    """The IMU samples as fmpy's --input-file CSV (header = FMU input names)."""
    rows = series["time"].size
    table = np.column_stack(
        (
            series["time"],
            series["sensor_gyro"],
            series["sensor_accel"],
            series["sensor_mag"],
            series["sensor_airspeed"],
            series["sensor_gps_velocity"],
            series["sensor_mag_count"],
            series["sensor_gps_count"],
        )
    ) if rows else np.zeros((0, len(SENSOR_CSV_COLUMNS)))
    formats = ["%.6f"] + ["%.17g"] * 13 + ["%d", "%d"]
    np.savetxt(path, table, delimiter=",", header=",".join(SENSOR_CSV_COLUMNS), comments="", fmt=formats)


def _progress_bar(label: str):
    """A one-line progress bar on stderr when it is a terminal; silent otherwise."""
    if not sys.stderr.isatty():
        return None

    def show(fraction: float) -> None:
        filled = int(30 * fraction)
        sys.stderr.write(f"\r{label} [{'#' * filled}{'.' * (30 - filled)}] {100 * fraction:5.1f} %")
        sys.stderr.flush()

    return show


LOCK_NAME = ".fastrot-run.lock"


def claim_folder(out_dir: Path, clear: bool):
    """Hold `out_dir` for one run: an exclusive lock on a file in it (a second run into it is refused
    while the first lives; the kernel drops the lock with the process, however it ends), and a
    folder that holds nothing else, or whose contents `clear` removes first."""
    import fcntl

    if out_dir.exists() and not out_dir.is_dir():
        raise UsageError(f"--out {out_dir}: exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        handle = open(out_dir / LOCK_NAME, "a")
    except OSError as error:
        raise UsageError(f"--out {out_dir}: cannot write there: {error.strerror or error}") from None
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        handle.close()
        raise UsageError(f"--out {out_dir}: another fastrot run is writing this folder now") from None
    held = sorted(path.name for path in out_dir.iterdir() if path.name != LOCK_NAME)
    if held and not clear:
        handle.close()
        raise UsageError(f"--out {out_dir}: not empty (holds {', '.join(held[:3])}{', ...' if len(held) > 3 else ''}); "
                         "give --force to replace what is there, or choose another folder")
    for name in held:
        path = out_dir / name
        shutil.rmtree(path) if path.is_dir() and not path.is_symlink() else path.unlink()
    return handle


def run_scenario(
    scenario: Scenario,
    out_dir: str | Path,
    live_url: str | None = None,
    speed: float = 1.0,
    show_progress: bool = True,
    report: bool = True,
    clear: bool = True,
) -> dict:
    """Fly `scenario`, write its run folder `out_dir`, return the metrics. `clear`: replace what an
    earlier run left in `out_dir` (else a folder that is not empty is refused)."""
    out_dir = Path(out_dir)
    lock = claim_folder(out_dir, clear)
    try:
        return _run_into(scenario, out_dir, live_url, speed, show_progress, report)
    finally:
        (out_dir / LOCK_NAME).unlink(missing_ok=True)
        lock.close()


def _run_into(scenario: Scenario, out_dir: Path, live_url: str | None, speed: float, show_progress: bool,
              report: bool) -> dict:
    from fastrot import telemetry as mavlink

    shutil.copyfile(scenario.path, out_dir / "scenario.toml")

    sinks = []
    if live_url is not None:
        if not live_url.strip():
            raise UsageError("--mavlink: an empty URL (e.g. udpout:127.0.0.1:14550)")
        try:
            sinks.append(mavlink.open_live_sink(live_url, speed=speed))
        except (ValueError, OSError) as error:  # a bad URL; a host that does not resolve, a port in use
            raise UsageError(f"--mavlink {live_url} --speed {speed:g}: {error}") from None
    sinks.append(mavlink.TlogSink(out_dir / "telemetry.tlog"))
    try:
        telemetry = mavlink.Telemetry(sinks, rates=scenario.telemetry.get("rates"), log_process=True)
    except ValueError as error:
        raise ScenarioError(f"{scenario.path}: [telemetry]: {error}") from None
    progress = _progress_bar(scenario.name) if show_progress else None
    reference: RunResult | None = None
    try:
        result = simulate(scenario, telemetry=telemetry, progress=progress)
    finally:
        telemetry.close()
    if progress:
        sys.stderr.write("\n")
    metrics_path = out_dir / "metrics.json"
    written: list[str] = []

    def write(name: str, writer) -> None:
        try:
            write_atomically(out_dir / name, writer)
        except OSError as error:  # a full disk, a file-size limit, a folder gone read-only
            raise RunWriteError(out_dir, name, error, written, result) from None
        written.append(name)

    try:
        write("timeseries.npz", lambda file: np.savez(file, **result.series))
        write("sensors.csv", lambda file: write_sensor_csv(file, result.series))
        if scenario.truth_reference and result.status not in ("interrupted",):
            reference = simulate(scenario, fly_on="truth", with_shadows=False)
            write("reference_timeseries.npz", lambda file: np.savez(file, **reference.series))
        metrics = compute_metrics(scenario, result, reference)
        metrics["provenance"] = provenance(scenario, result.plant_stepping)
        write("metrics.json", lambda file: file.write((json.dumps(metrics, indent=2) + "\n").encode()))
        if report and result.steps > 1:  # a run that recorded nothing has nothing to plot
            from fastrot.report import write_report

            try:
                write_report(out_dir, metrics)
            except OSError as error:
                raise RunWriteError(out_dir, "the plots and summary.md", error, written, result) from None
    except KeyboardInterrupt as interrupt:  # Ctrl-C after the flight: its data is on disk; say so
        if not metrics_path.exists():
            reason = (f"interrupted ({str(interrupt) or 'Ctrl-C'}) after the flight ({result.status}: "
                      f"{result.reason}), before its metrics were computed; the flight is in timeseries.npz")
            write_status(out_dir, {"status": "interrupted", "status_reason": reason, "sim_time_s": result.sim_time_s,
                                   "wall_time_s": result.wall_time_s, "passed": False, "written": written})
        raise
    return metrics


def provenance(scenario: Scenario | None = None, plant_stepping: str | None = None) -> dict:
    """What made a result: fastrot (and its commit, in a checkout), the estimator FMU's digest, the
    libraries the numbers depend on, and how the plant was stepped."""
    import hashlib
    import platform
    import subprocess
    from importlib import metadata

    from fastrot import __version__
    from fastrot.fmu import build

    def version(name: str) -> str | None:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return None

    checkout = Path(__file__).resolve().parent.parent
    commit = None
    if (checkout / ".git").exists():
        try:
            head = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True,
                                  timeout=10)
            changed = subprocess.run(["git", "-C", str(checkout), "status", "--porcelain", "--untracked-files=no"],
                                     capture_output=True, text=True, timeout=10)
            if head.returncode == 0:
                commit = head.stdout.strip() + ("+changes" if changed.stdout.strip() else "")
        except (OSError, subprocess.SubprocessError):
            commit = None
    fmu_path = (scenario.estimator_fmu if scenario is not None and scenario.estimator_fmu else None) or build(2)
    record = {
        "fastrot": __version__, "commit": commit,
        "estimator_fmu": str(fmu_path), "estimator_fmu_sha256": hashlib.sha256(Path(fmu_path).read_bytes()).hexdigest(),
        **{name: version(name) for name in ("jsbsim", "fmpy", "numpy", "pymavlink")},
        "python": platform.python_version(), "platform": platform.platform(),
    }
    if plant_stepping is not None:
        record["plant_stepping"] = plant_stepping
    return record


def write_atomically(path: Path, writer) -> None:
    """`writer(file)` into a temporary file beside `path`, renamed into place when whole: a kill or a
    full disk never leaves half a file under the real name (the temporary one is removed)."""
    temporary = path.with_name(f".{path.name}.partial")
    try:
        with open(temporary, "wb") as file:
            writer(file)
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


def write_status(out_dir: Path, status: dict) -> None:
    """metrics.json saying why a run has no metrics, or, where even that cannot be written, a
    status.txt of one line; a disk with no room at all keeps what was written before."""
    try:
        write_atomically(out_dir / "metrics.json", lambda file: file.write((json.dumps(status, indent=2) + "\n").encode()))
    except OSError:
        try:
            (out_dir / "status.txt").write_text(f"{status['status']}: {status['status_reason']}\n")
        except OSError:
            pass


class RunWriteError(OSError):
    """A run folder that could not be written whole (the CLI prints it in one line and exits 1);
    metrics.json, or status.txt, says what is missing."""

    def __init__(self, out_dir: Path, name: str, error: OSError, written: list[str], result) -> None:
        kept = ", ".join(written) if written else "nothing"
        message = (f"--out {out_dir}: could not write {name}: {error.strerror or error}; "
                   f"kept: {kept} (each file is whole or absent)")
        super().__init__(message)
        write_status(out_dir, {"status": "write_failed", "status_reason": message, "flight_status": result.status,
                               "sim_time_s": result.sim_time_s, "wall_time_s": result.wall_time_s,
                               "passed": False, "written": written})

    def __str__(self) -> str:
        return self.args[0]


def _run_one(job: tuple[str, str, bool]) -> dict:
    path, out_dir, report = job
    scenario = load_scenario(path)
    started = time.perf_counter()
    metrics = run_scenario(scenario, out_dir, show_progress=False, report=report)
    metrics["suite_wall_time_s"] = time.perf_counter() - started
    return metrics


def run_suite(paths: list[str | Path], out_root: str | Path, workers: int | None = None, report: bool = True) -> list[dict]:
    """Run scenarios in parallel processes; each gets the run folder out_root/<scenario name>."""
    scenarios = [load_scenario(path) for path in paths]  # validate all before flying any
    out_root = Path(out_root)
    jobs = [(str(s.path), str(out_root / s.path.stem), report) for s in scenarios]
    workers = workers or min(len(jobs), os.cpu_count() or 1)
    if workers <= 1:
        return [_run_one(job) for job in jobs]
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_run_one, jobs))


def summary_table(results: list[dict]) -> str:
    """A one-screen pass/fail table."""
    lines = [f"{'scenario':28} {'status':14} {'max err °':>9} {'settled °':>9} {'dizzy °':>8} {'RTF':>6}  verdict"]
    for metrics in results:
        error = metrics.get("attitude_error_deg") or {}
        settled = (error.get("rotation_settled") or {}).get("max")
        dizzy = metrics.get("dizziness_deg")
        rtf = metrics.get("realtime_factor")

        def number(value, width):
            return f"{value:{width}.2f}" if isinstance(value, (int, float)) else f"{'–':>{width}}"

        lines.append(
            f"{metrics['scenario']:28} {metrics['status']:14} {number(error.get('max'), 9)} {number(settled, 9)}"
            f" {number(dizzy, 8)} {number(rtf, 6)}  {'PASS' if metrics['passed'] else 'FAIL'}"
        )
        for verdict in metrics["thresholds"]:
            if not verdict["passed"]:
                rule = next(k for k in ("max", "min", "equals", "max_metric") if k in verdict)
                lines.append(f"    failed: {verdict['metric']} = {verdict['value']!r} ({rule} {verdict[rule]!r}) {verdict['note']}")
    return "\n".join(lines)


def write_junit(path: str | Path, results: list[dict]) -> None:
    """JUnit XML: one test case per scenario, one failure message per failed threshold."""
    failures = sum(not m["passed"] for m in results)
    cases = []
    for metrics in results:
        body = ""
        if not metrics["passed"]:
            failed = [v for v in metrics["thresholds"] if not v["passed"]]
            message = "; ".join(f"{v['metric']}={v['value']!r}" for v in failed) or metrics["status_reason"]
            body = f'<failure message="{escape(message, {chr(34): "&quot;"})}"/>'
        cases.append(
            f'  <testcase classname="fastrot.suite" name="{escape(metrics["scenario"])}" '
            f'time="{metrics.get("suite_wall_time_s", metrics["wall_time_s"]):.3f}">{body}</testcase>'
        )
    xml = (
        '<?xml version="1.0" encoding="UTF-8"?>\n'
        f'<testsuite name="fastrot" tests="{len(results)}" failures="{failures}">\n' + "\n".join(cases) + "\n</testsuite>\n"
    )
    Path(path).write_text(xml)
