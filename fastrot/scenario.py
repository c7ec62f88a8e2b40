"""Scenario files: TOML describing one co-simulated flight or bench test, validated on load.

A scenario names the plant and its initial state, the phases flown (each ending on time or on a
condition), the sensor error model and its seed, the estimator parameters, the shadow estimators,
and the pass thresholds. `load_scenario` turns a file into a `Scenario` or raises `ScenarioError`,
whose message names the file and the key that was wrong; the CLI prints it and exits with status 2.

Layout (every table but `[scenario]` and `[[phases]]` is optional):

    [scenario]      name, description, plant ("glider" | "turntable"), seed, imu_rate_hz (at most
                    8 kHz), physics_rate_hz (10 kHz), controller_rate_hz (1 kHz), fly_on ("estimate" | "truth"),
                    truth_reference (bool: also fly the controller on truth, for reference),
                    estimator_fmu (an FMI 2 FMU with DcmEstimator's interface to fly instead of
                    the built one; a path relative to the scenario file), max_recording_mb (the
                    cap on what a run records, 2048 MB by default: a longer run is refused before it
                    starts, with its estimated size)
    [glider]        keyword arguments of fastrot.glider.JSBSimGlider: initial = {...},
                    wind = { speed_mps, from_deg, down_mps }, turbulence = { model,
                    severity, wind_at_20ft_mps } (JSBSim's own wind and MIL-F-8785C
                    turbulence, aircraft/fastrot_glider/README.md; gusts from the seed)
    [turntable]     keyword arguments of fastrot.turntable.Turntable
    [sensors]       the configuration of fastrot.sensors.SensorModel
    [controller]    the configuration of fastrot.controller.Controller
    [estimator]     FMU parameters of the estimator the controller flies on (FMI names)
    [shadows]       name = { FMU parameter overrides on top of [estimator] }
    [[phases]]      name, duration_s (at most a day), mode ("manual" | "stabilize" | "recover"),
                    stick = [aileron, elevator, rudder], until = { signal, above | below },
                    fast_rotation (bool: a sustained fast rotation, measured for dizziness after it)
    [thresholds]    "metric.path" = { max = x } | { min = x } | { equals = v }
                    | { max_metric = "other.path", margin = x } (at most another metric of the
                    same run, plus an optional margin in the metric's unit); several rules
                    in one table all apply
    [telemetry]     rates = { MESSAGE = hz }
    [campaign]      draws over these keys, flown by `fastrot campaign` (fastrot/campaign/plan.py);
                    a single run ignores it

`--set` keys are dotted paths; an array of tables is indexed by an entry's name or its 0-based
position, e.g. `phases.roll.stick` or `phases.2.duration_s`.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

PLANTS = ("glider", "turntable")
_NAME = re.compile(r"(?!\.)[A-Za-z0-9_.-]{1,100}")  # no separators, no leading dot (".", "..")
MODES = ("manual", "stabilize", "recover")
FLY_ON = ("estimate", "truth")

# Signals a phase may end on, with their units in the name.
CONDITION_SIGNALS = (
    "airspeed_mps",
    "altitude_m",
    "height_agl_m",
    "body_rate_dps",
    "roll_deg",
    "pitch_deg",
    "recovered",
)

_SCENARIO_KEYS = {
    "name": str,
    "description": str,
    "plant": str,
    "seed": int,
    "imu_rate_hz": (int, float),
    "physics_rate_hz": (int, float),
    "controller_rate_hz": (int, float),
    "fly_on": str,
    "truth_reference": bool,
    "estimator_fmu": str,
    "max_recording_mb": (int, float),
}

# Plausible bounds: beyond them a value is a typo, and a run would never end or never fit.
RATE_LIMITS_HZ = {"imu_rate_hz": 8000.0, "physics_rate_hz": 10000.0, "controller_rate_hz": 1000.0}  # MPU-6000: 8 kHz
MAX_PHASE_S = 86400.0  # a phase of a day at most
DEFAULT_MAX_RECORDING_MB = 2048.0  # the series a run keeps in memory and writes; --set scenario.max_recording_mb raises it
# recorded bytes per IMU step: the truth, sensors and controls, and each estimator's outputs (upper bounds)
_ROW_BYTES, _ESTIMATOR_ROW_BYTES = 512, 512
_PHASE_KEYS = {
    "name": str,
    "duration_s": (int, float),
    "mode": str,
    "stick": list,
    "until": dict,
    "fast_rotation": bool,
}
_TOP_LEVEL = {
    "scenario",
    "glider",
    "turntable",
    "sensors",
    "controller",
    "estimator",
    "shadows",
    "phases",
    "thresholds",
    "telemetry",
    "campaign",
}


class ScenarioError(ValueError):
    """A scenario file that cannot be run; the message names the file and the key."""


@dataclass
class Phase:
    name: str
    duration_s: float
    mode: str = "stabilize"
    stick: tuple[float, float, float] = (0.0, 0.0, 0.0)
    until_signal: str | None = None
    until_above: float | None = None
    until_below: float | None = None
    # dizziness is measured in the 10 s after a fast-rotation phase ends
    fast_rotation: bool = False


@dataclass
class Threshold:
    metric: str
    kind: str  # "max", "min", "equals" or "max_metric"
    value: Any
    margin: float = 0.0  # max_metric only: allowed excess over the other metric


@dataclass
class Scenario:
    path: Path
    name: str
    description: str
    plant: str
    seed: int
    imu_rate_hz: float
    physics_rate_hz: float
    controller_rate_hz: float
    fly_on: str
    truth_reference: bool
    phases: list[Phase]
    estimator_fmu: Path | None = None  # None: the FMU fastrot builds from estimator/
    plant_config: dict = field(default_factory=dict)
    sensors: dict = field(default_factory=dict)
    controller: dict = field(default_factory=dict)
    estimator: dict = field(default_factory=dict)
    shadows: dict[str, dict] = field(default_factory=dict)
    thresholds: list[Threshold] = field(default_factory=list)
    telemetry: dict = field(default_factory=dict)
    raw: dict = field(default_factory=dict)
    overrides: list[str] = field(default_factory=list)  # the `--set` strings applied on load

    @property
    def duration_s(self) -> float:
        return sum(phase.duration_s for phase in self.phases)

    def shadow_parameters(self, name: str) -> dict:
        """The FMU parameters of shadow `name`: the main estimator's, with the shadow's overrides."""
        return {**self.estimator, **self.shadows[name]}


def load_scenario(path: str | Path, overrides: list[str] | None = None, seed: int | None = None,
                  text: str | None = None) -> Scenario:
    """Read and validate a scenario file; `overrides` are "dotted.key=value" strings (TOML values).

    `text`, when given, is the file's content (a campaign's worker gets it from the client, so that
    it need not see the client's files); `path` then only names it and anchors relative paths.
    """
    path = Path(path)
    if text is None:
        if not path.is_file():
            raise ScenarioError(f"{path}: no such scenario file")
        text = read_toml_text(path)
    raw = parse_toml(path, text)
    for override in overrides or []:
        _apply_override(path, raw, override)
    if seed is not None:
        raw.setdefault("scenario", {})["seed"] = seed
    scenario = parse_scenario(path, raw)
    scenario.overrides = list(overrides or [])
    return scenario


def read_toml_text(path: Path) -> str:
    """A TOML file's text; TOML is UTF-8, and anything else is named as such."""
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as error:
        raise ScenarioError(f"{path}: not UTF-8 text (TOML files are UTF-8): byte {error.start} is "
                            f"{error.object[error.start:error.start + 1]!r}") from None
    except OSError as error:
        raise ScenarioError(f"{path}: cannot be read: {error.strerror or error}") from None


