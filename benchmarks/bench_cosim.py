"""The flagship co-simulation against bare JSBSim flying the same manoeuvre, and the suite's wall time.

Run: PYTHONPATH=. python benchmarks/bench_cosim.py [--scenario PATH] [--repeats R] [--no-suite]

Measured in one run, best of R interleaved repeats (other work on the machine only ever adds time):
  * co-simulation of the scenario as `fastrot run` flies it (estimator + shadows + a tlog written
    by a process of its own), with the tlog built in process instead, without telemetry, and
    without shadows and telemetry; each up to a complete tlog (Telemetry.close included);
  * bare JSBSim: the same glider from the same initial state, `fdm.run()` at the same physics rate
    with the surface commands the co-simulation recorded, set at the same controller ticks —
    the floor the co-simulation is measured against (issue 4: target <= 1.5x);
  * the plant alone: the same flight through JSBSimGlider.advance at the IMU rate (JSBSim plus the
    truth reads the sensors need), the floor of any loop that runs the sensors in Python;
  * the real-time factor of each (issue 4: target >= 150x with JSBSim at 400 Hz, estimator 200 Hz);
  * the whole job of `fastrot run` (the flight with tlog, the truth-flown reference, the run folder
    with its plots), without the process start-up;
  * the whole suite (`fastrot suite scenarios/`, one process per core) wall time (target <= 3 min).
Report generation (plots) is outside the flight timings; it is part of the job and suite timings.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from fastrot.cosim import build_plant, simulate
from fastrot.runner import run_scenario, run_suite
from fastrot.scenario import load_scenario
from fastrot.telemetry import Telemetry, TlogSink

ROOT = Path(__file__).resolve().parent.parent


def fly_bare(scenario, series) -> float:
    """Wall seconds of JSBSim alone flying the recorded surface commands of a co-simulated run."""
    plant = build_plant(scenario)
    run = plant.fdm.run
    physics_per_tick = round(scenario.physics_rate_hz / scenario.controller_rate_hz)
    imu_per_tick = round(scenario.imu_rate_hz / scenario.controller_rate_hz)
    commands = list(zip(series["control_aileron"][::imu_per_tick], series["control_elevator"][::imu_per_tick],
                        series["control_rudder"][::imu_per_tick]))
    start = time.perf_counter()
    for aileron, elevator, rudder in commands:
        plant.set_controls(aileron, elevator, rudder)
        for _ in range(physics_per_tick):
            run()
    return time.perf_counter() - start


def fly_plant_only(scenario, series) -> float:
    """Wall seconds of the glider wrapper alone (JSBSim and the truth reads at every IMU sample),
    flying the recorded surface commands at the same controller ticks."""
    plant = build_plant(scenario)
    imu_per_tick = round(scenario.imu_rate_hz / scenario.controller_rate_hz)
    imu_dt = 1.0 / scenario.imu_rate_hz
    controls = list(zip(series["control_aileron"], series["control_elevator"], series["control_rudder"]))
    start = time.perf_counter()
    for k, (aileron, elevator, rudder) in enumerate(controls):
        plant.advance(k * imu_dt)
        if k % imu_per_tick == 0:
            plant.set_controls(aileron, elevator, rudder)
    return time.perf_counter() - start


def fly_cosim(scenario, shadows: bool, tlog: str | None, folder: Path):
    """The run and its wall seconds up to a complete tlog (Telemetry.close included): `tlog` None,
    "log process" (what `fastrot run` does) or "in process"."""
    start = time.perf_counter()
    telemetry = None
    if tlog is not None:
        telemetry = Telemetry([TlogSink(folder / "bench.tlog")], log_process=tlog == "log process")
    try:
        result = simulate(scenario, with_shadows=shadows, telemetry=telemetry)
    finally:
        if telemetry is not None:
            telemetry.close()
    return result, time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=str(ROOT / "scenarios" / "rolling_dive.toml"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-suite", action="store_true", help="skip the whole-suite timing")
    arguments = parser.parse_args()
    scenario = load_scenario(arguments.scenario)
    if scenario.plant != "glider":
        sys.exit("bench_cosim: the comparison with bare JSBSim needs a glider scenario")

    cases = {
        "co-simulation (shadows + tlog process)": (True, "log process"),
        "co-simulation (shadows + tlog in process)": (True, "in process"),
        "co-simulation (shadows, no telemetry)": (True, None),
        "co-simulation (no shadows, no telemetry)": (False, None),
    }
    plant_only = "plant only (JSBSimGlider.advance)"
    best = {name: float("inf") for name in [*cases, plant_only, "bare JSBSim, same commands"]}
    sim_time = 0.0
    with tempfile.TemporaryDirectory() as folder:
        for _ in range(arguments.repeats):
            for name, (shadows, tlog) in cases.items():
                result, wall = fly_cosim(scenario, shadows, tlog, Path(folder))
                best[name] = min(best[name], wall)
                sim_time = result.sim_time_s
                if shadows and tlog is None:
                    recorded = result.series
            best["bare JSBSim, same commands"] = min(best["bare JSBSim, same commands"], fly_bare(scenario, recorded))
            best[plant_only] = min(best[plant_only], fly_plant_only(scenario, recorded))
    bare = best["bare JSBSim, same commands"]
    print(f"{scenario.name}: {sim_time:.1f} s simulated, JSBSim {scenario.physics_rate_hz:g} Hz, "
          f"estimators {scenario.imu_rate_hz:g} Hz ({1 + len(scenario.shadows)} FMUs with shadows), "
          f"best of {arguments.repeats}")
    for name, wall in best.items():
        print(f"  {name:42s} {wall:7.3f} s   real-time factor {sim_time / wall:7.1f}x   {wall / bare:5.2f}x bare")
    for where in ("process", "in process"):
        tlog_cost = best[f"co-simulation (shadows + tlog {where})"] / best["co-simulation (shadows, no telemetry)"]
        print(f"  the tlog (at log rates, {'its own process' if where == 'process' else 'in process'}) costs "
              f"{tlog_cost:.2f}x the run without it")

    with tempfile.TemporaryDirectory() as folder:
        job = float("inf")
        for _ in range(arguments.repeats):
            start = time.perf_counter()
            run_scenario(scenario, Path(folder) / "run", show_progress=False)
            job = min(job, time.perf_counter() - start)
    print(f"  {'fastrot run (whole job, in process)':42s} {job:7.3f} s")

    if not arguments.no_suite:
        paths = sorted((ROOT / "scenarios").glob("*.toml"))
        with tempfile.TemporaryDirectory() as folder:
            start = time.perf_counter()
            results = run_suite(paths, folder)
            wall = time.perf_counter() - start
        passed = sum(metrics["passed"] for metrics in results)
        print(f"suite: {len(paths)} scenarios in {wall:.1f} s wall ({passed} passed), "
              f"{sum(m['sim_time_s'] for m in results):.0f} s simulated")


if __name__ == "__main__":
    main()
