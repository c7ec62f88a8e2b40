"""Wind and turbulence: JSBSim's steady wind and its MIL-F-8785C (Dryden) turbulence, as the
`[glider]` keys `wind` and `turbulence` set them, and the truth the sensors read under them.

The flights are the flagship's kind of rolling dive (tests/test_glider.py), from 2000 m at 40 m/s.
"""

from __future__ import annotations

import json
import math
import textwrap

import numpy as np
import pytest

from fastrot.cli import main
from fastrot.glider import FEET, KNOT, JSBSimGlider
from fastrot.plant import PlantStatus

ROLLING_DIVE_START = {"altitude_m": 2000.0, "airspeed_mps": 40.0, "flight_path_deg": -60.0, "pitch_deg": -60.0,
                      "heading_deg": 30.0}
ROLLING_DIVE_CONTROLS = (1.0, -0.194, 0.0)
DIVE_CONTROLS = (0.0, -0.194, 0.0)  # the same dive at zero lift, without the roll

#: MIL-F-8785C Fig. 7, the rms gust intensity (ft/s) of the probability-of-exceedance curves 3
#: (light) and 4 (moderate) at 3750 and 7500 ft, between which these dives fly (JSBSim's FGWinds
#: interpolates the same figure)
FIG7_LIGHT_FPS = (7.4, 6.7)
FIG7_MODERATE_FPS = (10.6, 10.1)

TOTAL_WIND = ("atmosphere/total-wind-north-fps", "atmosphere/total-wind-east-fps", "atmosphere/total-wind-down-fps")


def fly(seconds: float, sample_hz: float = 100.0, controls=ROLLING_DIVE_CONTROLS, **glider) -> dict[str, np.ndarray]:
    """The rolling dive for `seconds`, the truth sampled at `sample_hz`, and JSBSim's total wind."""
    plant = JSBSimGlider(ROLLING_DIVE_START, **glider)
    plant.set_controls(*controls)
    rows, winds = [], []
    for step in range(1, int(round(seconds * sample_hz)) + 1):
        assert plant.advance(step / sample_hz) is PlantStatus.RUNNING
        rows.append(plant.truth.values.copy())
        winds.append([plant.fdm[name] * FEET for name in TOTAL_WIND])
    values = np.array(rows)
    return {"values": values, "dcm": values[:, 0:9].reshape(-1, 3, 3), "rate": values[:, 9:12],
            "velocity": values[:, 18:21], "altitude": values[:, 26], "airspeed": values[:, 28],
            "alpha": values[:, 29], "beta": values[:, 30], "total_wind": np.array(winds)}


def air_velocity_ned(flight: dict) -> np.ndarray:
    """The air-relative velocity the truth's airspeed, alpha and beta describe, in NED."""
    speed, alpha, beta = flight["airspeed"], flight["alpha"], flight["beta"]
    body = speed[:, None] * np.stack([np.cos(alpha) * np.cos(beta), np.sin(beta), np.sin(alpha) * np.cos(beta)], axis=1)
    return np.einsum("nij,nj->ni", flight["dcm"], body)


def rms(values: np.ndarray, axis=0) -> np.ndarray:
    return np.sqrt(np.mean(np.square(values), axis=axis))


@pytest.fixture(scope="module")
def calm():
    return fly(20.0)


def test_a_steady_wind_moves_the_ground_velocity_by_the_wind_and_leaves_the_air_relative_flight():
    """A westerly (from 270 deg, so blowing east) of 5 m/s in the zero-lift dive: the air-relative
    flight is the calm one (a uniform steady wind changes nothing in the air mass), the ground
    velocity the GPS reads is the calm one plus (0, 5, 0) m/s, and the airspeed is the speed
    relative to the air."""
    still = JSBSimGlider(ROLLING_DIVE_START)
    plant = JSBSimGlider(ROLLING_DIVE_START, wind={"speed_mps": 5.0, "from_deg": 270.0})
    wind = np.array([0.0, 5.0, 0.0])
    # the start: the same air-relative velocity, carried by the wind
    assert plant.truth.airspeed == pytest.approx(40.0, abs=1e-9)
    assert np.allclose(plant.truth.velocity_ned, still.truth.velocity_ned + wind, atol=1e-9)
    calm = fly(10.0, controls=DIVE_CONTROLS)
    windy = fly(10.0, controls=DIVE_CONTROLS, wind={"speed_mps": 5.0, "from_deg": 270.0})
    assert np.allclose(windy["total_wind"], wind, atol=1e-12)
    # measured over 10 s: airspeed within 0.005 m/s, ground velocity within 0.009 m/s of calm +
    # wind (what is left is JSBSim's alpha rate, test_in_fast_rotation_... below)
    assert np.abs(windy["airspeed"] - calm["airspeed"]).max() < 0.02
    assert np.abs(windy["velocity"] - calm["velocity"] - wind).max() < 0.05
    # the ground speed is not the airspeed: they differ by the wind
    assert np.abs(np.linalg.norm(windy["velocity"], axis=1) - windy["airspeed"]).max() > 1.0
    assert np.allclose(np.linalg.norm(windy["velocity"] - wind, axis=1), windy["airspeed"], atol=1e-9)


