"""Distributions over scenario keys, the envelope presets, and the draws of one run.

A draw table maps a dotted scenario key (the keys of `fastrot run --set`) to a distribution:

    { uniform = [low, high] }
    { normal = [mean, std] }
    { truncnormal = [mean, std, low, high] }
    { loguniform = [low, high] }                      (0 < low < high)
    { choice = [a, b, ...], weights = [...] }          (any TOML values; weights optional)

Vectors and matrices are drawn per component in either of two ways: an array (or nested arrays)
whose elements are distributions or constants, e.g. `[{ choice = [0.85, -0.85] }, -0.194, 0.0]`,
or one distribution with `shape = [3]` or `shape = [3, 3]`, each component drawn on its own
(`diagonal = x` fixes a square matrix's diagonal, as cross-axis terms need).

`{ same = "other.key" }` takes the value drawn for another key of the same run: a board's tilt on a
turntable and the power-up tilt its offsets were zeroed at are one angle.

Every run draws from generators of its own: key k of run i uses `SeedSequence(seed, spawn_key=(i,
crc32(k)))` and the run's scenario seed comes from `spawn_key=(i,)`, so a run's numbers depend on
the campaign seed, its index and the key alone: not on the order runs are flown in, on the
worker, or on which other keys are drawn.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

KINDS = ("uniform", "normal", "truncnormal", "loguniform", "choice")
_ARITY = {"uniform": 2, "normal": 2, "truncnormal": 4, "loguniform": 2}
_MILLI_G = 9.80665e-3


class DrawError(ValueError):
    """A distribution that cannot be drawn; the message names the key (the caller adds the file)."""


@dataclass(frozen=True)
class Distribution:
    kind: str
    arguments: tuple
    weights: tuple | None = None

    def sample(self, generator: np.random.Generator) -> Any:
        a = self.arguments
        if self.kind == "uniform":
            return float(generator.uniform(a[0], a[1]))
        if self.kind == "normal":
            return float(generator.normal(a[0], a[1]))
        if self.kind == "loguniform":
            return float(math.exp(generator.uniform(math.log(a[0]), math.log(a[1]))))
        if self.kind == "truncnormal":
            return _truncated_normal(generator, *a)
        index = int(generator.choice(len(a), p=self.weights))
        return a[index]

    @property
    def bounds(self) -> tuple[float, float] | None:
        """The support's bounds, where it has them (for tests and the summary)."""
        if self.kind in ("uniform", "loguniform"):
            return self.arguments
        if self.kind == "truncnormal":
            return self.arguments[2], self.arguments[3]
        return None