def parse_toml(path: Path, text: str) -> dict:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as error:
        raise ScenarioError(f"{path}: not valid TOML: {error}") from None
    except RecursionError:
        raise ScenarioError(f"{path}: not valid TOML: tables or arrays nested too deeply") from None


def parse_scenario(path: Path, raw: dict) -> Scenario:
    """Validate the parsed TOML document `raw` of file `path`."""

    def fail(key: str, message: str) -> ScenarioError:
        return ScenarioError(f"{path}: {key}: {message}")

    for key in raw:
        if key not in _TOP_LEVEL:
            raise fail(key, f"unknown table (expected one of {', '.join(sorted(_TOP_LEVEL))})")
    for key in _TOP_LEVEL - {"phases"}:
        if key in raw and not isinstance(raw[key], dict):
            raise fail(key, "must be a table")

    head = raw.get("scenario")
    if head is None:
        raise fail("scenario", "missing table")
    _check_types(head, _SCENARIO_KEYS, "scenario", fail)
    for required in ("name", "plant"):
        if required not in head:
            raise fail(f"scenario.{required}", "missing")
    if not _NAME.fullmatch(head["name"]):  # it names the default run folder: a name, never a path
        raise fail("scenario.name", f"{head['name']!r} is not a name (letters, digits, '_', '-', '.'; not a path)")
    plant = head["plant"]
    if plant not in PLANTS:
        raise fail("scenario.plant", f"{plant!r} is not one of {PLANTS}")
    fly_on = head.get("fly_on", "estimate")
    if fly_on not in FLY_ON:
        raise fail("scenario.fly_on", f"{fly_on!r} is not one of {FLY_ON}")
    rates = {
        key: float(head.get(key, default))
        for key, default in (("imu_rate_hz", 200.0), ("physics_rate_hz", 400.0), ("controller_rate_hz", 40.0))
    }
    for key, rate in rates.items():
        if not (math.isfinite(rate) and rate > 0):
            raise fail(f"scenario.{key}", f"must be a positive rate, got {rate}")
        if rate > RATE_LIMITS_HZ[key]:
            raise fail(f"scenario.{key}", f"{rate:g} Hz is beyond the plausible {RATE_LIMITS_HZ[key]:g} Hz")
    for fast, slow in (("physics_rate_hz", "imu_rate_hz"), ("imu_rate_hz", "controller_rate_hz")):
        ratio = rates[fast] / rates[slow]
        if abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1:
            raise fail(f"scenario.{slow}", f"{rates[slow]} Hz must divide {fast} = {rates[fast]} Hz")

    estimator_fmu = None
    if "estimator_fmu" in head:
        from fastrot.estimator import check_estimator_fmu

        estimator_fmu = (path.parent / head["estimator_fmu"]).resolve()
        if not estimator_fmu.is_file():
            raise fail("scenario.estimator_fmu", f"no such FMU: {estimator_fmu}")
        try:
            check_estimator_fmu(estimator_fmu)
        except ValueError as error:
            raise fail("scenario.estimator_fmu", f"{estimator_fmu}: {error}") from None

    phases_raw = raw.get("phases")
    if not isinstance(phases_raw, list) or not phases_raw:
        raise fail("phases", "at least one [[phases]] entry is needed")
    phases = [_parse_phase(index, entry, fail) for index, entry in enumerate(phases_raw)]
    names = [phase.name for phase in phases]
    if len(set(names)) != len(names):
        raise fail("phases", f"phase names must be unique, got {names}")

    shadows = raw.get("shadows", {})
    for name, overrides in shadows.items():
        if not isinstance(overrides, dict):
            raise fail(f"shadows.{name}", "must be a table of estimator parameters")
    telemetry = raw.get("telemetry", {})
    if set(telemetry) - {"rates"}:
        raise fail(f"telemetry.{sorted(set(telemetry) - {'rates'})[0]}", "unknown key (expected rates)")
    _check_recording_fits(head, rates["imu_rate_hz"], phases, len(shadows), bool(head.get("truth_reference")), fail)
    thresholds = [
        threshold
        for metric, rule in raw.get("thresholds", {}).items()
        for threshold in _parse_thresholds(metric, rule, fail)
    ]

    return Scenario(
        path=path,
        name=head["name"],
        description=head.get("description", ""),
        plant=plant,
        seed=int(head.get("seed", 0)),
        imu_rate_hz=rates["imu_rate_hz"],
        physics_rate_hz=rates["physics_rate_hz"],
        controller_rate_hz=rates["controller_rate_hz"],
        fly_on=fly_on,
        truth_reference=bool(head.get("truth_reference", False)),
        phases=phases,
        estimator_fmu=estimator_fmu,
        plant_config=copy.deepcopy(raw.get(plant, {})),
        sensors=copy.deepcopy(raw.get("sensors", {})),
        controller=copy.deepcopy(raw.get("controller", {})),
        estimator=copy.deepcopy(raw.get("estimator", {})),
        shadows=copy.deepcopy(shadows),
        thresholds=thresholds,
        telemetry=copy.deepcopy(raw.get("telemetry", {})),
        raw=raw,
    )


