"""The stabilization controller: configuration errors, the recovery's stages, and flights of the glider."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fastrot.controller import DEFAULT_CONFIG, Controller
from fastrot.cosim import simulate
from fastrot.scenario import load_scenario


def attitude(roll_deg: float, pitch_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """Body -> NED rotation of aerospace ZYX Euler angles."""
    roll, pitch, yaw = np.radians([roll_deg, pitch_deg, yaw_deg])
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    return np.array(
        [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ]
    )


NO_STICK = (0.0, 0.0, 0.0)


# ----------------------------------------------------------------------------------------------
# configuration and input errors


@pytest.mark.parametrize(
    "config, message",
    [
        ({"roll_gain": 1.0}, "unknown controller key.*'roll_gain'"),
        ({"roll_kp": "strong"}, "'roll_kp' must be a finite number"),
        ({"roll_kp": True}, "'roll_kp' must be a finite number"),
        ({"pitch_kd": float("nan")}, "'pitch_kd' must be a finite number"),
        ({"roll_kd": -0.1}, "'roll_kd' must be >= 0"),
        ({"reference_airspeed": 0.0}, "'reference_airspeed' must be > 0"),
        ({"min_gain_scale": 3.0, "max_gain_scale": 2.0}, "'min_gain_scale'.*exceeds"),
        ({"max_load_factor": 1.0}, "'max_load_factor' must exceed 1 g"),
    ],
)
def test_bad_config_is_a_clear_error(config, message):
    with pytest.raises(ValueError, match=message):
        Controller(config)


def test_every_documented_key_is_accepted():
    controller = Controller(dict(DEFAULT_CONFIG))
    assert controller.config == DEFAULT_CONFIG


def test_unknown_mode_and_wrong_shapes_are_errors():
    controller = Controller()
    with pytest.raises(ValueError, match="mode must be one of"):
        controller.update(0.0, "autoland", np.eye(3), np.zeros(3), 20.0, NO_STICK)
    with pytest.raises(ValueError, match="3x3 dcm"):
        controller.update(0.0, "stabilize", np.eye(4), np.zeros(3), 20.0, NO_STICK)
    controller.update(1.0, "stabilize", np.eye(3), np.zeros(3), 20.0, NO_STICK)
    with pytest.raises(ValueError, match="time went backwards"):
        controller.update(0.5, "stabilize", np.eye(3), np.zeros(3), 20.0, NO_STICK)


# ----------------------------------------------------------------------------------------------
# control laws on given states (no plant)


def test_manual_passes_the_stick_through():
    assert Controller().update(0.0, "manual", np.eye(3), np.zeros(3), 20.0, (1.0, -0.25, 0.5)) == (1.0, -0.25, 0.5)


def test_stabilize_rolls_against_a_bank_and_pitches_against_a_nose_down_attitude():
    aileron, elevator, _ = Controller().update(0.0, "stabilize", attitude(30.0, -10.0), np.zeros(3), 20.0, NO_STICK)
    assert aileron < 0.0  # banked right -> roll left
    assert elevator > 0.0  # nose down -> nose up


def test_stabilize_acts_hardest_when_nearly_inverted():
    # rmat[6] (sine of the bank) would fade out near 180 deg; the bank angle grows instead
    controller = Controller({"roll_kp": 0.1})
    aileron_at_90, _, _ = controller.update(0.0, "stabilize", attitude(90.0, 0.0), np.zeros(3), 20.0, NO_STICK)
    aileron_at_170, _, _ = controller.update(0.0, "stabilize", attitude(170.0, 0.0), np.zeros(3), 20.0, NO_STICK)
    assert aileron_at_170 < aileron_at_90 < 0.0


@pytest.mark.parametrize("flown, expected", [(-0.194, -0.194), (1.0, DEFAULT_CONFIG["elevator_trim"])])
def test_recovery_starts_from_the_elevator_flown_or_the_trim_if_that_was_further_up(flown, expected):
    # from a zero-lift dive (-0.194) a step to the glide trim would pull 3 g while the roll is
    # still being stopped; a spin's full up elevator goes to the trim, which unstalls the wing
    controller = Controller()
    rolling = np.radians([540.0, 0.0, 0.0])
    controller.update(0.0, "manual", attitude(0.0, -85.0), rolling, 50.0, (0.85, flown, 0.0))
    _, elevator, _ = controller.update(0.025, "recover", attitude(0.0, -85.0), rolling, 50.0, NO_STICK)
    assert controller.recovery_stage == "stop_rotation"
    assert elevator == pytest.approx(expected, abs=1e-12)


def test_recovery_first_opposes_the_rotation_and_unloads_the_wing():
    controller = Controller()
    rates = np.radians([520.0, 10.0, -80.0])
    aileron, elevator, rudder = controller.update(0.0, "recover", attitude(75.0, -40.0), rates, 45.0, NO_STICK)
    assert controller.recovery_stage == "stop_rotation"
    assert aileron < -0.3  # against the roll
    assert rudder == 1.0  # full rudder against the yaw
    assert elevator < DEFAULT_CONFIG["elevator_trim"]  # against the pitch rate: unload
    assert controller.recovered_time is None


def test_recovery_levels_the_wings_before_it_pulls():
    controller = Controller()
    _, elevator, _ = controller.update(0.0, "recover", attitude(120.0, -40.0), np.zeros(3), 40.0, NO_STICK)
    assert controller.recovery_stage == "level_wings"
    assert elevator == DEFAULT_CONFIG["elevator_trim"]
    _, elevator, _ = controller.update(0.025, "recover", attitude(10.0, -40.0), np.zeros(3), 40.0, NO_STICK)
    assert controller.recovery_stage == "pull_out"
    assert elevator > 0.0


def test_pull_out_eases_off_at_the_load_factor_limit():
    controller = Controller({"max_load_factor": 3.0})
    level_dive = attitude(0.0, -30.0)
    controller.update(0.0, "recover", level_dive, np.zeros(3), 40.0, NO_STICK)
    # q that gives 3 g at 40 m/s with gravity's cos(30 deg) share: g (3 - 0.866) / 40 = 0.52 rad/s
    at_limit = 9.80665 * (3.0 - math.cos(math.radians(30.0))) / 40.0
    _, over, _ = controller.update(0.025, "recover", level_dive, np.array([0.0, 1.5 * at_limit, 0.0]), 40.0, NO_STICK)
    _, under, _ = controller.update(0.05, "recover", level_dive, np.array([0.0, 0.5 * at_limit, 0.0]), 40.0, NO_STICK)
    assert over < DEFAULT_CONFIG["elevator_trim"] < under


def test_recovered_needs_level_wings_small_rates_and_the_nose_at_the_horizon():
    controller = Controller()
    controller.update(0.0, "recover", attitude(3.0, -5.0), np.zeros(3), 25.0, NO_STICK)
    assert controller.recovered_time is None  # nose below the horizon
    controller.update(0.025, "recover", attitude(3.0, 2.0), np.radians([0.0, 45.0, 0.0]), 25.0, NO_STICK)
    assert controller.recovered_time is None  # still pitching fast
    controller.update(0.05, "recover", attitude(3.0, 2.0), np.radians([2.0, 5.0, 1.0]), 25.0, NO_STICK)
    assert controller.recovered_time == 0.05 and controller.recovery_stage == "recovered"
    # a later wobble does not undo the recovery, a new recovery command does
    controller.update(0.075, "recover", attitude(30.0, -20.0), np.radians([60.0, 0.0, 0.0]), 25.0, NO_STICK)
    assert controller.recovered_time == 0.05
    controller.update(0.1, "stabilize", attitude(0.0, 0.0), np.zeros(3), 25.0, NO_STICK)
    controller.update(0.125, "recover", attitude(30.0, -20.0), np.zeros(3), 25.0, NO_STICK)
    assert controller.recovered_time is None


# ----------------------------------------------------------------------------------------------
# Flights of the JSBSim glider through the co-simulation loop, flown on the estimate (the
# estimator FMU fed by the sensor model) and, for reference, on the truth. The sensor errors are
# the flagship's: gyro scale +5/-3/+4 %, 1.5 deg power-up tilt, 85 ms magnetometer latency.

FLAGSHIP_SENSORS = """
[sensors]
gyro_scale_pct = [5.0, -3.0, 4.0]
power_up_roll_deg = 1.5
mag_latency_s = 0.085
"""

# A glide, a push-over into a steep dive held open-loop until 42 m/s, 3 s of full aileron, then
# the recovery command. Every phase before the recovery is open-loop (after a 2 s stabilized glide),
# so the estimate- and the truth-flown runs dive and roll the same way.
ROLLING_DIVE = """
[glider]
initial = { airspeed_mps = 14.0, altitude_m = 800.0 }

