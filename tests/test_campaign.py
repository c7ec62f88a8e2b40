"""Campaigns on real Dask: an embedded LocalCluster, a `dask scheduler` with two `dask worker`
processes on localhost, and `fastrot run` flying each printed reproduction line. The rows must be
the same three ways; a killed client or a killed worker loses and duplicates no row."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from fastrot.campaign import load_campaign, run_campaign, summarise, write_summary
from fastrot.campaign.results import Journal, comparable, make_row
from fastrot.cli import main

ROOT = Path(__file__).resolve().parent.parent
RUNS = 12


def write_campaign(folder: Path, runs: int = RUNS) -> Path:
    """hand_launch (30 s of flight) with the MPU-6000 envelope, power-up tilt and the launch drawn."""
    path = folder / "short.toml"
    path.write_text(f"""
[campaign]
scenario = "{ROOT / 'scenarios' / 'hand_launch.toml'}"
name = "short"
seed = 3
runs = {runs}
envelope = ["mpu6000", "power_up_tilt"]
[campaign.draws]
"glider.initial.airspeed_mps" = {{ uniform = [8.0, 10.0] }}
"glider.initial.heading_deg" = {{ uniform = [0.0, 360.0] }}
[campaign.thresholds]
pass_rate_min = 0.5
percentile_of_thresholds = 95
""")
    return path


def one_draw_campaign(folder: Path, scenario: str, draw: str, runs: int) -> Path:
    """A campaign file over a shipped scenario with one line of draws."""
    path = folder / "one.toml"
    path.write_text(f'[campaign]\nscenario = "{ROOT / "scenarios" / f"{scenario}.toml"}"\nruns = {runs}\n'
                    f"[campaign.draws]\n{draw}\n")
    return path


def by_index(rows) -> dict[int, dict]:
    return {row["index"]: comparable(row) for row in (rows.values() if isinstance(rows, dict) else rows)}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The 12 runs on the embedded LocalCluster (two worker processes)."""
    folder = tmp_path_factory.mktemp("campaign")
    campaign = load_campaign(write_campaign(folder))
    outcome = run_campaign(campaign, folder / "local", RUNS, workers=2, keep="none", dashboard=":0")
    assert outcome.status == "completed"
    return campaign, folder, outcome


