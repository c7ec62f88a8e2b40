"""The regression suite: every scenario in scenarios/ is flown as `fastrot run` flies it and must
meet its own thresholds. Scenarios whose targets the estimator does not reach yet are listed in
KNOWN_FAILURES with the measured reason; they are expected to fail (strictly: the day one passes,
the test says so and the entry must go)."""

from pathlib import Path

import pytest

from fastrot.runner import run_scenario
from fastrot.scenario import load_scenario

SCENARIOS = sorted((Path(__file__).resolve().parent.parent / "scenarios").glob("*.toml"))

#: scenario name -> why its thresholds are not met (measured; see the issue notes)
KNOWN_FAILURES: dict[str, str] = {
    "three_axis": (
        "measured (seed 15): all three gains end calibrated (roll 0.00 %, pitch 0.04 %, yaw 0.13 %; seeds 0-4 "
        "within 0.04, 0.07 and 0.21 %), but the yaw gain at the end of the spin is 1.0 % off (seeds 0-4: "
        "0.9-1.2 %), not 0.1 %: the spin turns about an axis 43 deg from body z, and a rotation about n measures "
        "only a . delta (a = n o n), one equation for the roll and the yaw gain, which Eq. 7 drives to zero "
        "(roll +1.3 %, yaw -1.0 %); the later roll pins both. Flown roll first and entered at the same height, "
        "the spin leaves the yaw gain 0.44 % off and its entry pushes the calibrated roll gain to +0.40 %"
    ),
}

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
