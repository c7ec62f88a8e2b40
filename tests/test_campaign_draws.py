"""Campaign draws: each distribution's sample moments and bounds, per-component draws, the envelopes,
seeds that depend on the campaign seed and run index alone, and bad draws refused in one line."""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import truncnorm

from fastrot.campaign.draws import ENVELOPES, Draw, draw_run, run_seed
from fastrot.campaign.plan import load_campaign, toml_value
from fastrot.cli import main
from fastrot.scenario import ScenarioError

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = 20000


def samples(spec) -> np.ndarray:
    generator = np.random.default_rng(12345)
    draw = Draw("k", spec)
    return np.array([draw.sample(generator) for _ in range(SAMPLES)])


def within_standard_errors(values: np.ndarray, mean: float, std: float, errors: float = 4.5) -> bool:
    return abs(values.mean() - mean) <= errors * std / math.sqrt(values.size)


def test_uniform_moments_and_bounds():
    values = samples({"uniform": [-3.0, 3.0]})
    assert values.min() >= -3.0 and values.max() <= 3.0
    assert within_standard_errors(values, 0.0, 6 / math.sqrt(12))
    assert values.std() == pytest.approx(6 / math.sqrt(12), rel=0.03)


def test_normal_moments():
    values = samples({"normal": [2.0, 0.5]})
    assert within_standard_errors(values, 2.0, 0.5)
    assert values.std() == pytest.approx(0.5, rel=0.03)


def test_truncated_normal_moments_and_bounds():
    values = samples({"truncnormal": [0.0, 1.0, -0.5, 2.0]})
    assert values.min() >= -0.5 and values.max() <= 2.0
    expected = truncnorm(-0.5, 2.0)
    assert within_standard_errors(values, expected.mean(), expected.std())
    assert values.std() == pytest.approx(expected.std(), rel=0.03)


def test_log_uniform_moments_and_bounds():
    values = samples({"loguniform": [1e-3, 1e-1]})
    assert values.min() >= 1e-3 and values.max() <= 1e-1
    logs = np.log(values)
    width = math.log(100.0)
    assert within_standard_errors(logs, math.log(1e-2), width / math.sqrt(12))


def test_choice_frequencies_follow_the_weights():
    values = samples({"choice": [-1.0, 1.0], "weights": [1, 3]})
    assert set(values) == {-1.0, 1.0}
    share = np.mean(values == 1.0)
    assert abs(share - 0.75) <= 4.5 * math.sqrt(0.75 * 0.25 / SAMPLES)


def test_choice_of_vectors_returns_whole_vectors():
    draw = Draw("phases.roll.stick", {"choice": [[0.85, -0.194, 0.0], [-0.85, -0.194, 0.0]]})
    generator = np.random.default_rng(0)
    seen = {tuple(draw.sample(generator)) for _ in range(50)}
    assert seen == {(0.85, -0.194, 0.0), (-0.85, -0.194, 0.0)}


def test_shape_draws_each_component_on_its_own_and_fixes_the_diagonal():
    draw = Draw("m", {"uniform": [-2.0, 2.0], "shape": [3, 3], "diagonal": 0.0})
    generator = np.random.default_rng(3)
    matrices = np.array([draw.sample(generator) for _ in range(3000)])
    assert matrices.shape == (3000, 3, 3)
    assert np.all(matrices[:, np.arange(3), np.arange(3)] == 0.0)
    off = matrices[:, ~np.eye(3, dtype=bool)]
    assert off.min() >= -2.0 and off.max() <= 2.0
    correlation = np.corrcoef(off.T)
    assert np.max(np.abs(correlation - np.eye(6))) < 0.1  # independent components


def test_per_component_arrays_mix_distributions_and_constants():
    draw = Draw("v", [{"choice": [1.0, -1.0]}, -0.194, {"uniform": [0.0, 1.0]}])
    generator = np.random.default_rng(1)
    values = np.array([draw.sample(generator) for _ in range(200)])
    assert set(values[:, 0]) == {1.0, -1.0}
    assert np.all(values[:, 1] == -0.194)
    assert 0.0 <= values[:, 2].min() and values[:, 2].max() <= 1.0


def test_a_run_depends_on_the_campaign_seed_index_and_key_alone():
    a = [Draw("x", {"uniform": [0.0, 1.0]}), Draw("y", {"normal": [0.0, 1.0]})]
    b = [Draw("y", {"normal": [0.0, 1.0]}), Draw("z", {"uniform": [5.0, 6.0]})]  # other keys, other order
    forward = [draw_run(a, 7, i) for i in range(10)]
    backward = [draw_run(a, 7, i) for i in reversed(range(10))][::-1]
    assert forward == backward
    assert all(draw_run(b, 7, i)["y"] == forward[i]["y"] for i in range(10))
    assert draw_run(a, 8, 0) != forward[0]
    assert [run_seed(7, i) for i in range(5)] == [run_seed(7, i) for i in range(5)]
    assert len({run_seed(7, i) for i in range(100)}) == 100
    assert all(0 <= run_seed(7, i) < 2**31 for i in range(100))


def test_same_takes_the_value_drawn_for_another_key():
    draws = [Draw("turntable.board_roll_deg", {"uniform": [-2.0, 2.0]}),
             Draw("sensors.power_up_roll_deg", {"same": "turntable.board_roll_deg"})]
    for index in range(5):
        values = draw_run(draws, 1, index)
        assert values["sensors.power_up_roll_deg"] == values["turntable.board_roll_deg"]


