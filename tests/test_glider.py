"""The fastrot sailplane in JSBSim: the manoeuvres the estimator tests need, flown open loop.

Each manoeuvre is a control sequence written here (time, aileron, elevator, rudder; positive
elevator = nose up) flown from a stated initial state; the checks are on what JSBSim then does.
"""

from __future__ import annotations

import importlib.util
import math
import pathlib
import shutil
import tomllib

import jsbsim
import numpy as np
import pytest

from fastrot.glider import JSBSimGlider, find_jsbsim_root
from fastrot.metrics import attitude_error_deg
from fastrot.plant import PlantStatus

PROJECT_ROOT = pathlib.Path(__file__).resolve().parents[1]
GRAVITY = 9.80665

# body x is the rolling dive's zero-lift line (aero_tables.WING_INCIDENCE): start at alpha 0
ROLLING_DIVE_START = {"altitude_m": 2000.0, "airspeed_mps": 40.0, "flight_path_deg": -60.0, "pitch_deg": -60.0}
# full right aileron; elevator a little down so the rolling aircraft flies at zero lift and zero
# body alpha (measured: -0.190 of aero_tables' static roll trim leaves 0.04 deg and 0.1 g; pitch
# damping and the inertial terms are not in that trim)
ROLLING_DIVE_ELEVATOR = -0.194

SPIN_START = {"altitude_m": 1500.0, "airspeed_mps": 13.0, "flight_path_deg": -3.0, "pitch_deg": 0.0}


def fly(glider: JSBSimGlider, schedule: list[tuple[float, float, float, float]], until: float,
        sample_rate_hz: float = 100.0) -> dict[str, np.ndarray]:
    """Apply `schedule` [(time, aileron, elevator, rudder), ...] and sample the truth."""
    schedule = sorted(schedule)
    names = ("time", "rate", "airspeed", "alpha", "beta", "dcm", "velocity", "specific_force", "height")
    samples = {name: [] for name in names}
    next_command = 0
    for step in range(1, int(round(until * sample_rate_hz)) + 1):
        time = step / sample_rate_hz
        while next_command < len(schedule) and schedule[next_command][0] < time:
            glider.set_controls(*schedule[next_command][1:])
            next_command += 1
        if glider.advance(time) is not PlantStatus.RUNNING:
            break
        truth = glider.truth
        for name, value in zip(names, (truth.time, truth.body_rate, truth.airspeed, truth.alpha, truth.beta,
                                       truth.dcm, truth.velocity_ned, truth.specific_force, truth.height_agl)):
            samples[name].append(np.copy(value))
    return {name: np.array(values) for name, values in samples.items()}


def between(flight: dict, start: float, end: float) -> dict:
    keep = (flight["time"] >= start) & (flight["time"] <= end)
    return {name: values[keep] for name, values in flight.items()}