def _check_recording_fits(head: dict, imu_rate_hz: float, phases: list, shadows: int, reference: bool, fail) -> None:
    """Refuse, before anything flies, a run whose series would not fit the recording cap."""
    cap_mb = head.get("max_recording_mb", DEFAULT_MAX_RECORDING_MB)
    if not (math.isfinite(cap_mb) and cap_mb > 0):
        raise fail("scenario.max_recording_mb", f"must be a positive number of megabytes, got {cap_mb}")
    rows = sum(phase.duration_s for phase in phases) * imu_rate_hz + 1
    size_mb = rows * (_ROW_BYTES + _ESTIMATOR_ROW_BYTES * (1 + shadows)) / 1e6
    if reference:  # the truth-flown reference is recorded too, without the shadows
        size_mb += rows * (_ROW_BYTES + _ESTIMATOR_ROW_BYTES) / 1e6
    if size_mb > cap_mb:
        raise fail("phases", f"the run would record about {size_mb:,.0f} MB, over the {cap_mb:g} MB cap "
                             "(shorten the phases, or raise it with --set scenario.max_recording_mb=N)")


def _check_types(table: dict, schema: dict, where: str, fail) -> None:
    for key, value in table.items():
        if key not in schema:
            raise fail(f"{where}.{key}", f"unknown key (expected one of {', '.join(schema)})")
        expected = schema[key]
        # bool is an int in Python; a TOML boolean where a number is expected is a mistake
        if not isinstance(value, expected) or (isinstance(value, bool) and expected is not bool):
            raise fail(f"{where}.{key}", f"expected {_type_name(expected)}, got {type(value).__name__} {value!r}")


