"""What a campaign's rows say: pass rate, percentiles, failures, worst runs, what explains them.

`summarise` returns the numbers (and the campaign-level verdicts); `write_summary` writes
summary.md and the plots (cdfs.png: the distribution of each thresholded metric against its
threshold; sensitivity.png: the worst threshold ratio against the drawn parameters that explain
it best).
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path

import numpy as np

PERCENTILES = (50, 95, 99)


def wilson_interval(successes: int, trials: int, z: float = 1.959964) -> tuple[float, float]:
    """The 95 % Wilson score interval of a binomial proportion (sound at 0 and at 100 %)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def _badness(row: dict) -> float:
    ratio = row.get("worst_ratio")
    return math.inf if ratio is None else float(ratio)


def worst_rows(rows, count: int) -> list[dict]:
    """The `count` runs furthest past (or nearest to) a threshold; errors first."""
    return sorted(rows, key=lambda row: (-_badness(row), row["index"]))[:count]


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def run_thresholds(campaign) -> list:
    """The scenario's own (run-level) thresholds: the same for every run, whatever is drawn."""
    return campaign.scenario(campaign.run(0)).thresholds


def metric_values(rows, metric: str) -> np.ndarray:
    values = [row.get(f"metric.{metric}") for row in rows]
    return np.array([float(v) for v in values if _number(v)])


def percentile_table(rows, metrics) -> list[dict]:
    table = []
    for metric, rule in metrics:
        values = metric_values(rows, metric)
        flags = [row.get(f"metric.{metric}") for row in rows if isinstance(row.get(f"metric.{metric}"), bool)]
        entry = {"metric": metric, "rule": rule, "measured": int(values.size) + len(flags), "true": sum(flags)}
        for q in PERCENTILES:
            entry[f"p{q}"] = float(np.percentile(values, q)) if values.size else None
        entry["max"] = float(values.max()) if values.size else None
        entry["min"] = float(values.min()) if values.size else None
        table.append(entry)
    return table


def statistic(rows, metric: str, name: str, kind: str = "max") -> float | None:
    """A campaign statistic: "rate" of passed runs, or a percentile ("p95") of a metric. A run that
    did not measure the metric counts as beyond the bound (+∞ against a maximum, −∞ a minimum)."""
    rows = list(rows)
    if not rows:
        return None
    if metric == "passed":
        return sum(bool(row["passed"]) for row in rows) / len(rows)
    missing = math.inf if kind == "max" else -math.inf
    values = [row.get(f"metric.{metric}") for row in rows]
    values = np.array([float(v) if _number(v) else missing for v in values])
    return float(np.percentile(values, float(name[1:]), method="higher" if kind == "max" else "lower"))


def campaign_verdicts(rows, thresholds) -> list[dict]:
    verdicts = []
    for threshold in thresholds:
        value = statistic(rows, threshold.metric, threshold.statistic, threshold.kind)
        held = value is not None and (value <= threshold.limit if threshold.kind == "max" else value >= threshold.limit)
        verdicts.append({"threshold": threshold.label, "limit": threshold.limit, "value": value, "passed": bool(held)})
    return verdicts


def sensitivity(rows, limit: int = 8) -> list[dict]:
    """Spearman's rank correlation of each drawn component with the run's worst threshold ratio, and
    the failure rate in its lowest and highest thirds: which parameters explain the failures."""
    from scipy.stats import spearmanr

    if len(rows) < 5:
        return []
    badness = np.array([_badness(row) for row in rows])  # ranks: +inf is simply the worst
    failed = np.array([not row["passed"] for row in rows])
    columns = sorted({column for row in rows for column in row if column.startswith("param.")})
    table = []
    for column in columns:
        values = np.array([row.get(column) if _number(row.get(column)) else np.nan for row in rows], dtype=float)
        usable = np.isfinite(values)
        if usable.sum() < 5 or np.ptp(values[usable]) == 0:
            continue
        rho = float(spearmanr(values[usable], badness[usable]).statistic)
        low, high = np.percentile(values[usable], [100 / 3, 200 / 3])
        table.append({"parameter": column[len("param."):], "rho": rho,
                      "fail_low": float(failed[usable][values[usable] <= low].mean()),
                      "fail_high": float(failed[usable][values[usable] >= high].mean())})
    table.sort(key=lambda entry: -abs(entry["rho"]) if math.isfinite(entry["rho"]) else 0.0)
    return table[:limit]