class DaskCluster:
    """`dask scheduler` and `dask worker --nworkers N` as processes of their own, on loopback."""

    def __init__(self, folder: Path, workers: int = 2, allowed_failures: int = 3) -> None:
        self.file = folder / "scheduler.json"
        environment = {**os.environ, "DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES": str(allowed_failures)}
        self.processes = [subprocess.Popen(
            ["dask", "scheduler", "--host", "127.0.0.1", "--port", "0", "--dashboard-address", ":0",
             "--scheduler-file", str(self.file)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True, env=environment)]
        deadline = time.monotonic() + 120
        while not self.file.exists() and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(0.3)  # the file is written whole, but give the scheduler its first tick
        self.address = json.loads(self.file.read_text())["address"]
        self.processes.append(subprocess.Popen(
            ["dask", "worker", self.address, "--nworkers", str(workers), "--nthreads", "1", "--no-dashboard",
             "--host", "127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            start_new_session=True, env=environment))
        from distributed import Client

        # generous: on a loaded 2-core machine a new scheduler has taken over 30 s to answer
        self.client = Client(self.address, timeout="120s")
        self.client.wait_for_workers(workers, timeout=180)

    def worker_pids(self) -> dict[str, int]:
        return self.client.run(os.getpid)

    def close(self) -> None:
        self.client.close()
        for process in reversed(self.processes):
            try:
                os.killpg(process.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            process.wait(timeout=30)


@pytest.fixture
def cluster(tmp_path):
    cluster = DaskCluster(tmp_path)
    yield cluster
    cluster.close()


def test_a_dask_cluster_single_runs_and_the_local_cluster_give_the_same_rows(reference, cluster, tmp_path):
    campaign, folder, local = reference
    remote = run_campaign(campaign, tmp_path / "remote", RUNS, scheduler=cluster.address, keep="none")
    assert by_index(remote.rows) == by_index(local.rows)
    workers = {row["worker"] for row in remote.rows.values()}
    assert len(workers) == 2  # both workers flew
    # every printed reproduction line, flown alone by `fastrot run`, gives its row
    summary = summarise(local.rows.values(), campaign)
    text = write_summary(folder / "local", campaign, summary, local).read_text()
    worst = {row["index"] for row in summary["worst"]}
    assert len(worst) == 10
    for index in range(RUNS):
        spec = campaign.run(index)
        line = campaign.reproduction(spec)
        assert text.count(f"`{line}`") == (2 if index in worst else 1)  # every run, and the ten worst again
        words = shlex.split(line)
        assert words[:2] == ["fastrot", "run"]
        out = tmp_path / f"single-{index}"
        main(words[1:] + ["--out", str(out)])
        metrics = json.loads((out / "metrics.json").read_text())
        alone = comparable(make_row(spec, metrics, 0.0, ""))
        assert alone == by_index(local.rows)[index], f"run {index} differs flown alone"


def test_results_summary_and_plots(reference):
    campaign, folder, local = reference
    table = pq.read_table(folder / "local" / "results.parquet")
    assert table.num_rows == RUNS
    columns = set(table.column_names)
    assert {"index", "seed", "status", "passed", "worst_ratio", "param.sensors.gyro_scale_pct[2]",
            "param.sensors.gyro_cross_axis_pct[0][1]", "param.glider.initial.airspeed_mps",
            "metric.attitude_error_deg.max"} <= columns
    assert any(name.startswith("verdict.") for name in columns)
    assert table.column("index").to_pylist() == list(range(RUNS))
    summary = summarise(local.rows.values(), campaign)
    write_summary(folder / "local", campaign, summary, local)
    text = (folder / "local" / "summary.md").read_text()
    assert "Pass rate" in text and "95 % Wilson interval" in text and "p95" in text
    assert "fastrot run" in text and "What explains the failures" in text
    assert (folder / "local" / "cdfs.png").stat().st_size > 10_000
    assert summary["passed"] == sum(row["passed"] for row in local.rows.values())


def start_campaign(campaign, out: Path, options: list[str], rows: int):
    """`fastrot campaign` as a process of its own (its own session, so that it can be killed whole),
    returned once its journal holds `rows` finished runs."""
    command = [sys.executable, "-m", "fastrot.cli", "campaign", str(campaign.path), "--out", str(out),
               "--keep", "none", *options]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    journal = out / "rows.jsonl"
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline and process.poll() is None:
        if journal.exists() and journal.read_bytes().count(b"\n") >= rows:
            break
        time.sleep(0.05)
    assert process.poll() is None, process.stderr.read().decode()
    return process, command


def journal_lines(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]


def test_killing_the_client_halfway_loses_and_duplicates_nothing(reference, tmp_path):
    campaign, _, local = reference
    out = tmp_path / "resumed"
    process, command = start_campaign(campaign, out, ["--workers", "2", "--dashboard-address", ":0"], rows=4)
    os.killpg(process.pid, signal.SIGKILL)  # the client and its cluster, at once
    process.wait()
    done = len(Journal(out).read())
    assert 4 <= done < RUNS
    finished = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert finished.returncode in (0, 1), finished.stderr
    assert f"{done} of {RUNS} runs already in" in finished.stderr
    lines = journal_lines(out)
    assert sorted(row["index"] for row in lines) == list(range(RUNS))  # none lost, none twice
    assert by_index(lines) == by_index(local.rows)


def test_killing_a_worker_halfway_loses_and_duplicates_nothing(reference, cluster, tmp_path):
    campaign, _, local = reference
    out = tmp_path / "killed"
    process, _ = start_campaign(campaign, out, ["--scheduler", cluster.address], rows=3)
    victim = next(iter(cluster.worker_pids().values()))
    os.kill(victim, signal.SIGKILL)  # mid-flight: both workers are busy until the last runs
    _, errors = process.communicate(timeout=600)
    assert process.returncode in (0, 1), errors.decode()
    lines = journal_lines(out)
    assert sorted(row["index"] for row in lines) == list(range(RUNS))
    assert by_index(lines) == by_index(local.rows)


def test_a_run_that_fails_inside_its_task_is_a_row_that_says_why(tmp_path):
    path = one_draw_campaign(tmp_path, "hand_launch", '"controller.roll_gain" = { uniform = [1.0, 2.0] }', runs=2)
    campaign = load_campaign(path)
    outcome = run_campaign(campaign, tmp_path / "out", 2, workers=1, keep="none", dashboard=":0")
    assert [row["status"] for row in outcome.rows.values()] == ["error", "error"]
    assert all("roll_gain" in row["status_reason"] for row in outcome.rows.values())


def test_a_folder_of_another_campaign_is_refused(reference, tmp_path, capsys):
    campaign, folder, _ = reference
    other = write_campaign(tmp_path, runs=2)
    other.write_text(other.read_text().replace("seed = 3", "seed = 4"))
    assert main(["campaign", str(other), "--out", str(folder / "local")]) == 2
    error = capsys.readouterr().err
    assert "holds the results of another campaign" in error and len(error.strip().splitlines()) == 1


def test_a_run_whose_worker_dies_twice_is_an_error_row_with_the_reason(tmp_path):
    """The scheduler retries nothing here (allowed-failures 0): the client flies the run once more,
    and records the second death."""
    cluster = DaskCluster(tmp_path, workers=1, allowed_failures=0)
    try:
        path = one_draw_campaign(tmp_path, "rolling_dive", '"glider.initial.heading_deg" = { uniform = [0.0, 360.0] }',
                                 runs=1)
        out = tmp_path / "out"
        command = [sys.executable, "-m", "fastrot.cli", "campaign", str(path), "--out", str(out),
                   "--scheduler", cluster.address, "--keep", "none"]
        process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, start_new_session=True)
        killed = []
        deadline = time.monotonic() + 240
        while len(killed) < 2 and time.monotonic() < deadline and process.poll() is None:
            busy = [address for address, keys in cluster.client.processing().items()
                    if any(str(key).startswith("fastrot-run-") for key in keys)]
            if busy:
                time.sleep(0.3)  # well into the flight
                pid = cluster.client.run(os.getpid, workers=busy)[busy[0]]
                if pid not in killed:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
            time.sleep(0.05)
        output, errors = process.communicate(timeout=300)
        assert len(killed) == 2, errors.decode()
        rows = journal_lines(out)
        assert len(rows) == 1 and rows[0]["status"] == "error" and rows[0]["attempts"] == 2
        assert "its worker died twice" in rows[0]["status_reason"]
        assert process.returncode == 1  # the campaign (every run must pass) failed
    finally:
        cluster.close()


def test_the_suite_flies_a_campaign_file_beside_scenarios(tmp_path, capsys):
    path = write_campaign(tmp_path, runs=4)
    status = main(["suite", str(path), str(ROOT / "scenarios" / "hand_launch.toml"), "--out", str(tmp_path / "suite")])
    output = capsys.readouterr().out
    assert "hand_launch" in output and "short" in output and "4 runs" in output
    rows = Journal(tmp_path / "suite" / "short").read()
    assert sorted(rows) == [0, 1, 2, 3]
    # --keep failures (the default): the failures' folders, written by their tasks, and the ten worst
    # (here all four) after the last run; each folder's metrics are its row's
    campaign = load_campaign(path)
    for index, row in rows.items():
        metrics = json.loads((tmp_path / "suite" / "short" / "runs" / f"run-{index:05d}" / "metrics.json").read_text())
        assert comparable(make_row(campaign.run(index), metrics, 0.0, "")) == comparable(row)
    campaign_passed = sum(row["passed"] for row in rows.values()) >= 2  # its pass_rate_min is 0.5
    assert output.strip().splitlines()[-1] == f"{1 + campaign_passed} passed, {1 - campaign_passed} failed"
    assert status == (0 if campaign_passed else 1)
