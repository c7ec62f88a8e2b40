"""A campaign's cost: per-run overhead against bare JSBSim, scaling over workers, the scheduler's
cost per task, and a model of a large campaign on a cluster.

Run: PYTHONPATH=. python benchmarks/bench_campaign.py [--campaign PATH] [--runs N] [--repeats R]

Measured in one run, each ratio against a baseline measured in the same run:
  * per-run overhead: the campaign's wall time per run on ONE worker (a LocalCluster of one
    process; from the first task submitted to the last row on disk: loading the models, flying,
    the truth-flown reference, the metrics and the row, per run), against bare JSBSim flying the
    same flights (each run's own flight and its truth-flown reference: the aircraft loaded, then
    `fdm.run()` at the physics rate with the surface commands those flights recorded), loading
    included. Target <= 1.3x. Cluster start-up is a one-off and printed apart.
  * scaling: throughput with 2 workers against 1, the same runs. Target >= 1.8x on 2 cores.
  * the scheduler's overhead per task: 2,000 empty tasks through the same LocalCluster.
  * a model: the wall time of 10,000 runs of this campaign on 64 cores.
Best of R repeats for each (other work on the machine only ever adds time).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

from bench_cosim import fly_bare  # noqa: E402

from fastrot.campaign import load_campaign  # noqa: E402
from fastrot.campaign.engine import _client, _fly_all, _prepare_worker  # noqa: E402
from fastrot.campaign.results import Journal  # noqa: E402
from fastrot.cosim import simulate  # noqa: E402


def campaign_seconds(campaign, runs: int, workers: int) -> tuple[float, float]:
    """(cluster start-up, flying `runs` runs) wall seconds on a LocalCluster of `workers` processes."""
    started = time.perf_counter()
    client, cluster = _client(None, workers, ":0")
    try:
        client.run(_prepare_worker)
        ready = time.perf_counter()
        with tempfile.TemporaryDirectory() as folder:
            journal = Journal(Path(folder))
            rows: dict = {}
            _fly_all(client, campaign, list(range(runs)), Path(folder), "none", journal, rows, runs,
                     log=lambda text: None)
            journal.close()
        return ready - started, time.perf_counter() - ready
    finally:
        client.close()
        cluster.close()


def bare_seconds(campaign, runs: int) -> float:
    """Bare JSBSim flying every flight of the runs (each run's own and its truth-flown reference)."""
    total = 0.0
    for index in range(runs):
        scenario = campaign.scenario(campaign.run(index))
        flights = [simulate(scenario, with_shadows=False).series]
        if scenario.truth_reference:
            flights.append(simulate(scenario, fly_on="truth", with_shadows=False).series)
        for series in flights:
            whole, _ = fly_bare(scenario, series)
            total += whole
    return total


def scheduler_overhead_s(tasks: int = 2000) -> float:
    client, cluster = _client(None, 1, ":0")
    try:
        client.submit(int, 0).result()
        started = time.perf_counter()
        futures = client.map(int, range(tasks), pure=False)
        client.gather(futures)
        return (time.perf_counter() - started) / tasks
    finally:
        client.close()
        cluster.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--campaign", default=str(ROOT / "campaigns" / "rolling_dive_envelope.toml"))
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    arguments = parser.parse_args()
    campaign = load_campaign(arguments.campaign)
    _prepare_worker()
    runs = arguments.runs
    print(f"campaign {campaign.name}: {runs} runs, best of {arguments.repeats}; {os.cpu_count()} cores")

    bare = min(bare_seconds(campaign, runs) for _ in range(arguments.repeats)) / runs
    one = [campaign_seconds(campaign, runs, 1) for _ in range(arguments.repeats)]
    two = [campaign_seconds(campaign, runs, 2) for _ in range(arguments.repeats)]
    per_run_one = min(flying for _, flying in one) / runs
    per_run_two = min(flying for _, flying in two) / runs
    startup = min(start for start, _ in one + two)
    overhead = scheduler_overhead_s()

    print(f"bare JSBSim, the same flights, loading included: {bare:8.3f} s per run")
    print(f"campaign on 1 worker:                            {per_run_one:8.3f} s per run  "
          f"= {per_run_one / bare:.2f}x bare JSBSim (target <= 1.3x)")
    print(f"campaign on 2 workers:                           {per_run_two:8.3f} s per run  "
          f"-> throughput {per_run_one / per_run_two:.2f}x one worker's (target >= 1.8x)")
    print(f"local cluster start-up (once per campaign):      {startup:8.3f} s")
    print(f"scheduler overhead per task (empty tasks):       {1e3 * overhead:8.3f} ms")
    cores, total = 64, 10_000
    # each core flies its share at the one-worker cost while the scheduler hands out the tasks
    # (one at a time, concurrently with the flights): the slower of the two sets the pace
    flying = total * per_run_one / cores
    scheduling = total * overhead
    model = startup + max(flying, scheduling)
    print(f"model: {total} runs on {cores} cores: flying {total} x {per_run_one:.3f} s / {cores} = {flying / 60:.1f} min, "
          f"scheduling {total} x {1e3 * overhead:.2f} ms = {scheduling / 60:.2f} min -> {model / 60:.1f} min "
          f"({total * per_run_one / 3600:.1f} core-hours)")


if __name__ == "__main__":
    main()