def categories(rows) -> list[dict]:
    """The failure rate for each value of each drawn parameter that is not a number (a turbulence
    model, a choice of names), and for each of a few distinct values of one that is (a stick's sign)."""
    columns = sorted({column for row in rows for column in row if column.startswith("param.")})
    table = []
    for column in columns:
        values = [row.get(column) for row in rows]
        distinct = sorted({repr(value) for value in values})
        if not 2 <= len(distinct) <= 6 or all(_number(value) for value in values) and len(distinct) > 3:
            continue
        for shown in distinct:
            chosen = [row for row, value in zip(rows, values) if repr(value) == shown]
            table.append({"parameter": column[len("param."):], "value": shown, "runs": len(chosen),
                          "failed": sum(not row["passed"] for row in chosen) / len(chosen)})
    return table


def summarise(rows, campaign) -> dict:
    """The numbers summary.md shows, and the campaign's own verdicts."""
    rows = sorted(rows, key=lambda row: row["index"])
    runs, passed = len(rows), sum(bool(row["passed"]) for row in rows)
    limits = {(t.metric, t.kind): t.value for t in run_thresholds(campaign)}
    metrics = list(limits)
    failures = Counter()
    for row in rows:
        for column, held in row.items():
            if column.startswith("verdict.") and held is False:
                failures[column[len("verdict."):]] += 1
    statuses = Counter(row["status"] for row in rows)
    verdicts = campaign_verdicts(rows, campaign.thresholds)
    return {
        "runs": runs, "passed": passed, "pass_rate": passed / runs if runs else None,
        "pass_rate_ci95": wilson_interval(passed, runs), "statuses": dict(statuses),
        "percentiles": percentile_table(rows, metrics), "failing_thresholds": failures.most_common(),
        "worst": worst_rows(rows, 10), "sensitivity": sensitivity(rows), "categories": categories(rows),
        "verdicts": verdicts,
        "passed_all": all(v["passed"] for v in verdicts), "limits": limits,
    }


