"""Fly a campaign's runs on Dask: an embedded LocalCluster, or the scheduler of an existing cluster.

A task is one flight (`fly`): it loads the scenario with the run's `--set` overrides and seed,
flies it (and its truth-flown reference), computes its metrics and returns one flat row, never
the time series. The client appends each row to the journal as it arrives (results.py), so a
campaign stopped any way at all keeps every finished run, and the same command resumes it.

Workers keep what they have built and loaded between tasks: the FMU and the native libraries are
built once into the build cache and loaded once per worker process (module-level caches of
fastrot.fmu, fastrot.estimator, fastrot.sensors and the loop), and `_prepare_worker` does all of
that on each worker before its first task.

A worker that dies under a task gets that run flown once more elsewhere; a second death records
an error row with the reason. (On the embedded cluster the scheduler itself retries nothing, so
"once" is exact; an existing cluster's scheduler may have retried it `allowed-failures` times
before the client sees it.) A failure inside a task, which would repeat, is recorded at once.
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from fastrot.campaign.plan import Campaign, RunSpec
from fastrot.campaign.results import Journal, error_row, make_row, write_parquet

KEEP = ("failures", "all", "none")
WORST_KEPT = 10  # with --keep failures, also the run folders of the ten worst runs
PARQUET_EVERY_S = 10.0  # results.parquet is rewritten from the journal at most this often while flying


class CampaignError(ValueError):
    """A campaign that cannot run as asked (the CLI prints it in one line and exits with status 2)."""


@dataclass
class Outcome:
    rows: dict  # index -> row
    runs: int
    status: str  # "completed", "interrupted" or "write_failed"
    reason: str


def run_folder(out_dir: Path, index: int) -> Path:
    return Path(out_dir) / "runs" / f"run-{index:05d}"


def fly(campaign: Campaign, spec: RunSpec, folder: str | None, keep: str) -> dict:
    """One run, on whichever process executes it: its row (and its run folder where `keep` asks)."""
    from fastrot.runner import run_scenario

    started = time.perf_counter()
    worker = _worker_name()
    try:
        scenario = campaign.scenario(spec)
        if keep == "all" and folder:
            metrics = run_scenario(scenario, folder, show_progress=False)
        else:
            metrics = fly_metrics(scenario)
            if keep == "failures" and folder and not metrics["passed"]:
                _write_folder(scenario, folder)
    except Exception as error:  # a run never takes its campaign down: its row says why it failed
        return error_row(spec, f"{type(error).__name__}: {error}", worker)
    return make_row(spec, metrics, time.perf_counter() - started, worker)


def fly_metrics(scenario) -> dict:
    """The run's metrics.json, flown without writing anything (no telemetry, no plots)."""
    from fastrot.cosim import simulate
    from fastrot.metrics import compute_metrics

    result = simulate(scenario)
    reference = None
    if scenario.truth_reference and result.status != "interrupted":
        reference = simulate(scenario, fly_on="truth", with_shadows=False)
    return compute_metrics(scenario, result, reference)


def _write_folder(scenario, folder: str) -> None:
    """The full run folder (series, tlog, plots) of a kept run: flown again, to the bit the same."""
    from fastrot.runner import run_scenario

    run_scenario(scenario, folder, show_progress=False)


def _worker_name() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().name)
    except (ImportError, ValueError):
        return f"pid {os.getpid()}"


def _prepare_worker() -> str:
    """Build (or find in the cache) and load every native piece once, before the first task."""
    import fastrot
    from fastrot import fmu
    from fastrot.estimator import Estimator

    path = fmu.build(2)
    for build in (fmu.build_bank, fmu.build_sensor_library, fmu.build_controller_library, fmu.build_loop_library,
                  fmu.build_mavlink_library):
        build()
    Estimator(fmu_path=path).free()  # unpacks and loads the FMU binary in this process
    return fastrot.__version__