def _truncated_normal(generator: np.random.Generator, mean: float, std: float, low: float, high: float) -> float:
    """Inverse-CDF sampling: one uniform per draw, so the stream stays aligned whatever the bounds."""
    from scipy.special import ndtr, ndtri

    lower, upper = ndtr((low - mean) / std), ndtr((high - mean) / std)
    value = mean + std * float(ndtri(lower + generator.uniform() * (upper - lower)))
    return min(max(value, low), high)


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def parse_distribution(key: str, spec: dict) -> Distribution:
    kinds = [kind for kind in KINDS if kind in spec]
    extra = set(spec) - set(KINDS) - {"weights", "shape", "diagonal"}
    if len(kinds) != 1 or extra:
        raise DrawError(f"{key}: expected exactly one of {', '.join(KINDS)} (with optional weights, shape, "
                        f"diagonal), got {spec!r}")
    kind = kinds[0]
    arguments = spec[kind]
    if not isinstance(arguments, list) or not arguments:
        raise DrawError(f"{key}: {kind} takes an array, got {arguments!r}")
    if "weights" in spec and kind != "choice":
        raise DrawError(f"{key}: weights only go with choice")
    if kind == "choice":
        weights = spec.get("weights")
        if weights is not None:
            if (not isinstance(weights, list) or len(weights) != len(arguments)
                    or not all(_number(w) and w >= 0 for w in weights) or sum(weights) <= 0):
                raise DrawError(f"{key}: weights must be {len(arguments)} non-negative numbers, got {weights!r}")
            total = float(sum(weights))
            weights = tuple(float(w) / total for w in weights)
        return Distribution(kind, tuple(arguments), weights)
    if len(arguments) != _ARITY[kind] or not all(_number(v) for v in arguments):
        names = {"uniform": "[low, high]", "normal": "[mean, std]", "truncnormal": "[mean, std, low, high]",
                 "loguniform": "[low, high]"}[kind]
        raise DrawError(f"{key}: {kind} takes {names} as finite numbers, got {arguments!r}")
    arguments = tuple(float(v) for v in arguments)
    if kind in ("uniform", "loguniform") and not arguments[0] < arguments[1]:
        raise DrawError(f"{key}: {kind} needs low < high, got {list(arguments)}")
    if kind == "loguniform" and arguments[0] <= 0:
        raise DrawError(f"{key}: loguniform needs 0 < low, got {list(arguments)}")
    if kind in ("normal", "truncnormal") and arguments[1] <= 0:
        raise DrawError(f"{key}: {kind} needs std > 0, got {list(arguments)}")
    if kind == "truncnormal" and not arguments[2] < arguments[3]:
        raise DrawError(f"{key}: truncnormal needs low < high, got {list(arguments)}")
    return Distribution(kind, arguments)


class Draw:
    """One key's declared draw: a tree of Distributions and constants of the value's shape."""

    def __init__(self, key: str, spec: Any) -> None:
        self.key = key
        self.same = None
        if isinstance(spec, dict) and "same" in spec:
            if set(spec) != {"same"} or not isinstance(spec["same"], str):
                raise DrawError(f"{key}: same takes the name of another drawn key and nothing else, got {spec!r}")
            self.same, self.tree = spec["same"], None
            return
        self.tree = self._parse(key, spec)

    def _parse(self, where: str, spec: Any):
        if isinstance(spec, dict):
            distribution = parse_distribution(where, spec)
            shape = spec.get("shape")
            if shape is None:
                if "diagonal" in spec:
                    raise DrawError(f"{where}: diagonal goes with shape = [n, n]")
                return distribution
            if (not isinstance(shape, list) or not 1 <= len(shape) <= 2
                    or not all(isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= 16 for n in shape)):
                raise DrawError(f"{where}: shape must be [n] or [n, m] (1 to 16 each), got {shape!r}")
            diagonal = spec.get("diagonal")
            if diagonal is not None and (len(shape) != 2 or shape[0] != shape[1] or not _number(diagonal)):
                raise DrawError(f"{where}: diagonal needs a square shape and a number, got {diagonal!r}")
            if len(shape) == 1:
                return [distribution] * shape[0]
            return [[float(diagonal) if diagonal is not None and i == j else distribution for j in range(shape[1])]
                    for i in range(shape[0])]
        if isinstance(spec, list):
            if not spec:
                raise DrawError(f"{where}: an empty array draws nothing")
            return [self._parse(f"{where}[{index}]", element) for index, element in enumerate(spec)]
        if isinstance(spec, (bool, str)) or _number(spec):
            return spec  # a constant component
        raise DrawError(f"{where}: expected a distribution table, an array of them, or a constant, got {spec!r}")

    def distributions(self) -> list[tuple[str, Distribution]]:
        if self.same is not None:
            return []
        """(component name, distribution) for every drawn component, in drawing order."""
        found = []

        def walk(node, name):
            if isinstance(node, Distribution):
                found.append((name, node))
            elif isinstance(node, list):
                for index, child in enumerate(node):
                    walk(child, f"{name}[{index}]")

        walk(self.tree, self.key)
        return found

    def sample(self, generator: np.random.Generator) -> Any:
        def walk(node):
            if isinstance(node, Distribution):
                return node.sample(generator)
            if isinstance(node, list):
                return [walk(child) for child in node]
            return node

        return walk(self.tree)