def test_in_fast_rotation_a_steady_wind_leaves_the_air_relative_flight_too(calm):
    """A uniform steady wind changes (almost) nothing relative to the air, even at 580 deg/s: the
    model's downwash-lag moment reads the air-relative alpha rate (aero/alphadot-air-rad_sec), where
    JSBSim's own leaves out the wind turning in body axes, 0.70 rad/s rms of alpha rate that the air
    does not see, which moved the windy flight 0.95 m/s and 13 deg/s from the calm one. Measured with
    the correction: 0.003 m/s and 0.25 deg/s, what the one frame of JSBSim's alpha-rate lag leaves
    (with the moment zeroed altogether, 0.02 deg/s)."""
    windy = fly(20.0, wind={"speed_mps": 5.0, "from_deg": 270.0})
    assert np.abs(windy["airspeed"] - calm["airspeed"]).max() < 0.01
    assert np.degrees(np.abs(windy["rate"] - calm["rate"]).max()) < 0.5


@pytest.mark.parametrize("from_deg, towards", [(0.0, (-1.0, 0.0)), (90.0, (0.0, -1.0)), (225.0, (0.5**0.5, 0.5**0.5))])
def test_the_wind_blows_from_its_heading_and_down_mps_is_its_vertical(from_deg, towards):
    plant = JSBSimGlider(ROLLING_DIVE_START, wind={"speed_mps": 3.0, "from_deg": from_deg, "down_mps": -0.5})
    expected = np.array([3.0 * towards[0], 3.0 * towards[1], -0.5])
    assert np.allclose(plant.wind_ned, expected, atol=1e-12)
    assert np.allclose([plant.fdm[name] * FEET for name in TOTAL_WIND], expected, atol=1e-12)
    assert plant.truth.airspeed == pytest.approx(40.0, abs=1e-9)
    # the initial state's flight path is the air-relative one: rising air (down_mps < 0) lifts the ground track
    still = JSBSimGlider(ROLLING_DIVE_START)
    assert np.allclose(plant.truth.velocity_ned, still.truth.velocity_ned + expected, atol=1e-9)


def test_the_truth_under_wind_and_turbulence_is_ground_velocity_and_air_relative_airspeed_alpha_beta():
    """What the GPS reads (velocity_ned) minus the air velocity rebuilt from the airspeed, alpha,
    beta and attitude the airspeed sensor and the centripetal checks read is JSBSim's total wind,
    gusts included: each truth field is taken in its own frame."""
    flight = fly(5.0, wind={"speed_mps": 4.0, "from_deg": 200.0}, turbulence={"severity": "moderate"}, seed=3)
    rebuilt = flight["velocity"] - air_velocity_ned(flight)
    assert np.abs(rebuilt - flight["total_wind"]).max() < 1e-9
    assert rms(flight["total_wind"] - flight["total_wind"].mean(axis=0)).min() > 0.1  # gusts, not only the steady wind


@pytest.fixture(scope="module")
def gusty(calm):
    """Three seeds of light and of moderate turbulence, 20 s each."""
    return {severity: [fly(20.0, turbulence={"severity": severity}, seed=seed) for seed in (1, 2, 3)]
            for severity in ("light", "moderate")}


def test_turbulence_gusts_have_the_mil_f_8785c_intensity_of_their_severity(calm, gusty):
    """Above 2000 ft JSBSim's Dryden gusts have the rms intensity of MIL-F-8785C's Fig. 7 for the
    severity's probability of exceedance (light: 1e-2, 2.0-2.3 m/s; moderate: 1e-3, 3.1-3.2 m/s).
    Over 20 s, shorter than the gusts' 13 s time constant, the sample rms comes out lower (measured
    on these seeds: 1.8 and 2.6 m/s); the same seed draws the same deviates, so moderate over light
    is the ratio of the two curves (1.43-1.51) to within the trajectories' difference."""
    light = np.concatenate([flight["total_wind"] for flight in gusty["light"]])
    moderate = np.concatenate([flight["total_wind"] for flight in gusty["moderate"]])
    assert np.abs(calm["total_wind"]).max() < 1e-12  # (the initial condition rounds a zero wind to 1e-15)
    sigma_light = np.array(FIG7_LIGHT_FPS) * FEET
    sigma_moderate = np.array(FIG7_MODERATE_FPS) * FEET
    assert 0.5 * sigma_light.min() < rms(light, axis=None) < 1.2 * sigma_light.max()
    assert 0.5 * sigma_moderate.min() < rms(moderate, axis=None) < 1.2 * sigma_moderate.max()
    for light_flight, moderate_flight in zip(gusty["light"], gusty["moderate"]):
        ratio = rms(moderate_flight["total_wind"], axis=None) / rms(light_flight["total_wind"], axis=None)
        assert 1.38 < ratio < 1.56