def roll_pitch_deg(dcm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    roll = np.degrees(np.arctan2(dcm[:, 2, 1], dcm[:, 2, 2]))
    pitch = np.degrees(-np.arcsin(np.clip(dcm[:, 2, 0], -1, 1)))
    return roll, pitch


def flight_path_deg(flight: dict) -> np.ndarray:
    return np.degrees(np.arcsin(-flight["velocity"][:, 2] / flight["airspeed"]))


def longest_run(mask: np.ndarray) -> int:
    """Length of the longest run of True in `mask`."""
    best = current = 0
    for value in mask:
        current = current + 1 if value else 0
        best = max(best, current)
    return best


def test_rolling_dive_holds_500_dps_for_20_s_without_tumbling_and_recovers():
    glider = JSBSimGlider(ROLLING_DIVE_START)
    schedule = [(0.0, 1.0, ROLLING_DIVE_ELEVATOR, 0.0),
                (25.0, 0.0, ROLLING_DIVE_ELEVATOR, 0.0),  # roll out: neutral aileron
                # pull out gently (neutral elevator would pull ~15 g here), soon after the roll
                # stops: without the roll's drag the glider gains speed (0.7 s later: 56 m/s)
                (25.3, 0.0, -0.1, 0.0)]
    flight = fly(glider, schedule, until=34.0)
    assert glider.status is PlantStatus.RUNNING
    assert flight["airspeed"].max() <= 55.0

    rolling = between(flight, 0.0, 25.0)
    roll_rate = np.degrees(rolling["rate"][:, 0])
    fast = roll_rate >= 500.0
    assert longest_run(fast) / 100.0 >= 20.0, f"roll rate >= 500 deg/s for only {longest_run(fast) / 100:.1f} s"
    held = between(flight, 2.0, 25.0)
    rates = np.degrees(held["rate"])
    assert held["airspeed"].max() <= 55.0
    # no tumbling: the rotation stays about the roll axis
    assert np.abs(rates[:, 1:]).max() <= 0.15 * np.abs(rates[:, 0]).min()
    assert np.degrees(np.abs(held["beta"])).max() <= 5.0
    assert abs(held["specific_force"][:, 2].mean()) < 0.3  # a zero-lift dive: the accelerometer reads drag
    # body x is the zero-lift line, so the zero-lift roll is about body x ...
    assert abs(np.degrees(held["alpha"]).mean()) < 0.2
    # ... and the centripetal compensation the estimator applies, omega x (V, 0, 0), is close to the
    # CG's true acceleration, specific force + gravity (with body x on the wing chord, 2.5 deg off
    # the velocity, it was ~25 m/s^2 off)
    acceleration = held["specific_force"] + np.einsum("nji,j->ni", held["dcm"], [0.0, 0.0, GRAVITY])
    along_body_x = np.zeros_like(held["rate"])
    along_body_x[:, 0] = held["airspeed"]
    assumed = np.cross(held["rate"], along_body_x)
    assert np.linalg.norm(acceleration, axis=1).mean() < 1.5
    assert np.linalg.norm(assumed - acceleration, axis=1).mean() < 2.5

    rolled_out = between(flight, 26.0, 34.0)
    assert np.degrees(np.abs(rolled_out["rate"][:, 0])).max() < 20.0  # the roll stops within 1 s
    load_factor = np.linalg.norm(rolled_out["specific_force"], axis=1) / GRAVITY
    assert load_factor.max() < 6.0
    assert flight_path_deg(rolled_out).max() > 0.0  # pulled out of the dive
    assert rolled_out["height"].min() > 100.0


def test_spinning_dive_is_in_range_with_a_yaw_share_and_recovers():
    glider = JSBSimGlider(SPIN_START)
    schedule = [(0.0, 0.0, 1.0, 0.0),  # full up elevator: stall
                (1.0, 0.0, 1.0, 1.0),  # full right rudder: the spin
                (10.0, 0.0, -0.3, -1.0),  # recovery: neutral aileron, opposite rudder, stick forward
                (11.0, 0.0, 0.0, 0.0)]  # rotation stopped: centralise and pull out
    flight = fly(glider, schedule, until=14.0)
    assert glider.status is PlantStatus.RUNNING

    spinning = between(flight, 5.0, 10.0)
    rate = np.degrees(np.linalg.norm(spinning["rate"], axis=1))
    yaw_share = np.degrees(np.abs(spinning["rate"][:, 2])) / rate
    assert 300.0 <= rate.min() and rate.max() <= 500.0
    assert yaw_share.min() >= 1.0 / 3.0
    # the wing is stalled (its chord sits at body alpha + incidence): a spin, not a spiral dive
    assert np.degrees(_load_aero_tables().datum_alpha(spinning["alpha"])).min() > 14.0
    # the rotation is about the vertical, as a spin's is
    earth_rate = np.einsum("nij,nj->ni", spinning["dcm"], spinning["rate"])
    assert np.all(np.abs(earth_rate[:, 2]) > 0.95 * np.linalg.norm(earth_rate, axis=1))

    recovered = between(flight, 11.5, 14.0)
    assert np.degrees(np.linalg.norm(recovered["rate"], axis=1)).max() < 60.0
    assert np.degrees(np.abs(recovered["alpha"])).max() < 8.0  # flying again
    assert flight_path_deg(recovered).max() > 0.0  # and pulled out
    assert flight["height"].min() > 1200.0


def test_autorotation_comes_from_the_post_stall_roll_damping_tables():
    """Roll damping dCl/d(Omega b/2V) is negative-damping (positive) just past the stall and damps
    below it: the spin above comes from the aerodynamic tables, not from forced rates."""
    tables = _load_aero_tables()

    def damping(alpha_deg: float) -> float:
        step = 0.02
        plus = tables.rotary_wing_coefficients(math.radians(alpha_deg), step)[0]
        minus = tables.rotary_wing_coefficients(math.radians(alpha_deg), -step)[0]
        return (plus - minus) / (2 * step)

    assert damping(2.0) == pytest.approx(tables.LIFTING_LINE_ROLL_DAMPING, rel=0.05)
    assert all(damping(alpha) > 0.0 for alpha in (12.0, 14.0, 16.0, 18.0))


def test_wing_lift_is_linear_through_zero_alpha():
    """Well below the stall the lift is the linear lift curve (the blend's logistic leaves
    < 1e-4 of the post-stall branch there); the post-stall extrapolation's 1/sin(alpha) term once
    put 0.018 on the table point at exactly alpha 0."""
    tables = _load_aero_tables()
    alpha = np.radians(np.concatenate([np.linspace(-4.0, 4.0, 33), [1e-9, -1e-9]]))
    lift, _ = tables.wing_section(alpha)
    assert lift == pytest.approx(tables.WING_LIFT_SLOPE * (alpha - tables.WING_ZERO_LIFT_ALPHA), abs=1e-4)


def test_glides_at_a_sensible_speed_and_glide_ratio():
    glider = JSBSimGlider({"altitude_m": 500.0, "airspeed_mps": 13.0, "flight_path_deg": -3.0, "pitch_deg": 0.0})
    flight = fly(glider, [(0.0, 0.0, 0.0, 0.0)], until=90.0, sample_rate_hz=10.0)
    gliding = between(flight, 30.0, 90.0)
    speed = gliding["airspeed"].mean()
    horizontal = np.linalg.norm(gliding["velocity"][:, :2], axis=1).mean()
    sink = gliding["velocity"][:, 2].mean()
    glide_ratio = horizontal / sink
    assert 10.0 <= speed <= 16.0
    assert 14.0 <= glide_ratio <= 25.0  # 2 m sailplanes publish 15 .. 20
    assert 1.0 <= np.degrees(_load_aero_tables().datum_alpha(gliding["alpha"])).mean() <= 6.0  # the wing's alpha
    roll, _ = roll_pitch_deg(gliding["dcm"])
    assert np.abs(roll).max() < 1.0  # straight and wings level


@pytest.mark.parametrize("name, elevator, expected_bank_deg, expected_radius_m", [
    ("coordinated turn", 0.10, 40.0, 29.5),
    ("thermal circling", 0.20, 47.0, 22.0),
])
def test_turns_are_steady_and_coordinated(name, elevator, expected_bank_deg, expected_radius_m):
    glider = JSBSimGlider({"altitude_m": 500.0, "airspeed_mps": 12.0, "flight_path_deg": -5.0,
                           "pitch_deg": -1.0, "roll_deg": 35.0})
    # a touch of opposite aileron against the overbanking tendency, a touch of rudder to centre the slip
    flight = fly(glider, [(0.0, -0.015, elevator, 0.1)], until=60.0, sample_rate_hz=20.0)
    circling = between(flight, 20.0, 60.0)
    roll, _ = roll_pitch_deg(circling["dcm"])
    turn_rate = np.einsum("nj,nj->n", circling["dcm"][:, 2, :], circling["rate"])  # earth-vertical rate
    assert abs(roll.mean() - expected_bank_deg) < 5.0, name
    assert roll.max() - roll.min() < 10.0, name
    assert np.degrees(np.abs(circling["beta"])).max() < 1.5, name  # coordinated
    # level-turn kinematics: turn rate = g tan(bank) / V
    expected_rate = GRAVITY * np.tan(np.radians(roll)) / circling["airspeed"]
    assert np.mean(turn_rate) == pytest.approx(np.mean(expected_rate), rel=0.1), name
    radius = circling["airspeed"].mean() / np.mean(turn_rate)
    assert radius == pytest.approx(expected_radius_m, rel=0.15), name
    assert 0.5 < circling["velocity"][:, 2].mean() < 2.0, name  # sinking like a sailplane


def _reintegrated_attitude_error_deg(glider: JSBSimGlider, start: float, duration: float) -> tuple[float, float]:
    """Angle between JSBSim's attitude and its own local-frame body rates re-integrated with the
    exact exponential map (trapezoidal rate per step), after `duration`; also the smallest |p|."""
    manager = glider.fdm.get_property_manager()
    rate_nodes = [manager.get_node(f"velocities/{axis}-rad_sec", False) for axis in "pqr"]
    glider.advance(start)
    attitude = glider.truth.dcm.copy()
    previous = np.array([node.get_double_value() for node in rate_nodes])
    first_step = round(start / glider.dt)
    slowest_roll = math.inf
    for step in range(1, round(duration / glider.dt) + 1):
        glider.advance((first_step + step) * glider.dt)
        current = np.array([node.get_double_value() for node in rate_nodes])
        rotation = 0.5 * (previous + current) * glider.dt
        angle = np.linalg.norm(rotation)
        axis = rotation / angle
        cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        attitude = attitude @ (np.eye(3) + math.sin(angle) * cross + (1 - math.cos(angle)) * cross @ cross)
        previous = current
        slowest_roll = min(slowest_roll, abs(current[0]))
    return float(attitude_error_deg(attitude, glider.truth.dcm)), math.degrees(slowest_roll)


def test_jsbsim_attitude_matches_its_own_reintegrated_rates_in_a_500_dps_roll():
    glider = JSBSimGlider(ROLLING_DIVE_START)
    glider.set_controls(1.0, ROLLING_DIVE_ELEVATOR, 0.0)
    error, slowest_roll = _reintegrated_attitude_error_deg(glider, start=2.0, duration=10.0)
    assert slowest_roll >= 500.0
    assert error < 0.05

    # the check discriminates: JSBSim's default first-order integrators fail it at the same rate
    default = JSBSimGlider(ROLLING_DIVE_START)
    default.fdm["simulation/integrator/rate/rotational"] = 1
    default.fdm["simulation/integrator/position/rotational"] = 1
    default.set_controls(1.0, ROLLING_DIVE_ELEVATOR, 0.0)
    default_error, _ = _reintegrated_attitude_error_deg(default, start=2.0, duration=10.0)
    assert default_error > 0.05


def test_truth_follows_the_conventions_in_a_steady_glide():
    glider = JSBSimGlider({"altitude_m": 500.0, "airspeed_mps": 13.0, "flight_path_deg": -3.0, "pitch_deg": 0.0,
                           "heading_deg": 90.0, "latitude_deg": 47.0, "longitude_deg": 8.0})
    flight = fly(glider, [(0.0, 0.0, 0.0, 0.0)], until=40.0, sample_rate_hz=50.0)
    truth = glider.truth
    assert truth.dcm @ truth.dcm.T == pytest.approx(np.eye(3), abs=1e-9)
    assert np.linalg.det(truth.dcm) == pytest.approx(1.0, abs=1e-9)
    # heading east: the nose points east in NED
    assert truth.dcm[:, 0] @ np.array([0.0, 1.0, 0.0]) > 0.99
    # a steady glide's accelerometer reads about one g "up" (negative body z)
    specific_force = between(flight, 30.0, 40.0)["specific_force"].mean(axis=0)
    assert specific_force[2] == pytest.approx(-GRAVITY, rel=0.03)
    assert abs(specific_force[1]) < 0.05
    # position from the start is the integral of the velocity
    integrated = np.sum(flight["velocity"], axis=0) / 50.0
    assert truth.position_ned == pytest.approx(integrated, abs=1.0)
    assert truth.altitude == pytest.approx(500.0 - truth.position_ned[2], abs=1e-6)
    assert truth.height_agl == pytest.approx(truth.altitude, abs=0.01)  # terrain at sea level
    # the rates are inertial: they differ from JSBSim's earth-relative ones by the Earth's rotation
    # (7.292e-5 rad/s; the transport rate over the ground adds ~2e-6 at 13 m/s)
    earth_relative = np.array([glider.fdm[f"velocities/{axis}-rad_sec"] for axis in "pqr"])
    assert np.linalg.norm(truth.body_rate - earth_relative) == pytest.approx(7.292e-5, abs=3e-6)


@pytest.mark.filterwarnings("ignore:the matrix subclass:PendingDeprecationWarning")  # jsbsim returns np.matrix
def test_truth_attitude_equals_jsbsim_local_to_body_matrix_even_near_the_vertical():
    glider = JSBSimGlider({**ROLLING_DIVE_START, "flight_path_deg": -89.9, "pitch_deg": -89.95})
    glider.set_controls(1.0, ROLLING_DIVE_ELEVATOR, 0.0)
    worst = 0.0
    for step in range(1, 401):
        glider.advance(step * 0.005)
        local_to_body = np.asarray(glider.fdm.get_propagate().get_Tl2b())
        worst = max(worst, float(attitude_error_deg(glider.truth.dcm, local_to_body.T)))
    assert worst < 1e-5


def test_specific_force_is_what_jsbsim_reports_at_the_eyepoint_on_the_cg():
    """JSBSim's pilot acceleration (eyepoint = CG in this model) is the specific force one frame
    late: it is computed from the previous frame's forces, the truth from the current ones."""
    glider = JSBSimGlider(ROLLING_DIVE_START)
    glider.set_controls(1.0, ROLLING_DIVE_ELEVATOR, 0.0)
    glider.advance(5.0)
    previous = glider.truth.specific_force.copy()
    for step in range(1, 200):
        glider.advance(5.0 + step * glider.dt)
        pilot = np.array([glider.fdm[f"accelerations/a-pilot-{axis}-ft_sec2"] for axis in "xyz"]) * 0.3048
        assert pilot == pytest.approx(previous, abs=1e-9)
        previous = glider.truth.specific_force.copy()
    assert np.linalg.norm(previous) == pytest.approx(GRAVITY, rel=0.1)  # drag ~ weight at terminal speed


@pytest.mark.parametrize("native", [True, False])
def test_ground_impact_ends_the_run_with_a_status(native):
    glider = JSBSimGlider({"altitude_m": 120.0, "terrain_elevation_m": 100.0, "airspeed_mps": 20.0,
                           "flight_path_deg": -45.0, "pitch_deg": -45.0}, native=native)
    glider.set_controls(0.0, -0.5, 0.0)
    assert glider.advance(10.0) is PlantStatus.GROUND_IMPACT
    assert glider.status is PlantStatus.GROUND_IMPACT
    assert -0.2 <= glider.truth.height_agl <= 0.0  # stopped at the impact step
    impact_time = glider.truth.time
    assert impact_time < 10.0
    assert glider.advance(20.0) is PlantStatus.GROUND_IMPACT
    assert glider.truth.time == impact_time  # nothing runs after the end


@pytest.mark.parametrize("native", [True, False])
def test_a_non_finite_state_ends_the_run_as_diverged(native):
    glider = JSBSimGlider(native=native)
    glider.fdm["fcs/aileron-cmd-norm"] = math.nan  # past set_controls' checks, straight into JSBSim
    assert glider.advance(1.0) is PlantStatus.DIVERGED
    time = glider.truth.time
    assert glider.advance(2.0) is PlantStatus.DIVERGED
    assert glider.truth.time == time


def test_jsbsim_stepped_from_c_gives_the_python_api_s_truth_to_the_bit():
    """The native plant (loop/jsbsim_plant.c) against the one read through jsbsim's Python API, in
    a flight with changing controls down to the ground."""
    initial = {"altitude_m": 160.0, "terrain_elevation_m": 100.0, "airspeed_mps": 25.0, "flight_path_deg": -30.0,
               "pitch_deg": -30.0}
    native, python = JSBSimGlider(initial), JSBSimGlider(initial, native=False)
    assert native.native is not None and python.native is None  # this wheel's layout is the one checked for
    for k in range(1, 10_000):
        time = k / 200.0
        if k % 5 == 0:
            controls = (0.8 * math.sin(time), 0.3 * math.cos(2.0 * time) - 0.2, 0.2 * math.sin(3.0 * time))
            native.set_controls(*controls)
            python.set_controls(*controls)
        status = native.advance(time)
        assert python.advance(time) is status
        np.testing.assert_array_equal(native.truth.values, python.truth.values)
        assert native.truth.time == python.truth.time
        if status is not PlantStatus.RUNNING:
            break
    assert status is PlantStatus.GROUND_IMPACT and native.native.steps == python._steps


def test_a_jsbsim_whose_objects_are_laid_out_otherwise_is_stepped_in_python(monkeypatch):
    import fastrot.glider as glider_module

    monkeypatch.setattr(glider_module, "_FDM_BASICSIZE", 48)  # as if the wheel's FGFDMExec had grown
    with pytest.raises(RuntimeError, match="cannot be stepped from C.*no FGFDMExec pointer"):
        JSBSimGlider(native=True)
    glider = JSBSimGlider()
    assert glider.native is None
    assert glider.advance(1.0) is PlantStatus.RUNNING and glider.truth.time == pytest.approx(1.0)
    monkeypatch.setattr(glider_module, "_FDM_BASICSIZE", 40)
    monkeypatch.setattr(glider_module, "_NODE_POINTER_OFFSET", 16)  # the class's virtual-table pointer instead
    glider = JSBSimGlider()
    assert glider.native is None and "share a pointer" in glider._native_refusal


def test_advance_runs_whole_physics_steps():
    glider = JSBSimGlider(physics_rate_hz=400.0)
    glider.advance(0.0101)
    assert glider.truth.time == pytest.approx(0.01)  # 4 steps, not 4.04
    glider.advance(0.005)  # the past: nothing to do
    assert glider.truth.time == pytest.approx(0.01)


@pytest.mark.parametrize("initial, message", [
    ({"altitude": 100.0}, "altitude"),
    ({"airspeed_mps": -3.0}, "airspeed_mps"),
    ({"roll_deg": math.nan}, "roll_deg"),
    ({"pitch_deg": True}, "pitch_deg"),
    ({"altitude_m": 50.0, "terrain_elevation_m": 60.0}, "terrain_elevation_m"),
])
def test_bad_initial_state_is_refused_by_name(initial, message):
    with pytest.raises(ValueError, match=message):
        JSBSimGlider(initial)


def test_bad_control_command_is_refused_by_name():
    glider = JSBSimGlider()
    with pytest.raises(ValueError, match="rudder"):
        glider.set_controls(0.0, 0.0, 1.5)


def test_elevator_sign_is_nose_up_positive():
    glider = JSBSimGlider()
    glider.set_controls(0.0, 0.5, 0.0)
    glider.advance(0.3)
    assert glider.truth.body_rate[1] > 0.1  # pitching up
    assert glider.fdm["fcs/elevator-pos-rad"] < 0.0  # JSBSim's trailing-edge-up is negative


def test_model_comes_from_the_project_not_the_jsbsim_package():
    assert find_jsbsim_root("fastrot_glider") == PROJECT_ROOT
    glider = JSBSimGlider()
    assert pathlib.Path(glider.fdm.get_full_aircraft_path()).resolve() == PROJECT_ROOT / "aircraft" / "fastrot_glider"
    with pytest.raises(FileNotFoundError, match="no_such_plane"):
        find_jsbsim_root("no_such_plane")


def test_model_is_found_in_an_installed_wheel_layout(tmp_path):
    """pyproject.toml ships aircraft/ as the package fastrot.data.aircraft; the glider finds it there."""
    project = tomllib.loads((PROJECT_ROOT / "pyproject.toml").read_text())
    setuptools_config = project["tool"]["setuptools"]
    assert setuptools_config["package-dir"]["fastrot.data.aircraft"] == "aircraft"
    patterns = setuptools_config["package-data"]["fastrot.data.aircraft"]
    shipped = {path for pattern in patterns for path in (PROJECT_ROOT / "aircraft").glob(pattern)}
    assert PROJECT_ROOT / "aircraft" / "fastrot_glider" / "fastrot_glider.xml" in shipped

    installed_package = tmp_path / "site-packages" / "fastrot"
    shutil.copytree(PROJECT_ROOT / "aircraft", installed_package / "data" / "aircraft")
    root = find_jsbsim_root("fastrot_glider", package_dir=installed_package)
    assert root == installed_package / "data"
    fdm = jsbsim.FGFDMExec(str(root))
    fdm.set_debug_level(0)
    assert fdm.load_model("fastrot_glider")
    assert pathlib.Path(fdm.get_full_aircraft_path()).resolve() == root / "aircraft" / "fastrot_glider"


def _load_aero_tables():
    path = PROJECT_ROOT / "aircraft" / "fastrot_glider" / "aero_tables.py"
    spec = importlib.util.spec_from_file_location("aero_tables", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_xml_tables_are_the_ones_aero_tables_py_computes():
    tables = _load_aero_tables()
    xml = tables.XML_PATH.read_text()
    assert tables.render(xml) == xml, "run python aircraft/fastrot_glider/aero_tables.py"


def test_specific_force_is_the_kinematics_of_the_air_velocity_in_a_pull_up_and_a_spin():
    """f = dv/dt + omega x v - R^T g with v the body air velocity from (V, alpha, beta): still air, so
    it is the velocity over the ground too. This ties the truth's rates, attitude, air data and
    specific force together, and it is the limit of the estimator's centripetal model, which takes
    v = (V, 0, 0): in the pull its error is tens of m/s^2, with (alpha, beta) it is gone."""
    pull = fly(JSBSimGlider({"altitude_m": 1500.0, "airspeed_mps": 40.0, "flight_path_deg": -30.0,
                             "pitch_deg": -30.0}),
               [(0.0, 0.0, ROLLING_DIVE_ELEVATOR, 0.0), (1.0, 0.0, 0.3, 0.0)], until=3.0, sample_rate_hz=400.0)
    spin = fly(JSBSimGlider(SPIN_START), [(0.0, 0.0, 1.0, 0.0), (1.0, 0.0, 1.0, 1.0)], until=8.0,
               sample_rate_hz=400.0)
    for flight, start, axis_model_error in ((pull, 1.0, 10.0), (spin, 4.0, 20.0)):  # measured 35, 58 m/s^2
        time, rate, dcm = flight["time"], flight["rate"], flight["dcm"]
        speed, alpha, beta = flight["airspeed"], flight["alpha"], flight["beta"]
        velocity = speed[:, None] * np.column_stack(
            (np.cos(alpha) * np.cos(beta), np.sin(beta), np.sin(alpha) * np.cos(beta)))
        gravity_body = GRAVITY * dcm[:, 2, :]  # R^T (0, 0, g): g times R's bottom row
        kinematic = np.gradient(velocity, time, axis=0) + np.cross(rate, velocity) - gravity_body
        keep = (time > start) & (time < time[-1] - 0.01)  # central differences only
        residual = np.linalg.norm(flight["specific_force"] - kinematic, axis=1)[keep]
        assert residual.max() < 0.1  # measured 0.03 (pull), 0.006 m/s^2 (spin)
        along_x = speed[:, None] * np.array([1.0, 0.0, 0.0])
        model = (np.gradient(speed, time)[:, None] * np.array([1.0, 0.0, 0.0]) + np.cross(rate, along_x)
                 - gravity_body)
        assert np.linalg.norm(flight["specific_force"] - model, axis=1)[keep].max() > axis_model_error
