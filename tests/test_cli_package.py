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