def _client(scheduler: str | None, workers: int | None, dashboard: str):
    import dask
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            return Client(scheduler, timeout="60s"), None
        except (OSError, TimeoutError) as error:
            raise CampaignError(f"--scheduler {scheduler}: cannot connect: {error}") from None
    import logging

    # the embedded scheduler retries nothing itself: the client decides (one retry per run)
    dask.config.set({"distributed.scheduler.allowed-failures": 0,
                     # the workers' statistical profiler samples every thread's stack every 10 ms under
                     # the GIL: a cost on every flight, for a dashboard page a campaign does not need
                     "distributed.worker.profile.enabled": False})
    cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1, threads_per_worker=1, processes=True,
                           dashboard_address=dashboard, silence_logs=logging.ERROR)
    return Client(cluster), cluster


def run_campaign(campaign: Campaign, out_dir: str | Path, runs: int, scheduler: str | None = None,
                 workers: int | None = None, keep: str = "failures", dashboard: str = ":8787",
                 log=None) -> Outcome:
    """Fly the runs 0..runs-1 of `campaign` that `out_dir` does not hold yet; return every row."""
    if keep not in KEEP:
        raise CampaignError(f"--keep {keep}: expected one of {', '.join(KEEP)}")
    log = log or (lambda text: print(text, file=sys.stderr, flush=True))
    out_dir = Path(out_dir)
    _claim(out_dir, campaign, runs)
    journal = Journal(out_dir)
    rows = {index: row for index, row in journal.read().items() if index < runs}
    todo = [index for index in range(runs) if index not in rows]
    if rows:
        log(f"{campaign.name}: {len(rows)} of {runs} runs already in {out_dir}; flying the {len(todo)} missing")
    status, reason = "completed", f"{runs} runs flown"
    if todo:
        _prepare_worker()  # build once here, so that the workers find every piece in the cache
        client, cluster = _client(scheduler, workers, dashboard)
        try:
            _check_workers(client)
            log(f"{campaign.name}: {len(todo)} runs on {len(client.scheduler_info()['workers'])} workers; "
                f"dashboard {client.dashboard_link}")
            _fly_all(client, campaign, todo, out_dir, keep, journal, rows, runs, log)
            if keep == "failures":
                _keep_worst(client, campaign, out_dir, rows, log)
        except KeyboardInterrupt as interrupt:
            status = "interrupted"
            reason = (f"interrupted ({str(interrupt) or 'Ctrl-C'}) with {len(rows)} of {runs} runs done; "
                      "the same command flies the rest")
        except OSError as error:  # the journal cannot grow: a full disk, a file-size limit
            status = "write_failed"
            reason = (f"--out {out_dir}: could not append a row to {journal.path.name}: {error.strerror or error}; "
                      f"{len(rows)} of {runs} runs are kept there, and the same command flies the rest")
        finally:
            journal.close()
            client.close()
            if cluster is not None:
                cluster.close()
    if rows:
        try:
            write_parquet(out_dir, rows.values())
        except OSError as error:
            if status == "completed":
                status, reason = "write_failed", f"--out {out_dir}: could not write results.parquet: {error.strerror}"
    return Outcome(rows=rows, runs=runs, status=status, reason=reason)