def _type_name(expected) -> str:
    if isinstance(expected, tuple):
        return "a number"
    return {str: "a string", int: "an integer", bool: "true or false", list: "an array", dict: "a table"}[expected]


def _parse_phase(index: int, entry: Any, fail) -> Phase:
    where = f"phases[{index}]"
    if not isinstance(entry, dict):
        raise fail(where, "must be a table")
    _check_types(entry, _PHASE_KEYS, where, fail)
    if "name" not in entry:
        raise fail(f"{where}.name", "missing")
    where = f"phases[{index}] ({entry['name']})"
    if "duration_s" not in entry:
        raise fail(f"{where}.duration_s", "missing (a phase with an `until` condition still needs a time limit)")
    duration = float(entry["duration_s"])
    if not (math.isfinite(duration) and 0 < duration <= MAX_PHASE_S):
        raise fail(f"{where}.duration_s", f"must be positive and at most {MAX_PHASE_S:g} s, got {duration}")
    mode = entry.get("mode", "stabilize")
    if mode not in MODES:
        raise fail(f"{where}.mode", f"{mode!r} is not one of {MODES}")
    stick = entry.get("stick", [0.0, 0.0, 0.0])
    if len(stick) != 3 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in stick):
        raise fail(f"{where}.stick", f"must be [aileron, elevator, rudder], got {stick!r}")
    if not all(-1.0 <= v <= 1.0 for v in stick):
        raise fail(f"{where}.stick", f"values must lie in [-1, 1], got {stick!r}")
    phase = Phase(
        name=entry["name"],
        duration_s=duration,
        mode=mode,
        stick=tuple(float(v) for v in stick),
        fast_rotation=entry.get("fast_rotation", False),
    )
    until = entry.get("until")
    if until is not None:
        unknown = set(until) - {"signal", "above", "below"}
        if unknown:
            raise fail(f"{where}.until.{sorted(unknown)[0]}", "unknown key (expected signal, above, below)")
        signal = until.get("signal")
        if signal not in CONDITION_SIGNALS:
            raise fail(f"{where}.until.signal", f"{signal!r} is not one of {CONDITION_SIGNALS}")
        bounds = [key for key in ("above", "below") if key in until]
        if len(bounds) != 1:
            raise fail(f"{where}.until", "needs exactly one of `above` or `below`")
        bound = until[bounds[0]]
        if isinstance(bound, bool) or not isinstance(bound, (int, float)):
            raise fail(f"{where}.until.{bounds[0]}", f"expected a number, got {bound!r}")
        phase.until_signal = signal
        setattr(phase, f"until_{bounds[0]}", float(bound))
    return phase


