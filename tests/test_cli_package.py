"""The command line as an installed user meets it: shipped scenarios by name, `fastrot list`,
`python -m fastrot`, `--version`, `--no-plots`, and the provenance every metrics.json records."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import pytest

from fastrot.catalog import resolve, shipped
from fastrot.cli import main
from fastrot.scenario import ScenarioError


def test_the_shipped_scenarios_and_campaigns_are_found_by_name(capsys):
    names = {path.stem for path in shipped("scenarios")}
    assert {"rolling_dive", "spinning_dive", "three_axis", "seed_dizzy"} <= names
    assert resolve("rolling_dive").name == "rolling_dive.toml"
    assert resolve("rolling_dive_envelope", "campaigns").name == "rolling_dive_envelope.toml"
    assert main(["list"]) == 0
    listed = capsys.readouterr().out
    assert "rolling_dive " in listed and "three_axis_envelope" in listed and "Flagship" in listed
    with pytest.raises(ScenarioError, match="no shipped scenario of that name"):
        resolve("no_such_scenario")


def test_python_dash_m_fastrot_prints_the_versions_that_matter():
    printed = subprocess.run([sys.executable, "-m", "fastrot", "--version"], capture_output=True, text=True,
                             timeout=120, check=True).stdout
    assert printed.startswith("fastrot ") and "jsbsim" in printed and "fmpy" in printed and "numpy" in printed


def test_a_run_by_name_without_plots_records_its_provenance(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "hand_launch", "--out", str(out), "--no-plots"]) == 0
    assert not list(out.glob("*.png")) and not (out / "summary.md").exists()
    provenance = json.loads((out / "metrics.json").read_text())["provenance"]
    assert provenance["plant_stepping"] in ("C", "Python")
    assert provenance["jsbsim"] and provenance["fmpy"] and provenance["numpy"]
    fmu = Path(provenance["estimator_fmu"])
    assert hashlib.sha256(fmu.read_bytes()).hexdigest() == provenance["estimator_fmu_sha256"]


def test_a_used_out_folder_is_refused_unless_forced_and_then_holds_only_the_new_run(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "reference_timeseries.npz").write_bytes(b"an earlier run's")
    assert main(["run", "hand_launch", "--out", str(out), "--no-plots"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "not empty" in error and "--force" in error
    assert (out / "reference_timeseries.npz").read_bytes() == b"an earlier run's"  # refused: nothing touched
    assert main(["run", "hand_launch", "--out", str(out), "--no-plots", "--force"]) == 0
    assert not (out / "reference_timeseries.npz").exists()  # hand_launch flies no reference
    assert sorted(path.name for path in out.iterdir()) == ["metrics.json", "scenario.toml", "sensors.csv",
                                                           "telemetry.tlog", "timeseries.npz"]


def test_a_second_run_into_a_folder_being_written_is_refused(tmp_path):
    from fastrot.runner import UsageError, claim_folder

    out = tmp_path / "run"
    held = claim_folder(out, clear=False)
    try:
        second = subprocess.run([sys.executable, "-m", "fastrot", "run", "hand_launch", "--out", str(out), "--force"],
                                capture_output=True, text=True, timeout=300)
        assert second.returncode == 2
        assert "another fastrot run is writing this folder" in second.stderr
        with pytest.raises(UsageError, match="another fastrot run"):
            claim_folder(out, clear=True)
    finally:
        held.close()
    assert claim_folder(out, clear=False)  # free again once the first lets go


def test_a_run_folder_that_cannot_be_written_whole_says_so_in_one_line_and_keeps_what_it_holds(tmp_path):
    """A file-size limit (as a full disk would) stops timeseries.npz: one line, exit 1, no half file,
    and a metrics.json that says what is missing."""
    import resource

    out = tmp_path / "run"
    limit = 4 * 1024 * 1024  # above the recorder's tables, below hand_launch's 13 MB of series

    def limited() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    completed = subprocess.run([sys.executable, "-m", "fastrot", "run", "hand_launch", "--out", str(out)],
                               capture_output=True, text=True, timeout=300, preexec_fn=limited)
    assert completed.returncode == 1
    error = completed.stderr.strip()
    assert len(error.splitlines()) == 1 and "could not write timeseries.npz" in error and "Traceback" not in error
    assert not (out / "timeseries.npz").exists() and not list(out.glob(".*.partial"))
    status = json.loads((out / "metrics.json").read_text())
    assert status["status"] == "write_failed" and status["flight_status"] == "completed" and not status["passed"]


def _one_line_status_2(arguments, capsys, words):
    assert main(arguments) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and words in error, error


@pytest.mark.parametrize("url, words", [
    ("udpout:no-such-host.invalid:14550", "no-such-host.invalid"),
    ("", "an empty URL"),
])
def test_a_live_link_that_cannot_open_is_one_line_before_the_flight(tmp_path, capsys, url, words):
    _one_line_status_2(["run", "hand_launch", "--out", str(tmp_path / "run"), "--mavlink", url], capsys, words)
    assert not (tmp_path / "run" / "timeseries.npz").exists()


def test_a_udpin_port_in_use_is_one_line(tmp_path, capsys):
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        _one_line_status_2(["run", "hand_launch", "--out", str(tmp_path / "run"), "--mavlink",
                            f"udpin:127.0.0.1:{port}"], capsys, "in use")


@pytest.mark.parametrize("out", ["/dev/null", "/proc/fastrot/run", "FILE/under"])
def test_an_out_folder_that_cannot_be_one_is_one_line(tmp_path, capsys, out):
    (tmp_path / "FILE").write_text("a file")
    out = out.replace("FILE", str(tmp_path / "FILE"))
    _one_line_status_2(["run", "hand_launch", "--out", out], capsys, "--out")


def test_a_junit_path_that_cannot_be_written_is_refused_before_the_suite(tmp_path, capsys):
    _one_line_status_2(["suite", "hand_launch", "--out", str(tmp_path / "s"), "--junit", str(tmp_path)], capsys,
                       "--junit")
    assert not (tmp_path / "s").exists()  # nothing flew


@pytest.mark.parametrize("damage", ["truncated", "no est_q"])
def test_replaying_a_damaged_run_folder_is_one_line(tmp_path, capsys, damage):
    import numpy as np

    out = tmp_path / "run"
    assert main(["run", "hand_launch", "--out", str(out), "--no-plots"]) == 0
    capsys.readouterr()
    npz = out / "timeseries.npz"
    if damage == "truncated":
        npz.write_bytes(npz.read_bytes()[:5000])
    else:
        with np.load(npz) as archive:
            kept = {key: archive[key] for key in archive.files if key != "est_q"}
        np.savez(npz, **kept)
    _one_line_status_2(["replay", str(out), "--mavlink", "udpout:127.0.0.1:14551"], capsys, "replay")


@pytest.mark.parametrize("output", ["/dev/full", "/proc/fastrot/DcmEstimator.fmu"])
def test_an_fmu_that_cannot_be_written_where_asked_is_one_line(capsys, output):
    assert main(["fmu", "build", "--output", output]) == 1
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and "cannot write the FMU there" in error, error
