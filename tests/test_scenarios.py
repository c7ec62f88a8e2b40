"""The regression suite: every scenario in scenarios/ is flown as `fastrot run` flies it and must
meet its own thresholds. Scenarios whose targets the estimator does not reach yet are listed in
KNOWN_FAILURES with the measured reason; they are expected to fail (strictly: the day one passes,
the test says so and the entry must go)."""

from pathlib import Path

import pytest

from fastrot.runner import run_scenario
from fastrot.scenario import load_scenario

SCENARIOS = sorted((Path(__file__).resolve().parent.parent / "scenarios").glob("*.toml"))

#: scenario name -> why its thresholds are not met (measured)
KNOWN_FAILURES: dict[str, str] = {}

# Long scenarios stay out of the default run; every feature they use is covered by a short one.
SLOW: set[str] = set()


def cases():
    for path in SCENARIOS:
        marks = []
        if path.stem in KNOWN_FAILURES:
            marks.append(pytest.mark.xfail(reason=KNOWN_FAILURES[path.stem], strict=True))
        if path.stem in SLOW:
            marks.append(pytest.mark.slow)
        yield pytest.param(path, id=path.stem, marks=marks)


def assert_meets_thresholds(metrics: dict) -> None:
    failed = [f"{v['metric']} = {v['value']!r} ({v['note']})" for v in metrics["thresholds"] if not v["passed"]]
    assert metrics["status"] == "completed", metrics["status_reason"]
    assert metrics["thresholds"], "a scenario without thresholds checks nothing"
    assert not failed, "; ".join(failed)
    assert metrics["passed"]


@pytest.mark.parametrize("path", list(cases()))
def test_scenario_meets_its_thresholds(path, tmp_path):
    scenario = load_scenario(path)
    assert_meets_thresholds(run_scenario(scenario, tmp_path / scenario.name, show_progress=False))


# The flagship's targets are not a property of its seed: the same flight with other sensor-noise and
# bias-walk draws must meet them too (measured: settled max 1.46-1.70 deg on seeds 1-8, against the
# scenario's seed 11 at 1.78 deg; with Eq. 7's constant rate 4 of these 8 seeds failed).
@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5, 6, 7, 8])
def test_flagship_meets_its_thresholds_on_other_seeds(seed, tmp_path):
    scenario = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "rolling_dive.toml", seed=seed)
    assert scenario.seed == seed
    assert_meets_thresholds(run_scenario(scenario, tmp_path / scenario.name, show_progress=False, report=False))


# three_axis's per-phase targets on other draws of the sensors' noise and bias walks (slow: 5 s a
# flight). Seeds 6 and 8 missed the spin's yaw target while Eq. 7 integrated at a constant rate: the
# GPS reference's velocity noise, read through the unlevelled magnetometer's heading, made a . delta
# wander by 0.037 % RMS, and it ended +0.06 and +0.07 % off, which the yaw gain takes divided by
# a_z = 0.54 (0.149 and 0.103 %). Averaging once a direction is measured long enough (calibrate_gains,
# SETTLED_DECAY): within 0.054 % on seeds 0-8.


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(9))
def test_three_axis_meets_its_thresholds_on_other_seeds(seed, tmp_path):
    scenario = load_scenario(Path(__file__).resolve().parent.parent / "scenarios" / "three_axis.toml", seed=seed)
    assert_meets_thresholds(run_scenario(scenario, tmp_path / scenario.name, show_progress=False, report=False))
