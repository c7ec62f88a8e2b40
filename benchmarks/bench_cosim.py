"""The flagship co-simulation against bare JSBSim flying the same manoeuvre, and the suite's wall time.

Run: PYTHONPATH=. python benchmarks/bench_cosim.py [--scenario PATH] [--repeats R] [--no-suite]

Measured in one run, best of R interleaved repeats (other work on the machine only ever adds time),
each timed two ways, the same on both sides of a ratio:
  * flight: from the first step to the last, the models already loaded (the co-simulation's
    RunResult.wall_time_s, which includes waiting for the shadows at its end, plus Telemetry.close:
    a complete tlog);
  * whole call: loading the models too (JSBSim's aircraft for bare JSBSim; for the co-simulation
    the glider, the sensor model and every FMU instance, the `simulate` call up to a complete tlog).
Cases:
  * co-simulation of the scenario as `fastrot run` flies it (estimator + shadows + a tlog written
    by a process of its own), with the tlog built in process instead, without telemetry, and
    without shadows and telemetry, the last also with the glider stepped from Python a step at a
    time (JSBSim through its Python API): what the C steps of loop/ save;
  * bare JSBSim: the same glider from the same initial state, `fdm.run()` at the same physics rate
    with the surface commands the co-simulation recorded, set at the same controller ticks —
    the floor the co-simulation is measured against (target <= 1.5x);
  * the plant alone: the same flight through JSBSimGlider.advance at the IMU rate (JSBSim plus the
    truth reads the sensors need);
  * the real-time factor of each flight (target >= 150x with JSBSim at 400 Hz, estimator
    200 Hz);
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

from fastrot import glider as glider_module
from fastrot.cosim import build_plant, simulate
from fastrot.runner import run_scenario, run_suite
from fastrot.scenario import load_scenario
from fastrot.telemetry import Telemetry, TlogSink

ROOT = Path(__file__).resolve().parent.parent


def fly_bare(scenario, series) -> tuple[float, float]:
    """(whole call, flight) wall seconds of JSBSim alone flying the recorded surface commands of a
    co-simulated run."""
    start = time.perf_counter()
    plant = build_plant(scenario)
    run = plant.fdm.run
    physics_per_tick = round(scenario.physics_rate_hz / scenario.controller_rate_hz)
    imu_per_tick = round(scenario.imu_rate_hz / scenario.controller_rate_hz)
    commands = list(zip(series["control_aileron"][::imu_per_tick], series["control_elevator"][::imu_per_tick],
                        series["control_rudder"][::imu_per_tick]))
    flight_start = time.perf_counter()
    for aileron, elevator, rudder in commands:
        plant.set_controls(aileron, elevator, rudder)
        for _ in range(physics_per_tick):
            run()
    end = time.perf_counter()
    return end - start, end - flight_start


def fly_plant_only(scenario, series) -> tuple[float, float]:
    """(whole call, flight) wall seconds of the glider wrapper alone (JSBSim and the truth reads at
    every IMU sample), flying the recorded surface commands at the same controller ticks."""
    start = time.perf_counter()
    plant = build_plant(scenario)
    imu_per_tick = round(scenario.imu_rate_hz / scenario.controller_rate_hz)
    imu_dt = 1.0 / scenario.imu_rate_hz
    controls = list(zip(series["control_aileron"], series["control_elevator"], series["control_rudder"]))
    flight_start = time.perf_counter()
    for k, (aileron, elevator, rudder) in enumerate(controls):
        plant.advance(k * imu_dt)
        if k % imu_per_tick == 0:
            plant.set_controls(aileron, elevator, rudder)
    end = time.perf_counter()
    return end - start, end - flight_start


def fly_cosim(scenario, shadows: bool, tlog: str | None, folder: Path, glider_in_python: bool = False):
    """(the run, whole call, flight) with wall seconds up to a complete tlog (Telemetry.close
    included): `tlog` None, "log process" (what `fastrot run` does) or "in process".
    `glider_in_python`: JSBSim stepped through its Python API, so that the loop steps the glider a
    step at a time from Python as it does a turntable."""
    original_refusal = glider_module._native_layout_refusal
    if glider_in_python:
        glider_module._native_layout_refusal = lambda fdm: "stepped in Python for the benchmark"
    start = time.perf_counter()
    telemetry = None
    if tlog is not None:
        telemetry = Telemetry([TlogSink(folder / "bench.tlog")], log_process=tlog == "log process")
    try:
        result = simulate(scenario, with_shadows=shadows, telemetry=telemetry)
    finally:
        close_start = time.perf_counter()
        if telemetry is not None:
            telemetry.close()
        glider_module._native_layout_refusal = original_refusal
    end = time.perf_counter()
    return result, end - start, result.wall_time_s + (end - close_start)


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
        "  the same, the glider stepped from Python": (False, None, True),
    }
    plant_only, bare_name = "plant only (JSBSimGlider.advance)", "bare JSBSim, same commands"
    best = {name: [float("inf"), float("inf")] for name in [*cases, plant_only, bare_name]}  # call, flight

    def keep(name: str, times) -> None:
        best[name] = [min(kept, measured) for kept, measured in zip(best[name], times)]

    sim_time = 0.0
    with tempfile.TemporaryDirectory() as folder:
        for _ in range(arguments.repeats):
            for name, (shadows, tlog, *in_python) in cases.items():
                result, *times = fly_cosim(scenario, shadows, tlog, Path(folder), *in_python)
                keep(name, times)
                sim_time = result.sim_time_s
                if shadows and tlog is None:
                    recorded = result.series
            keep(bare_name, fly_bare(scenario, recorded))
            keep(plant_only, fly_plant_only(scenario, recorded))
    bare_call, bare_flight = best[bare_name]
    print(f"{scenario.name}: {sim_time:.1f} s simulated, JSBSim {scenario.physics_rate_hz:g} Hz, "
          f"estimators {scenario.imu_rate_hz:g} Hz ({1 + len(scenario.shadows)} FMUs with shadows), "
          f"best of {arguments.repeats}")
    print(f"  {'':42s} {'flight':>8s} {'x bare':>7s} {'real time':>10s}   {'whole call':>10s} {'x bare':>7s}")
    for name, (call, flight) in best.items():
        print(f"  {name:42s} {flight:7.3f}s {flight / bare_flight:6.2f}x {sim_time / flight:9.1f}x   "
              f"{call:9.3f}s {call / bare_call:6.2f}x")
    for where in ("process", "in process"):
        tlog_cost = best[f"co-simulation (shadows + tlog {where})"][1] / best["co-simulation (shadows, no telemetry)"][1]
        print(f"  the tlog (at log rates, {'its own process' if where == 'process' else 'in process'}) costs "
              f"{tlog_cost:.2f}x the flight without it")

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