def test_turbulence_shakes_the_glider_more_the_more_severe_it_is(calm, gusty):
    """The disturbance from the calm flight, rms over the three seeds: measured 1.1 m/s of airspeed
    and 5.7 / 7.5 deg/s of pitch / yaw rate in light turbulence, 1.6 m/s and 8.3 / 10.8 deg/s in
    moderate (in the 580 deg/s roll, where calm air leaves q and r within 4 deg/s)."""
    disturbance = {}
    for severity, flights in gusty.items():
        airspeed = rms(np.concatenate([flight["airspeed"] - calm["airspeed"] for flight in flights]))
        rates = np.degrees(rms(np.concatenate([flight["rate"] - calm["rate"] for flight in flights])))
        disturbance[severity] = (airspeed, rates)
    light_airspeed, light_rates = disturbance["light"]
    moderate_airspeed, moderate_rates = disturbance["moderate"]
    assert 0.5 < light_airspeed < 2.0 and 3.0 < light_rates[1:].min() and light_rates[1:].max() < 15.0
    assert 1.3 * light_airspeed < moderate_airspeed and np.all(1.3 * light_rates[1:] < moderate_rates[1:])


def test_the_tustin_discretisation_and_a_severity_index_fly_too():
    """The other discretisation of the same spectrum, and an index without a name (5: 1e-4) with
    the wind at 20 ft given: gusts of the order of their intensity, and finite (the Tustin filters'
    coefficients would be infinite at run_ic's zero time step)."""
    tustin = fly(10.0, turbulence={"model": "tustin", "severity": "light"}, seed=1)
    milspec = fly(10.0, turbulence={"model": "milspec", "severity": "light"}, seed=1)
    assert np.all(np.isfinite(tustin["values"]))
    assert JSBSimGlider(turbulence={"model": "tustin", "severity": "light"}).fdm["atmosphere/turb-type"] == 4
    assert not np.array_equal(tustin["total_wind"], milspec["total_wind"])  # the same deviates, other filters
    assert 0.5 < rms(tustin["total_wind"], axis=None) / rms(milspec["total_wind"], axis=None) < 2.0
    index_5 = fly(10.0, turbulence={"severity": 5, "wind_at_20ft_mps": 10.0}, seed=1)
    assert 1.2 < rms(index_5["total_wind"], axis=None) / rms(milspec["total_wind"], axis=None) < 3.0


def test_the_same_seed_flies_the_same_gusts_and_another_seed_others():
    config = {"wind": {"speed_mps": 3.0, "from_deg": 45.0}, "turbulence": {"severity": "light"}}
    first, again, other = fly(3.0, seed=7, **config), fly(3.0, seed=7, **config), fly(3.0, seed=8, **config)
    assert np.array_equal(first["values"], again["values"])
    assert np.array_equal(first["total_wind"], again["total_wind"])
    assert not np.array_equal(first["total_wind"], other["total_wind"])
    assert np.abs(first["airspeed"] - other["airspeed"]).max() > 0.01


def test_the_c_steps_fly_the_gusts_as_python_steps_do():
    config = {"wind": {"speed_mps": 3.0, "from_deg": 45.0, "down_mps": 0.3},
              "turbulence": {"model": "tustin", "severity": "moderate"}, "seed": 4}
    native, python = fly(1.0, native=True, **config), fly(1.0, native=False, **config)
    assert np.array_equal(native["values"], python["values"])


@pytest.mark.parametrize("config", [
    {"wind": {}}, {"wind": {"speed_mps": 0.0, "from_deg": 123.0}}, {"turbulence": {"model": "none"}},
    {"turbulence": {"model": "none", "severity": "severe"}, "seed": 9},
], ids=["empty_wind", "zero_wind", "no_turbulence", "no_turbulence_with_a_severity"])
def test_calm_air_is_the_default_to_the_bit(calm, config):
    flight = fly(2.0, **config)
    assert np.array_equal(flight["values"], calm["values"][: len(flight["values"])])