[[phases]]
name = "glide"
duration_s = 2.0
mode = "stabilize"

[[phases]]
name = "push"
duration_s = 10.0
mode = "manual"
stick = [0.0, -0.4, 0.0]
until = { signal = "pitch_deg", below = -60.0 }

[[phases]]
name = "dive"
duration_s = 10.0
mode = "manual"
stick = [0.0, -0.2, 0.0]
until = { signal = "airspeed_mps", above = 42.0 }

[[phases]]
name = "roll"
duration_s = 3.0
mode = "manual"
stick = [1.0, 0.0, 0.0]
fast_rotation = true

[[phases]]
name = "recover"
duration_s = 5.0
mode = "recover"
"""


def fly(tmp_path_factory, name: str, body: str, fly_on: str):
    """Fly a scenario (header + FLAGSHIP_SENSORS + body) through fastrot.cosim.simulate."""
    path = tmp_path_factory.mktemp(name) / f"{name}.toml"
    path.write_text(f'[scenario]\nname = "{name}"\nplant = "glider"\nseed = 11\n{FLAGSHIP_SENSORS}{body}')
    result = simulate(load_scenario(path), fly_on=fly_on, with_shadows=False)
    assert result.status == "completed", result.reason
    return result


def true_bank_pitch_deg(series) -> tuple[np.ndarray, np.ndarray]:
    dcm = series["truth_dcm"]
    return np.degrees(np.arctan2(dcm[:, 2, 1], dcm[:, 2, 2])), np.degrees(-np.arcsin(dcm[:, 2, 0]))


def load_factor(series) -> np.ndarray:
    """Normal load factor from the true specific force (level flight: 1)."""
    return -series["truth_specific_force"][:, 2] / 9.80665


@pytest.fixture(scope="module")
def rolling_dives(tmp_path_factory):
    return {fly_on: fly(tmp_path_factory, f"dives_{fly_on}", ROLLING_DIVE, fly_on) for fly_on in ("estimate", "truth")}


@pytest.mark.parametrize("fly_on", ["estimate", "truth"])
def test_stabilize_rights_a_60_degree_bank_and_holds_the_wings_level(tmp_path_factory, fly_on):
    # rolled into the bank open-loop from a stabilized glide (an estimator powered up level cannot
    # know about a bank the flight starts in)
    body = """