def test_toml_values_read_back_exactly():
    generator = np.random.default_rng(9)
    for value in [generator.normal() * 10.0 ** generator.integers(-8, 8) for _ in range(200)]:
        assert tomllib.loads(f"v = {toml_value(float(value))}")["v"] == float(value)
    matrix = generator.uniform(-2, 2, (3, 3)).tolist()
    assert tomllib.loads(f"v = {toml_value(matrix)}")["v"] == matrix


def test_the_envelopes_are_the_datasheet_limits():
    mpu = ENVELOPES["mpu6000"]
    generator = np.random.default_rng(5)
    scale = np.array([Draw("s", mpu["sensors.gyro_scale_pct"]).sample(generator) for _ in range(2000)])
    assert scale.min() >= -3.0 and scale.max() <= 3.0 and scale.max() > 2.9
    cross = np.array([Draw("c", mpu["sensors.gyro_cross_axis_pct"]).sample(generator) for _ in range(2000)])
    assert np.abs(cross).max() <= 2.0 and np.all(cross[:, np.arange(3), np.arange(3)] == 0.0)
    tilt = Draw("t", ENVELOPES["power_up_tilt"]["sensors.power_up_roll_deg"]).distributions()[0][1]
    assert tilt.bounds == (-2.0, 2.0)


@pytest.mark.parametrize("spec, words", [
    ({"uniform": [3.0, 1.0]}, "low < high"),
    ({"uniform": [0.0]}, "[low, high]"),
    ({"normal": [0.0, -1.0]}, "std > 0"),
    ({"loguniform": [0.0, 1.0]}, "0 < low"),
    ({"truncnormal": [0.0, 1.0, 2.0, 1.0]}, "low < high"),
    ({"choice": [1, 2], "weights": [1]}, "weights"),
    ({"gaussian": [0.0, 1.0]}, "exactly one of"),
    ({"uniform": [0.0, 1.0], "shape": [3, 0]}, "shape"),
    ({"same": "nowhere"}, "names no drawn key"),
])
def test_a_bad_distribution_is_one_line_naming_the_file_and_key(tmp_path, capsys, spec, words):
    value = _inline(spec)
    path = tmp_path / "bad.toml"
    path.write_text(f'[campaign]\nscenario = "{ROOT / "scenarios" / "hand_launch.toml"}"\nruns = 2\n'
                    f'[campaign.draws]\n"sensors.power_up_roll_deg" = {value}\n')
    with pytest.raises(ScenarioError):
        load_campaign(path)
    assert main(["campaign", str(path), "--out", str(tmp_path / "out")]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1
    assert str(path) in error and "sensors.power_up_roll_deg" in error and words in error
    assert not (tmp_path / "out").exists()


def _inline(spec: dict) -> str:
    return "{ " + ", ".join(f"{key} = {toml_value(value)}" for key, value in spec.items()) + " }"


def test_a_drawn_key_the_scenario_does_not_read_is_refused_before_any_flight(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(f'[campaign]\nscenario = "{ROOT / "scenarios" / "hand_launch.toml"}"\n'
                    '[campaign.draws]\n"sensors.gyro_scael_pct" = { uniform = [0.0, 1.0] }\n')
    with pytest.raises(ScenarioError, match="gyro_scael_pct"):
        load_campaign(path)
    path.write_text(f'[campaign]\nscenario = "{ROOT / "scenarios" / "hand_launch.toml"}"\n'
                    '[campaign.draws]\n"phases.nope.duration_s" = { uniform = [1.0, 2.0] }\n')
    with pytest.raises(ScenarioError, match="no entry 'nope'"):
        load_campaign(path)


def test_every_shipped_campaign_loads_and_draws_the_envelope():
    files = sorted((ROOT / "campaigns").glob("*.toml"))
    assert len(files) >= 7
    for path in files:
        campaign = load_campaign(path)
        keys = {draw.key for draw in campaign.draws}
        assert {"sensors.gyro_scale_pct", "sensors.gyro_cross_axis_pct", "sensors.accel_scale_pct",
                "sensors.accel_cross_axis_pct"} <= keys, path
        assert any(t.label == "pass_rate_min" and t.limit == 0.95 for t in campaign.thresholds), path
        assert campaign.runs and campaign.runs >= 100


@pytest.mark.parametrize("options, words", [
    (["--runs", "0"], "--runs 0: must be at least 1"),
    (["--workers", "0"], "--workers 0: must be at least 1"),
    (["--out", "/dev/null"], "exists and is not a folder"),
])
def test_campaign_options_it_cannot_use_are_one_line_and_status_2(tmp_path, capsys, options, words):
    path = tmp_path / "c.toml"
    path.write_text(f'[campaign]\nscenario = "{ROOT / "scenarios" / "hand_launch.toml"}"\nruns = 2\n'
                    '[campaign.draws]\n"sensors.power_up_roll_deg" = { uniform = [-1.0, 1.0] }\n')
    arguments = ["campaign", str(path), *options]
    if "--out" not in options:
        arguments += ["--out", str(tmp_path / "out")]
    assert main(arguments) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and words in error
