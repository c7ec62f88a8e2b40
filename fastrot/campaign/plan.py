"""A campaign: one scenario flown many times, with some of its keys drawn for every run.

It is declared by a `[campaign]` table, either in the scenario file itself or in a campaign file
that names the scenario:

    [campaign]
    scenario = "../scenarios/rolling_dive.toml"   # campaign files only; relative to this file
    name = "rolling_dive_envelope"                # default: the file's stem
    description = "..."
    seed = 2026                                   # the seed of the draws (default 0)
    runs = 200                                    # default for --runs
    envelope = ["mpu6000", "power_up_tilt"]       # named draw tables (fastrot/campaign/draws.py)

    [campaign.draws]                              # on top of the envelopes; a key here replaces theirs
    "glider.initial.airspeed_mps" = { uniform = [13.0, 17.0] }
    "phases.roll.stick" = { choice = [[0.85, -0.194, 0.0], [-0.85, -0.194, 0.0]] }

    [campaign.thresholds]                         # over the whole campaign
    pass_rate_min = 0.95
    "attitude_error_deg.rotation_settled.max" = { p95_max = 3.0 }   # or p50_max, p99_min, ...
    percentile_of_thresholds = 95   # every max (min) threshold of the scenario, held by the runs'
                                    # 95th (5th) percentile

With no [campaign.thresholds], a campaign passes when every run passes.

Run i flies the scenario with `--seed run_seed(seed, i)` and one `--set key=value` per drawn key:
exactly what `fastrot run` takes, so each run can be flown again alone (`reproduction`).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fastrot.campaign.draws import ENVELOPES, Draw, DrawError, check_same, draw_run, run_seed
from fastrot.scenario import Scenario, ScenarioError, load_scenario, parse_toml, read_toml_text

_CAMPAIGN_KEYS = {"scenario", "name", "description", "seed", "runs", "envelope", "draws", "thresholds"}
_PERCENTILE_RULE = re.compile(r"^p(\d{1,2}(?:\.\d+)?|100)_(max|min)$")


@dataclass(frozen=True)
class CampaignThreshold:
    """`statistic` of `metric` over the runs (a percentile, or the pass rate) against `limit`."""

    metric: str  # "passed" for the pass rate
    statistic: str  # "p95", or "rate"
    kind: str  # "max" or "min"
    limit: float

    @property
    def label(self) -> str:
        if self.metric == "passed":
            return f"pass_rate_{self.kind}"
        return f"{self.metric} {self.statistic}_{self.kind}"


@dataclass(frozen=True)
class RunSpec:
    index: int
    seed: int
    values: dict  # key -> drawn value
    overrides: tuple[str, ...]  # the `--set` strings


@dataclass
class Campaign:
    path: Path  # the file that declares it
    scenario_path: Path
    scenario_text: str
    name: str
    description: str
    seed: int
    runs: int | None
    envelopes: list[str]
    draws: list[Draw]
    thresholds: list[CampaignThreshold] = field(default_factory=list)

    def run(self, index: int) -> RunSpec:
        values = draw_run(self.draws, self.seed, index)
        overrides = tuple(f"{key}={toml_value(value)}" for key, value in values.items())
        return RunSpec(index=index, seed=run_seed(self.seed, index), values=values, overrides=overrides)

    def scenario(self, spec: RunSpec) -> Scenario:
        return load_scenario(self.scenario_path, overrides=list(spec.overrides), seed=spec.seed,
                             text=self.scenario_text)

    def reproduction(self, spec: RunSpec, out: str | None = None) -> str:
        """The `fastrot run` command line that flies run `spec` alone."""
        words = ["fastrot", "run", _shown(self.scenario_path), "--seed", str(spec.seed)]
        for override in spec.overrides:
            words += ["--set", override]
        if out:
            words += ["--out", out]
        return shlex.join(words)

    @property
    def identity(self) -> str:
        """A digest of everything that decides the runs' numbers (a results folder is kept per identity)."""
        declared = {
            "scenario": tomllib.loads(self.scenario_text),  # its values: a comment changes no run
            "seed": self.seed,
            "draws": [[draw.key, repr(draw.tree), draw.same] for draw in self.draws],
        }
        return hashlib.sha256(json.dumps(declared, sort_keys=True).encode()).hexdigest()[:16]


