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
    "rolling_dive": (
        "measured (seed 11): rotation-transient max 19.0 deg (target 16.7; 26.9 without magLevelFromAccel): the "
        "5 % roll-gyro error at 440 deg/s against the x8.8 gain alone gives 17.0 deg (the seed's 16.7 is the "
        "linearised value at 500 deg/s), and in the roll entry the accelerometer's down, averaged over a "
        "revolution, is still 13 deg off; settled max 3.6 deg (target 3) at 10.25 s into the roll, with the roll "
        "gain still 0.44 % off (calibration tau 5 s; 3.5 s would give 2.2 deg, but that is tuning to the target); "
        "dizziness 5.0 deg (target 2): the 4 g pull-out inside the 10 s window turns 76 deg of pitch through "
        "the uncalibrated -3 % pitch gyro (1.3 deg of it) at 1.4 deg angle of attack, where the "
        "omega x (V,0,0) compensation is 1.9 m/s^2 off"
    ),
    "three_axis": (
        "measured (seed 15): pitch gain -3.8 % and yaw gain +2.9 % off (targets 0.1 % / 0.5 %; -4.2 % and -6.4 % "
        "before the calibration paused on a scattered accelerometer): in the spin at 44 deg angle of attack the "
        "compensated accelerometer is 38 m/s^2 off, its down vectors scatter (mean 0.16-0.28) and the "
        "calibration pauses, so the yaw gain keeps what the entry taught it; the loops turn at 60-70 deg/s, too "
        "slowly for a revolution to fit the 5 s history, and their x1.5 boost and lift-induced compensation "
        "error (4-6 m/s^2, down 23-34 deg wrong) leave the attitude 20-35 deg off, so the proportional feedback "
        "is not the gyro error and the pitch gain wanders; the roll gain (0.008 %) passes"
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


@pytest.mark.parametrize("path", list(cases()))
def test_scenario_meets_its_thresholds(path, tmp_path):
    scenario = load_scenario(path)
    metrics = run_scenario(scenario, tmp_path / scenario.name, show_progress=False)
    failed = [f"{v['metric']} = {v['value']!r} ({v['note']})" for v in metrics["thresholds"] if not v["passed"]]
    assert metrics["status"] == "completed", metrics["status_reason"]
    assert metrics["thresholds"], "a scenario without thresholds checks nothing"
    assert not failed, "; ".join(failed)
    assert metrics["passed"]