def _format(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return "∞" if math.isinf(value) else f"{value:.4g}"
    return str(value)


def write_summary(out_dir: Path, campaign, summary: dict, outcome) -> Path:
    """summary.md, cdfs.png and sensitivity.png of the campaign's rows."""
    low, high = summary["pass_rate_ci95"]
    lines = [f"# Campaign {campaign.name}", ""]
    if campaign.description:
        lines += [campaign.description, ""]
    lines += [
        f"Scenario `{campaign.scenario_path.name}`, draws seed {campaign.seed}, "
        f"envelopes: {', '.join(campaign.envelopes) or 'none'}; {summary['runs']} of {outcome.runs} runs "
        f"({outcome.status}: {outcome.reason}).",
        "",
        f"**Pass rate: {summary['passed']} of {summary['runs']} = {100 * (summary['pass_rate'] or 0):.1f} %** "
        f"(95 % Wilson interval {100 * low:.1f}–{100 * high:.1f} %). Statuses: "
        + ", ".join(f"{status} {count}" for status, count in sorted(summary["statuses"].items())) + ".",
        "",
    ]
    if summary["verdicts"]:
        lines += ["## Campaign thresholds", "", "| threshold | limit | value | verdict |", "|---|---|---|---|"]
        lines += [f"| {v['threshold']} | {_format(v['limit'])} | {_format(v['value'])} | "
                  f"{'PASS' if v['passed'] else 'FAIL'} |" for v in summary["verdicts"]]
        lines.append("")
    lines += ["## Thresholded metrics over the runs", "",
              "| metric | rule | runs measured | p50 | p95 | p99 | max |", "|---|---|---|---|---|---|---|"]
    for entry in summary["percentiles"]:
        if entry["p50"] is None and entry["measured"]:  # a flag, such as recovered = true
            lines.append(f"| {entry['metric']} | {entry['rule']} | {entry['measured']} | true in {entry['true']} "
                         f"runs | | | |")
            continue
        lines.append(f"| {entry['metric']} | {entry['rule']} | {entry['measured']} | {_format(entry['p50'])} | "
                     f"{_format(entry['p95'])} | {_format(entry['p99'])} | {_format(entry['max'])} |")
    lines += ["", "## Failing thresholds, most frequent first", ""]
    if summary["failing_thresholds"]:
        lines += ["| threshold | runs failing |", "|---|---|"]
        lines += [f"| {name} | {count} |" for name, count in summary["failing_thresholds"]]
    else:
        lines.append("None.")
    lines += ["", "## The 10 worst runs", "",
              "Worst ratio: the furthest a threshold's value got towards its limit (value / limit for a "
              "maximum, limit / value for a minimum; above 1 failed). Each line flies that run alone.", ""]
    for row in summary["worst"]:
        spec = campaign.run(row["index"])
        lines += [f"- run {row['index']} ({row['status']}, {'PASS' if row['passed'] else 'FAIL'}, worst ratio "
                  f"{_format(row.get('worst_ratio'))} on {row.get('worst_threshold')}):",
                  f"  `{campaign.reproduction(spec)}`"]
    lines += ["", "## What explains the failures", ""]
    if summary["sensitivity"]:
        lines += ["Spearman's rank correlation of each drawn parameter with the run's worst ratio, and the failure "
                  "rate in its lowest and highest third of draws.", "",
                  "| parameter | ρ | failed, lowest third | failed, highest third |", "|---|---|---|---|"]
        lines += [f"| {e['parameter']} | {e['rho']:+.2f} | {100 * e['fail_low']:.0f} % | {100 * e['fail_high']:.0f} % |"
                  for e in summary["sensitivity"]]
    else:
        lines.append("Too few measured runs to say.")
    if summary["categories"]:
        lines += ["", "The failure rate for each value of the parameters drawn from a few values:", "",
                  "| parameter | value | runs | failed |", "|---|---|---|---|"]
        lines += [f"| {e['parameter']} | {e['value']} | {e['runs']} | {100 * e['failed']:.0f} % |"
                  for e in summary["categories"]]
    lines += ["", "Files: `results.parquet` (one row per run), `rows.jsonl` (the journal it is made from), "
              "`cdfs.png`, `sensitivity.png`, `runs/run-NNNNN/` (the kept run folders).", ""]
    lines += ["## Every run", "", "<details><summary>Each run's verdict and the command that flies it alone"
              "</summary>", "", "| run | status | verdict | worst ratio | command |", "|---|---|---|---|---|"]
    for row in sorted(outcome.rows.values(), key=lambda row: row["index"]):
        command = campaign.reproduction(campaign.run(row["index"]))
        lines.append(f"| {row['index']} | {row['status']} | {'PASS' if row['passed'] else 'FAIL'} | "
                     f"{_format(row.get('worst_ratio'))} | `{command}` |")
    lines += ["", "</details>", ""]
    path = out_dir / "summary.md"
    temporary = out_dir / ".summary.md.tmp"
    temporary.write_text("\n".join(lines))
    temporary.replace(path)
    _plots(out_dir, summary, list(outcome.rows.values()))
    return path


def _plots(out_dir: Path, summary: dict, rows: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    numeric = [entry for entry in summary["percentiles"] if entry["measured"] and entry["rule"] in ("max", "min")]
    if numeric:
        columns = min(3, len(numeric))
        lines = math.ceil(len(numeric) / columns)
        figure, axes = plt.subplots(lines, columns, figsize=(5 * columns, 3.4 * lines), squeeze=False)
        limits = summary["limits"]
        for axis, entry in zip(axes.flat, numeric):
            values = np.sort(metric_values(rows, entry["metric"]))
            # over all the runs: those that did not measure it keep the curve below 1
            axis.step(values, np.arange(1, values.size + 1) / len(rows), where="post")
            limit = limits.get((entry["metric"], entry["rule"]))
            if limit is not None:
                axis.axvline(limit, color="tab:red", linestyle="--", label=f"{entry['rule']} {limit:g}")
                axis.legend(loc="lower right", fontsize=8)
            axis.set_title(entry["metric"], fontsize=9)
            axis.set_ylabel("fraction of runs")
            axis.grid(alpha=0.3)
        for axis in list(axes.flat)[len(numeric):]:
            axis.set_visible(False)
        figure.tight_layout()
        _save(figure, out_dir / "cdfs.png")
    explaining = summary["sensitivity"][:3]
    if explaining:
        figure, axes = plt.subplots(1, len(explaining), figsize=(5 * len(explaining), 3.6), squeeze=False)
        for axis, entry in zip(axes.flat, explaining):
            points = [(row.get(f"param.{entry['parameter']}"), _badness(row), row["passed"]) for row in rows
                      if _number(row.get(f"param.{entry['parameter']}"))]
            x, y, ok = (np.array(column) for column in zip(*points))
            finite = y[np.isfinite(y)]
            top = 1.1 * max(finite.max() if finite.size else 1.0, 1.0)
            y = np.where(np.isfinite(y), y, top)  # not measured or not completed: drawn along the top
            axis.scatter(x[ok], y[ok], s=10, label="passed")
            axis.scatter(x[~ok], y[~ok], s=10, color="tab:red", label="failed")
            axis.axhline(1.0, color="k", linewidth=0.8, linestyle="--")
            axis.set_xlabel(entry["parameter"], fontsize=9)
            axis.set_ylabel("worst threshold ratio")
            axis.set_title(f"ρ = {entry['rho']:+.2f}", fontsize=9)
            axis.legend(fontsize=8)
            axis.grid(alpha=0.3)
        figure.tight_layout()
        _save(figure, out_dir / "sensitivity.png")


def _save(figure, path: Path) -> None:
    import matplotlib.pyplot as plt

    temporary = path.with_name(f".{path.name}.tmp.png")
    figure.savefig(temporary, dpi=110)
    plt.close(figure)
    temporary.replace(path)