def _claim(out_dir: Path, campaign: Campaign, runs: int) -> None:
    """campaign.json says which campaign a folder holds; another campaign's folder is refused."""
    if out_dir.exists() and not out_dir.is_dir():
        raise CampaignError(f"--out {out_dir}: exists and is not a folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise CampaignError(f"--out {out_dir}: cannot make the folder: {error.strerror or error}") from None
    stamp = out_dir / "campaign.json"
    declared = {"name": campaign.name, "identity": campaign.identity, "campaign_file": str(campaign.path),
                "scenario": str(campaign.scenario_path), "seed": campaign.seed}
    if stamp.exists():
        try:
            held = json.loads(stamp.read_text())
        except ValueError:
            held = {}
        if held.get("identity") != campaign.identity:
            raise CampaignError(f"--out {out_dir}: holds the results of another campaign "
                                f"({held.get('name', 'unreadable campaign.json')}: other draws, seed or scenario); "
                                "choose another folder")
    from fastrot.runner import provenance

    temporary = out_dir / ".campaign.json.tmp"
    temporary.write_text(json.dumps({**declared, "runs": runs, "provenance": provenance()}, indent=2) + "\n")
    os.replace(temporary, stamp)
    (out_dir / "scenario.toml").write_text(campaign.scenario_text)


def _check_workers(client) -> None:
    """Every worker runs this fastrot (else rows would not be comparable), with its pieces loaded."""
    import fastrot

    versions = client.run(_prepare_worker)
    if not versions:
        raise CampaignError("the scheduler has no workers")
    other = {address: version for address, version in versions.items() if version != fastrot.__version__}
    if other:
        address, version = next(iter(other.items()))
        raise CampaignError(f"worker {address} runs fastrot {version}, this client {fastrot.__version__}")


def _fly_all(client, campaign, todo, out_dir, keep, journal, rows, runs, log) -> None:
    from distributed import as_completed
    from distributed.scheduler import KilledWorker

    def submit(index: int, attempt: int):
        spec = campaign.run(index)
        folder = str(run_folder(out_dir, index)) if keep != "none" else None
        future = client.submit(fly, campaign, spec, folder, keep, key=f"fastrot-run-{campaign.identity}-{index}-{attempt}",
                               pure=False)
        pending[future.key] = (spec, attempt)
        return future

    pending: dict[str, tuple[RunSpec, int]] = {}
    futures = as_completed([submit(index, 1) for index in todo])
    started, last_parquet, passed = time.monotonic(), time.monotonic(), sum(bool(r["passed"]) for r in rows.values())
    done_here = 0
    for future in futures:
        spec, attempt = pending.pop(future.key)
        try:
            row = future.result()
        except KilledWorker as error:
            if attempt == 1:
                futures.add(submit(spec.index, 2))
                continue
            row = error_row(spec, f"its worker died twice: {error}", attempts=attempt)
        except Exception as error:  # noqa: BLE001 - lost connection, cancelled: the run has no row
            row = error_row(spec, f"{type(error).__name__}: {error}", attempts=attempt)
        if row["status"] == "interrupted":  # Ctrl-C reached the worker too: not a result, fly it again
            continue
        row["attempts"] = attempt
        journal.append(row)
        rows[spec.index] = row
        done_here += 1
        passed += bool(row["passed"])
        now = time.monotonic()
        if now - last_parquet >= PARQUET_EVERY_S:
            write_parquet(out_dir, rows.values())
            last_parquet = now
        if done_here % max(1, len(todo) // 20) == 0 or done_here == len(todo):
            rate = done_here / max(now - started, 1e-9)
            left = (len(todo) - done_here) / rate if rate > 0 else math.inf
            log(f"{campaign.name}: {len(rows)}/{runs} runs, {passed} passed, {rate:.2f} runs/s, {left:.0f} s left")


def _keep_worst(client, campaign: Campaign, out_dir: Path, rows: dict, log) -> None:
    """The run folders of the ten worst runs that have none yet (the failures have theirs)."""
    from distributed import wait

    from fastrot.campaign.summary import worst_rows

    missing = [row["index"] for row in worst_rows(rows.values(), WORST_KEPT)
               if not (run_folder(out_dir, row["index"]) / "metrics.json").exists()]
    futures = {index: client.submit(fly, campaign, campaign.run(index), str(run_folder(out_dir, index)), "all",
                                    key=f"fastrot-folder-{campaign.identity}-{index}", pure=False)
               for index in missing}
    wait(list(futures.values()))
    for index, future in futures.items():
        if future.status != "finished" or future.result()["status"] == "error":
            log(f"{campaign.name}: run {index}: its folder was not written "
                f"({future.exception() if future.status != 'finished' else future.result()['status_reason']})")