[glider]
initial = { airspeed_mps = 14.0, altitude_m = 300.0 }

[[phases]]
name = "glide"
duration_s = 2.0
mode = "stabilize"

[[phases]]
name = "roll in"
duration_s = 3.0
mode = "manual"
stick = [0.4, 0.0, 0.0]
until = { signal = "roll_deg", above = 60.0 }

[[phases]]
name = "stabilize"
duration_s = 8.0
mode = "stabilize"
"""
    series = fly(tmp_path_factory, f"bank60_{fly_on}", body, fly_on).series
    bank, pitch = true_bank_pitch_deg(series)
    time = series["time"] - series["phase_start_s"][2]
    assert bank[time >= 0.0][0] > 59.0
    assert np.abs(bank[time >= 2.0]).max() < 5.0
    # held: the estimate's error (the 1.5 deg power-up tilt) is all that remains
    assert np.abs(bank[time >= 4.0]).max() < 3.0
    assert np.abs(pitch[time >= 2.0]).max() < 8.0
    # a glide, not a dive: about 1 m/s of sink
    stabilizing = time >= 0.0
    assert series["truth_altitude"][stabilizing][0] - series["truth_altitude"][-1] < 15.0


def test_stabilize_banks_to_the_stick_command(tmp_path_factory):
    # half aileron stick commands half of max_bank_deg (45): a 22.5 deg bank
    body = """
