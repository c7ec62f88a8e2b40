"""A campaign's rows on disk: appended as runs finish, read back to resume, written as Parquet.

`rows.jsonl` is the journal: one JSON object per finished run, appended and flushed to disk as
each run finishes, so that a killed client, worker or machine loses no finished run. A line cut
short by a kill is ignored on reading (that run is flown again). `results.parquet` is written
from the journal (to a temporary name, then renamed), for pandas, polars, DuckDB or Arrow.

A row is flat: `index`, `seed`, `status`, `status_reason`, `passed`, `worst_ratio`, the drawn
parameters as `param.<key>` (a vector's components as `param.<key>[i]`, a matrix's as
`param.<key>[i][j]`), every metric of metrics.json as its dotted path (`metric.<path>`; list
elements by position, as thresholds name them), and each threshold's verdict as
`verdict.<metric> <rule>` (true when it held).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Iterable

JOURNAL = "rows.jsonl"
PARQUET = "results.parquet"
# Per-run timings differ between any two flights of the same run; rows compare without them.
TIMING_KEYS = ("metric.wall_time_s", "metric.realtime_factor", "wall_time_s", "worker", "attempts")


def flatten(value: Any, prefix: str, into: dict) -> dict:
    """Nested dicts and lists as {dotted.path: scalar}; numbers as floats (one Arrow type per column)."""
    if isinstance(value, dict):
        for key, child in value.items():
            flatten(child, f"{prefix}.{key}" if prefix else str(key), into)
    elif isinstance(value, (list, tuple)):
        for index, child in enumerate(value):
            flatten(child, f"{prefix}.{index}", into)
    else:
        into[prefix] = _scalar(value)
    return into


def _scalar(value: Any):
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return value
    if isinstance(value, (int, float)):
        return float(value)
    try:  # NumPy scalars
        return _scalar(value.item())
    except AttributeError:
        return str(value)


def parameter_columns(values: dict) -> dict:
    columns = {}

    def walk(value, name):
        if isinstance(value, (list, tuple)):
            for index, child in enumerate(value):
                walk(child, f"{name}[{index}]")
        else:
            columns[f"param.{name}"] = _scalar(value)

    for key, value in values.items():
        walk(value, key)
    return columns


def threshold_ratio(verdict: dict) -> float:
    """How far a threshold's value is from its limit, as value/limit for a max (> 1 failed) and
    limit/value for a min; 0 or 2 for an equality. The run's worst ratio orders its runs."""
    value = verdict.get("value")
    if not verdict["passed"] and not isinstance(value, (int, float)):
        return math.inf
    if "max" in verdict:
        limit = verdict["max"]
        return _ratio(value, limit) if limit > 0 else (0.0 if value <= limit else math.inf)
    if "min" in verdict:
        limit = verdict["min"]
        return _ratio(limit, value) if value > 0 else (0.0 if value >= limit else math.inf)
    if "max_metric" in verdict:
        limit = verdict.get("limit")
        if isinstance(limit, (int, float)) and limit > 0:
            return _ratio(value, limit)
    return 0.0 if verdict["passed"] else 2.0


def _ratio(numerator, denominator) -> float:
    if isinstance(numerator, bool) or not isinstance(numerator, (int, float)):
        return math.inf
    return float(numerator) / float(denominator) if denominator else math.inf


def make_row(spec, metrics: dict, wall_time_s: float, worker: str, attempts: int = 1) -> dict:
    """The flat row of a flown run (`metrics` as compute_metrics gives it)."""
    row = {"index": spec.index, "seed": spec.seed, "status": metrics.get("status", "error"),
           "status_reason": metrics.get("status_reason", ""), "passed": bool(metrics.get("passed", False))}
    verdicts = metrics.get("thresholds", [])
    ratios = [threshold_ratio(verdict) for verdict in verdicts]
    worst = max(ratios, default=0.0)
    if row["status"] != "completed":
        worst = math.inf
    row["worst_ratio"] = worst  # +inf: a threshold not measured, or a run that did not complete
    row["worst_threshold"] = verdicts[ratios.index(max(ratios))]["metric"] if ratios else None
    row.update(parameter_columns(spec.values))
    row["overrides"] = json.dumps(list(spec.overrides))
    # provenance is the campaign's (campaign.json), the same for every run of one machine
    body = {key: value for key, value in metrics.items() if key not in ("thresholds", "overrides", "provenance")}
    row.update(flatten(body, "metric", {}))
    for verdict in verdicts:
        rule = next(kind for kind in ("max", "min", "equals", "max_metric") if kind in verdict)
        row[f"verdict.{verdict['metric']} {rule}"] = bool(verdict["passed"])
    row["wall_time_s"] = float(wall_time_s)
    row["worker"] = worker
    row["attempts"] = attempts
    return row


def error_row(spec, reason: str, worker: str = "", attempts: int = 1) -> dict:
    """The row of a run that returned nothing (its worker died, or the task failed outside the flight)."""
    return make_row(spec, {"status": "error", "status_reason": reason, "passed": False}, 0.0, worker, attempts)


class Journal:
    """rows.jsonl: append a row durably; read back what finished."""

    def __init__(self, folder: Path) -> None:
        self.path = folder / JOURNAL
        self._file = None

    def read(self) -> dict[int, dict]:
        """{index: row} of every whole line; later lines of an index win (there are none unless edited)."""
        rows: dict[int, dict] = {}
        if not self.path.exists():
            return rows
        with self.path.open("rb") as file:
            for line in file:
                if not line.endswith(b"\n"):
                    break  # cut short by a kill: that run is flown again
                try:
                    row = json.loads(line)
                except ValueError:
                    continue
                if isinstance(row, dict) and isinstance(row.get("index"), int) and row.get("status") != "interrupted":
                    rows[row["index"]] = row
        return rows

    def repair(self) -> None:
        """Drop a last line cut short by a kill, so that appending starts on a line of its own."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            with self.path.open("r+b") as file:
                file.truncate(data.rfind(b"\n") + 1)

    def append(self, row: dict) -> None:
        if self._file is None:
            self.repair()
            self._file = self.path.open("ab")
        self._file.write((json.dumps(row, default=str) + "\n").encode())
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


def write_parquet(folder: Path, rows: Iterable[dict]) -> Path:
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = sorted(rows, key=lambda row: row["index"])
    columns: dict[str, None] = {}
    for row in rows:
        columns.update(dict.fromkeys(row))
    table = pa.Table.from_pylist([{name: row.get(name) for name in columns} for row in rows])
    path = folder / PARQUET
    temporary = folder / f".{PARQUET}.{os.getpid()}.tmp"
    pq.write_table(table, temporary)
    os.replace(temporary, path)
    return path


def comparable(row: dict) -> dict:
    """The row without the keys that differ between two flights of the same run (timings, worker)."""
    return {key: value for key, value in row.items() if key not in TIMING_KEYS}