@pytest.mark.parametrize("config, named", [
    ({"wind": 3.0}, "wind"),
    ({"wind": {"speed": 3.0}}, "wind.speed"),
    ({"wind": {"speed_mps": -1.0}}, "wind.speed_mps"),
    ({"wind": {"speed_mps": "fast"}}, "wind.speed_mps"),
    ({"wind": {"speed_mps": True}}, "wind.speed_mps"),
    ({"wind": {"speed_mps": 2.0, "from_deg": math.nan}}, "wind.from_deg"),
    ({"wind": {"down_mps": math.inf}}, "wind.down_mps"),
    ({"turbulence": "light"}, "turbulence"),
    ({"turbulence": {"gust": 1.0}}, "turbulence.gust"),
    ({"turbulence": {"model": "dryden", "severity": "light"}}, "turbulence.model"),
    ({"turbulence": {}}, "turbulence.severity"),
    ({"turbulence": {"severity": "extreme"}}, "turbulence.severity"),
    ({"turbulence": {"severity": 8}}, "turbulence.severity"),
    ({"turbulence": {"severity": 0}}, "turbulence.severity"),
    ({"turbulence": {"severity": 3.5}}, "turbulence.severity"),
    ({"turbulence": {"severity": True}}, "turbulence.severity"),
    ({"turbulence": {"severity": 5}}, "turbulence.wind_at_20ft_mps"),
    ({"turbulence": {"severity": "light", "wind_at_20ft_mps": -1.0}}, "turbulence.wind_at_20ft_mps"),
    ({"seed": -1}, "seed"),
])
def test_bad_wind_or_turbulence_is_refused_naming_the_key(config, named):
    with pytest.raises(ValueError, match=rf"(^|\W){named}(\W|$)"):
        JSBSimGlider(ROLLING_DIVE_START, **config)


def test_a_named_severity_takes_the_mil_f_8785c_wind_at_20_ft():
    """15, 30, 45 kt at 20 ft for light, moderate, severe; probability-of-exceedance curves 3, 4, 6."""
    for severity, index, knots in (("light", 3, 15.0), ("moderate", 4, 30.0), ("severe", 6, 45.0)):
        plant = JSBSimGlider(ROLLING_DIVE_START, turbulence={"severity": severity})
        assert plant.turbulence == (3, index, knots * KNOT)
        assert plant.fdm["atmosphere/turbulence/milspec/severity"] == index
        assert plant.fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] == pytest.approx(knots * KNOT / FEET)
    # a number that names a named index gets its wind at 20 ft too; a given one wins
    assert JSBSimGlider(turbulence={"severity": 4.0}).turbulence == (3, 4, 30.0 * KNOT)
    assert JSBSimGlider(turbulence={"severity": "light", "wind_at_20ft_mps": 2.0}).turbulence == (3, 3, 2.0)


SHORT_GLIDE = """
[scenario]
name = "short_glide"
plant = "glider"
seed = 3
imu_rate_hz = 200
physics_rate_hz = 400
controller_rate_hz = 40

[glider]
initial = { altitude_m = 400.0, airspeed_mps = 15.0, flight_path_deg = -3.5, pitch_deg = 1.0, heading_deg = 0.0 }

[sensors]
gps_rate_hz = 4.0

[[phases]]
name = "glide"
duration_s = 4.0
"""


def test_fastrot_run_flies_a_wind_set_on_the_command_line(tmp_path, capsys):
    """`--set glider.wind.speed_mps=3`: a northerly (from_deg defaults to 0) of 3 m/s against the
    glider heading north. The GPS reads the ground velocity, 3 m/s slower than the air-relative
    one; the airspeed sensor reads the speed through the air."""
    path = tmp_path / "short_glide.toml"
    path.write_text(textwrap.dedent(SHORT_GLIDE))
    out = tmp_path / "out"
    assert main(["run", str(path), "--out", str(out), "--set", "glider.wind.speed_mps=3"]) == 0
    assert json.loads((out / "metrics.json").read_text())["overrides"] == ["glider.wind.speed_mps=3"]
    series = np.load(out / "timeseries.npz")
    wind = np.array([-3.0, 0.0, 0.0])
    velocity, airspeed = series["truth_velocity_ned"], series["truth_airspeed"]
    assert np.allclose(np.linalg.norm(velocity - wind, axis=1), airspeed, atol=1e-9)
    assert 11.0 < velocity[:, 0].mean() < 13.0 and 14.0 < airspeed.mean() < 16.0
    fixes = series["sensor_gps_count"] > 0
    assert abs(series["sensor_gps_velocity"][fixes, 0].mean() - velocity[fixes, 0].mean()) < 0.5
    assert abs(series["sensor_airspeed"].mean() - airspeed.mean()) < 0.2
    # a bad value is one line naming the file, the table and the key, exit status 2
    capsys.readouterr()
    assert main(["run", str(path), "--out", str(tmp_path / "bad"), "--set", "glider.wind.speed_mps=-3"]) == 2
    error = capsys.readouterr().err.strip()
    assert len(error.splitlines()) == 1 and str(path) in error and "[glider]" in error and "wind.speed_mps" in error