[glider]
initial = { airspeed_mps = 14.0, altitude_m = 300.0 }

[[phases]]
name = "turn"
duration_s = 5.0
mode = "stabilize"
stick = [0.5, 0.0, 0.0]
"""
    series = fly(tmp_path_factory, "bank_stick", body, "estimate").series
    bank, _ = true_bank_pitch_deg(series)
    settled = bank[series["time"] >= 3.0]
    assert np.abs(settled - 22.5).max() < 4.0


@pytest.mark.parametrize("fly_on", ["estimate", "truth"])
def test_recovery_after_a_500_dps_rolling_dive_levels_the_wings_within_3_s(rolling_dives, fly_on):
    result = rolling_dives[fly_on]
    series = result.series
    time = series["time"]
    names = [str(name) for name in series["phase_names"]]
    rolling = series["phase_index"] == names.index("roll")
    assert np.degrees(series["truth_body_rate"][rolling, 0]).max() >= 500.0

    (command_time, recovered_time, _), = result.recoveries
    assert recovered_time is not None, f"flown on the {fly_on}: never recovered"
    assert recovered_time - command_time <= 3.0
    after = time >= command_time
    # the pull-out is capped at max_load_factor (4 g); allow the rate loop's overshoot
    assert load_factor(series)[after].max() < 4.5
    bank, pitch = true_bank_pitch_deg(series)
    # level flight at the end, within the estimate's remaining error when flown on it
    end = time >= time[-1] - 1.0
    assert np.abs(bank[end]).max() < 5.0
    assert pitch[end].min() > -5.0


def test_flown_on_the_estimate_the_recovery_costs_at_most_10_pct_more_altitude(rolling_dives):
    def altitude_loss(result):
        series = result.series
        after = series["time"] >= result.recoveries[0][0]
        return series["truth_altitude"][after][0] - series["truth_altitude"][after].min()

    on_estimate, on_truth = altitude_loss(rolling_dives["estimate"]), altitude_loss(rolling_dives["truth"])
    assert on_truth > 20.0  # a real pull-out from a steep dive, not a trivial one
    assert on_estimate <= 1.1 * on_truth


# B1's spin entry (aircraft/fastrot_glider/README.md): stall with full up elevator, then full
# rudder with the elevator held; steady from about 4 s on.
SPINNING_DIVE = """
[glider]
initial = { airspeed_mps = 13.0, flight_path_deg = -3.0, altitude_m = 1500.0 }

[[phases]]
name = "glide"
duration_s = 2.0
mode = "stabilize"

[[phases]]
name = "stall"
duration_s = 1.0
mode = "manual"
stick = [0.0, 1.0, 0.0]

[[phases]]
name = "spin"
duration_s = 8.0
mode = "manual"
stick = [0.0, 1.0, 1.0]
fast_rotation = true

[[phases]]
name = "recover"
duration_s = 5.0
mode = "recover"
"""


@pytest.mark.parametrize("fly_on", ["estimate", "truth"])
def test_recovery_from_a_spin_levels_the_wings_within_3_s(tmp_path_factory, fly_on):
    result = fly(tmp_path_factory, f"spin_{fly_on}", SPINNING_DIVE, fly_on)
    series = result.series
    time = series["time"]
    before = (time > result.recoveries[0][0] - 1.0) & (time < result.recoveries[0][0])
    rates = np.degrees(series["truth_body_rate"][before])
    total = np.linalg.norm(rates, axis=1)
    assert total.min() >= 300.0 and np.abs(rates[:, 2]).min() >= total.max() / 3.0  # a real spin

    (command_time, recovered_time, _), = result.recoveries
    assert recovered_time is not None, f"flown on the {fly_on}: never recovered"
    assert recovered_time - command_time <= 3.0
    after = time >= command_time
    assert load_factor(series)[after].max() < 4.5
    bank, pitch = true_bank_pitch_deg(series)
    end = time >= time[-1] - 1.0
    assert np.abs(bank[end]).max() < 5.0
    assert pitch[end].min() > -5.0