def _shown(path: Path) -> str:
    """A path as a user would type it here: relative to the working folder when it lies inside it."""
    try:
        return str(path.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def toml_value(value: Any) -> str:
    """A TOML literal that reads back as exactly `value` (floats by their shortest repr)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise DrawError(f"a drawn value is not finite: {value!r}")
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(element) for element in value) + "]"
    raise DrawError(f"cannot write {value!r} as a TOML value")


def is_campaign_file(path: str | Path) -> bool:
    """A campaign file: a [campaign] table that names its scenario, and no [scenario] of its own."""
    try:
        raw = parse_toml(Path(path), read_toml_text(Path(path)))
    except ScenarioError:
        return False
    return isinstance(raw.get("campaign"), dict) and "scenario" not in raw


def load_campaign(path: str | Path) -> Campaign:
    """Read the campaign a scenario's or a campaign file's [campaign] table declares, or raise ScenarioError."""
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"{path}: no such file")
    raw = parse_toml(path, read_toml_text(path))

    def fail(key: str, message: str) -> ScenarioError:
        return ScenarioError(f"{path}: campaign.{key}: {message}" if key else f"{path}: campaign: {message}")

    table = raw.get("campaign")
    if not isinstance(table, dict):
        raise fail("", "no [campaign] table")
    unknown = set(table) - _CAMPAIGN_KEYS
    if unknown:
        raise fail(sorted(unknown)[0], f"unknown key (expected one of {', '.join(sorted(_CAMPAIGN_KEYS))})")
    if "scenario" in raw:  # the [campaign] table of a scenario file
        if "scenario" in table:
            raise fail("scenario", "a scenario file's own [campaign] flies that scenario; name none")
        scenario_path = path
    else:
        if not isinstance(table.get("scenario"), str):
            raise fail("scenario", "a campaign file must name its scenario file (a path relative to it)")
        scenario_path = (path.parent / table["scenario"]).resolve()
        if not scenario_path.is_file():
            raise fail("scenario", f"no such scenario file: {scenario_path}")
    seed = table.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise fail("seed", f"expected a non-negative integer, got {seed!r}")
    runs = table.get("runs")
    if runs is not None and (isinstance(runs, bool) or not isinstance(runs, int) or runs < 1):
        raise fail("runs", f"expected a positive integer, got {runs!r}")
    for key in ("name", "description"):
        if key in table and not isinstance(table[key], str):
            raise fail(key, f"expected a string, got {table[key]!r}")
    envelopes = table.get("envelope", [])
    envelopes = [envelopes] if isinstance(envelopes, str) else envelopes
    if not isinstance(envelopes, list) or not all(isinstance(e, str) for e in envelopes):
        raise fail("envelope", f"expected a name or an array of names, got {envelopes!r}")
    declared: dict[str, Any] = {}
    for name in envelopes:
        if name not in ENVELOPES:
            raise fail("envelope", f"unknown envelope {name!r} (known: {', '.join(ENVELOPES)})")
        declared.update(ENVELOPES[name])
    own = table.get("draws", {})
    if not isinstance(own, dict):
        raise fail("draws", "must be a table of key = distribution")
    declared.update(own)
    if not declared:
        raise fail("draws", "nothing is drawn (no envelope and no draws)")
    try:
        draws = [Draw(key, spec) for key, spec in declared.items()]
        check_same(draws)
    except DrawError as error:
        raise ScenarioError(f"{path}: campaign.draws.{error}") from None
    thresholds = _parse_thresholds(table.get("thresholds", {}), fail)
    campaign = Campaign(
        path=path, scenario_path=scenario_path, scenario_text=scenario_path.read_text(),
        name=table.get("name", path.stem), description=table.get("description", ""), seed=seed, runs=runs,
        envelopes=envelopes, draws=draws, thresholds=thresholds,
    )
    scenario = _check_first_run(campaign, fail)
    percentile = table.get("thresholds", {}).get("percentile_of_thresholds")
    if percentile is not None:
        campaign.thresholds += _percentile_thresholds(scenario, float(percentile), campaign.thresholds)
    if not campaign.thresholds:
        campaign.thresholds = [CampaignThreshold("passed", "rate", "min", 1.0)]
    return campaign


def _percentile_thresholds(scenario: Scenario, percentile: float, declared: list) -> list[CampaignThreshold]:
    """The scenario's max (min) thresholds as limits on the runs' upper (lower) percentile."""
    named = {(t.metric, t.kind) for t in declared}
    found = []
    for threshold in scenario.thresholds:
        if threshold.kind not in ("max", "min") or (threshold.metric, threshold.kind) in named:
            continue
        q = percentile if threshold.kind == "max" else 100.0 - percentile
        found.append(CampaignThreshold(threshold.metric, f"p{q:g}", threshold.kind, float(threshold.value)))
    return found


def _parse_thresholds(table: Any, fail) -> list[CampaignThreshold]:
    if not isinstance(table, dict):
        raise fail("thresholds", "must be a table")
    thresholds = []
    for key, rule in table.items():
        if key == "percentile_of_thresholds":
            if isinstance(rule, bool) or not isinstance(rule, (int, float)) or not 50 <= rule <= 100:
                raise fail(f"thresholds.{key}", f"expected a percentile from 50 to 100, got {rule!r}")
            continue  # expanded against the scenario's thresholds once it is loaded
        if key in ("pass_rate_min", "pass_rate_max"):
            if isinstance(rule, bool) or not isinstance(rule, (int, float)) or not 0.0 <= rule <= 1.0:
                raise fail(f"thresholds.{key}", f"expected a fraction in [0, 1], got {rule!r}")
            thresholds.append(CampaignThreshold("passed", "rate", key.rsplit("_", 1)[1], float(rule)))
            continue
        if not isinstance(rule, dict) or not rule:
            raise fail(f"thresholds.{key!r}", f"expected a table such as {{ p95_max = 3.0 }}, got {rule!r}")
        for statistic, limit in rule.items():
            match = _PERCENTILE_RULE.match(statistic)
            if not match:
                raise fail(f"thresholds.{key!r}.{statistic}", "unknown rule (expected pNN_max or pNN_min, "
                                                               "e.g. p95_max)")
            if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not math.isfinite(limit):
                raise fail(f"thresholds.{key!r}.{statistic}", f"expected a finite number, got {limit!r}")
            thresholds.append(CampaignThreshold(key, f"p{match.group(1)}", match.group(2), float(limit)))
    return thresholds


def _check_first_run(campaign: Campaign, fail) -> Scenario:
    """Every drawn key must land somewhere the scenario reads: check run 0 before flying any."""
    from fastrot.sensors import resolve_config

    spec = campaign.run(0)
    try:
        scenario = campaign.scenario(spec)
    except ScenarioError as error:
        raise ScenarioError(f"{campaign.path}: campaign.draws: run 0 does not load: {error}") from None
    try:
        resolve_config(scenario.sensors, np.random.default_rng(0))
    except ValueError as error:
        raise ScenarioError(f"{campaign.path}: campaign.draws: run 0's [sensors]: {error}") from None
    for key in spec.values:
        head = key.split(".", 1)[0]
        if head in ("glider", "turntable") and head != scenario.plant:
            raise fail(f"draws.{key!r}", f"the scenario flies a {scenario.plant}, which reads no [{head}]")
    return scenario