def _uniform(limit: float) -> dict:
    return {"uniform": [-limit, limit]}


# Named envelopes: the datasheet figures the sensor model cites (fastrot/sensors.py), drawn
# uniformly within ± the limit. Each is a draw table, so a campaign can replace any key of it.
ENVELOPES: dict[str, dict] = {
    # InvenSense PS-MPU-6000A-00 rev. 3.4, tables 6.1 and 6.2: scale ±3 %, cross-axis ±2 %, gyro
    # initial ZRO ±20 °/s, accelerometer zero-g ±50 mg (x, y) / ±80 mg (z). The bias random walks
    # are the sensor model's estimates, drawn within a factor of two either way.
    "mpu6000": {
        "sensors.gyro_scale_pct": {**_uniform(3.0), "shape": [3]},
        "sensors.gyro_cross_axis_pct": {**_uniform(2.0), "shape": [3, 3], "diagonal": 0.0},
        "sensors.gyro_bias_dps": {**_uniform(20.0), "shape": [3]},
        "sensors.gyro_bias_walk_dps_per_sqrt_s": {"loguniform": [0.001, 0.004]},
        "sensors.accel_scale_pct": {**_uniform(3.0), "shape": [3]},
        "sensors.accel_cross_axis_pct": {**_uniform(2.0), "shape": [3, 3], "diagonal": 0.0},
        "sensors.accel_bias_mps2": [_uniform(50 * _MILLI_G), _uniform(50 * _MILLI_G), _uniform(80 * _MILLI_G)],
        "sensors.accel_bias_walk_mps2_per_sqrt_s": {"loguniform": [4e-4, 1.6e-3]},
    },
    # Honeywell HMC5883L: cross-axis sensitivity ±0.2 % FS/gauss, taken as ±0.2 % soft-iron
    # cross terms; the per-axis gain spread after the factory gain setting (±5 %) is an estimate
    # (the datasheet gives self-test limits, not a tolerance), as is a hard-iron offset of up to
    # 5 µT per axis from the airframe.
    "hmc5883l": {
        "sensors.mag_soft_iron": [[{"uniform": [0.95, 1.05]}, _uniform(0.002), _uniform(0.002)],
                                  [_uniform(0.002), {"uniform": [0.95, 1.05]}, _uniform(0.002)],
                                  [_uniform(0.002), _uniform(0.002), {"uniform": [0.95, 1.05]}]],
        "sensors.mag_hard_iron_ut": {**_uniform(5.0), "shape": [3]},
    },
    # The board's attitude while its offsets were zeroed at power up: a degree or two of tilt on
    # the bench or the skid (the seed's board sat 1.5° off level).
    "power_up_tilt": {
        "sensors.power_up_roll_deg": _uniform(2.0),
        "sensors.power_up_pitch_deg": _uniform(2.0),
    },
}


def run_generator(seed: int, index: int, key: str | None = None) -> np.random.Generator:
    spawn_key = (index,) if key is None else (index, zlib.crc32(key.encode()))
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=spawn_key))


def run_seed(seed: int, index: int) -> int:
    """The scenario seed of run `index`: a non-negative 31-bit integer."""
    return int(run_generator(seed, index).integers(0, 2**31 - 1))


def check_same(draws: list[Draw]) -> None:
    keys = {draw.key for draw in draws if draw.same is None}
    for draw in draws:
        if draw.same is not None and draw.same not in keys:
            raise DrawError(f"{draw.key}: same = {draw.same!r} names no drawn key (drawn: {', '.join(sorted(keys))})")


def draw_run(draws: list[Draw], seed: int, index: int) -> dict[str, Any]:
    """{key: value} of run `index`, each key from its own generator, in the declared order."""
    values = {draw.key: draw.sample(run_generator(seed, index, draw.key)) for draw in draws if draw.same is None}
    return {draw.key: values[draw.same] if draw.same is not None else values[draw.key] for draw in draws}
