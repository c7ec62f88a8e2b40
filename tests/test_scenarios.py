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
        "measured (seed 15): the roll gain calibrates (0.01 %), the yaw and pitch gains do not: the yaw gain ends "
        "1.9 % off: in the spin the estimate keeps a steady ~4 deg attitude error its references do not see, and "
        "the feedback P settles at the gyro error minus Omega x theta (measured to 0.02 rad/s), so a 1 deg reference "
        "bias reads as 1.7 % of gyro error to Eq. 7; the along-axis part of P alone gives one equation for two gains "
        "(z 0.79 %, measured); the shadow no_gps_aiding ends it at 0.08 %; the pitch gain after the loops is 0.53 % off and wanders (about +-1 % over "
        "the five rounds), because the loops turn at 60-70 deg/s with a x1.5 boost and lift-induced compensation "
        "errors (omega x (V,0,0) with V off body x; with the true air velocity vector the residual is 0.2 m/s^2). "
        "On seeds 0-4 the final pitch gain is 0.40-0.50 % off and the yaw gain 1.61-2.04 %"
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