def _parse_thresholds(metric: str, rule: Any, fail) -> list[Threshold]:
    """One threshold per rule of `metric`'s table (several rules may bound the same metric)."""
    where = f"thresholds.{metric!r}"
    usage = '{ max = x }, { min = x }, { equals = v }, { max_metric = "path", margin = x } or several of them'
    if not isinstance(rule, dict) or not set(rule) - {"margin"}:
        raise fail(where, f"must be a table of rules: {usage}")
    margin = rule.get("margin", 0.0)
    if "margin" in rule and "max_metric" not in rule:
        raise fail(f"{where}.margin", "only goes with max_metric")
    if isinstance(margin, bool) or not isinstance(margin, (int, float)) or not math.isfinite(margin):
        raise fail(f"{where}.margin", f"expected a finite number, got {margin!r}")
    thresholds = []
    for kind, value in rule.items():
        if kind == "margin":
            continue
        if kind not in ("max", "min", "equals", "max_metric"):
            raise fail(f"{where}.{kind}", f"unknown rule (expected {usage})")
        if kind == "max_metric" and not isinstance(value, str):
            raise fail(f"{where}.{kind}", f"expected the dotted path of another metric, got {value!r}")
        if kind in ("max", "min") and (isinstance(value, bool) or not isinstance(value, (int, float))
                                       or not math.isfinite(value)):
            raise fail(f"{where}.{kind}", f"expected a finite number, got {value!r}")
        thresholds.append(Threshold(metric=metric, kind=kind, value=value,
                                    margin=float(margin) if kind == "max_metric" else 0.0))
    return thresholds


def _apply_override(path: Path, raw: dict, override: str) -> None:
    """Apply one `--set dotted.key=value` override; the value is parsed as TOML (bare words as strings)."""
    key, separator, text = override.partition("=")
    if not separator or not key.strip():
        raise ScenarioError(f"{path}: --set {override!r}: expected key=value")
    try:
        value = tomllib.loads(f"value = {text}")["value"]
    except tomllib.TOMLDecodeError:
        value = text
    parts = key.strip().split(".")
    table = raw
    for part in parts[:-1]:
        if isinstance(table, list):  # an array of tables: [[phases]] by name or position
            table = _array_entry(path, override, table, part)
        else:
            table = table.setdefault(part, {})
        if not isinstance(table, (dict, list)) or (isinstance(table, list) and not all(isinstance(e, dict) for e in table)):
            raise ScenarioError(f"{path}: --set {override!r}: {part} is not a table")
    if isinstance(table, list):
        raise ScenarioError(f"{path}: --set {override!r}: {parts[-2] if len(parts) > 1 else parts[-1]} is an array "
                            "of tables; name an entry and a key in it")
    table[parts[-1]] = value


def _array_entry(path: Path, override: str, entries: list, part: str) -> dict:
    named = [entry for entry in entries if entry.get("name") == part]
    if len(named) == 1:
        return named[0]
    if part.isdigit() and int(part) < len(entries):
        return entries[int(part)]
    names = ", ".join(str(entry.get("name")) for entry in entries)
    raise ScenarioError(f"{path}: --set {override!r}: no entry {part!r} (names: {names}; or 0 to {len(entries) - 1})")
