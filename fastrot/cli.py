"""The `fastrot` command line.

Each command group registers itself on the top-level subparsers through an `_add_*` function that
sets `handler` on its parser, so adding a command (run, suite, replay, ...) is one more function.
Errors a user can fix (no C compiler, bad arguments) end with a one-line message and a non-zero
exit status, never a traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from fastrot import __version__
from fastrot.scenario import ScenarioError


def _fmu_build(arguments: argparse.Namespace) -> int:
    from fastrot import fmu

    path = fmu.build(fmi_version=arguments.fmi_version, output=arguments.output)
    print(path)
    return 0


def _add_fmu_commands(subparsers) -> None:
    fmu_parser = subparsers.add_parser("fmu", help="the DcmEstimator FMU")
    fmu_commands = fmu_parser.add_subparsers(dest="fmu_command", metavar="COMMAND", required=True)
    build_parser = fmu_commands.add_parser(
        "build", help="build DcmEstimator.fmu with the system C compiler and print its path")
    build_parser.add_argument("--fmi-version", type=int, choices=(2, 3), default=2,
                              help="FMI version of the FMU (default 2)")
    build_parser.add_argument("--output", metavar="PATH",
                              help="where to put the FMU (a file, or an existing directory); "
                                   "default: the build cache")
    build_parser.set_defaults(handler=_fmu_build)


def _interrupt(signum, frame):
    raise KeyboardInterrupt(f"signal {signum}")


def _run(arguments: argparse.Namespace) -> int:
    from fastrot.runner import run_scenario, summary_table
    from fastrot.scenario import load_scenario

    # `kill` ends a run like Ctrl-C: with its data written and status "interrupted"
    from fastrot.catalog import resolve

    signal.signal(signal.SIGTERM, _interrupt)
    scenario = load_scenario(resolve(arguments.scenario), overrides=arguments.set, seed=arguments.seed)
    out_dir = arguments.out or f"runs/{scenario.name}"
    metrics = run_scenario(scenario, out_dir, live_url=arguments.mavlink, speed=arguments.speed,
                           report=not arguments.no_plots, clear=arguments.force)
    print(summary_table([metrics]))
    print(f"run folder: {out_dir}")
    return 0 if metrics["passed"] else 1


def _suite(arguments: argparse.Namespace) -> int:
    from fastrot.campaign import is_campaign_file
    from fastrot.runner import UsageError, run_suite, summary_table, write_junit

    from fastrot.catalog import resolve, shipped_folder

    paths = []
    names = arguments.paths or [str(shipped_folder("scenarios") or "scenarios")]
    for name in names:
        path = Path(name) if Path(name).is_dir() else resolve(name)
        paths.extend(sorted(path.glob("*.toml")) if path.is_dir() else [path])
    if not paths:
        raise ScenarioError(f"no scenario files in {', '.join(names)}")
    if arguments.junit and (Path(arguments.junit).is_dir() or not Path(arguments.junit).resolve().parent.is_dir()):
        raise UsageError(f"--junit {arguments.junit}: not a file in an existing folder")  # before the suite flies
    campaigns = [path for path in paths if is_campaign_file(path)]
    scenarios = [path for path in paths if path not in campaigns]
    results = run_suite(scenarios, arguments.out, workers=arguments.jobs) if scenarios else []
    if results:
        print(summary_table(results))
    if arguments.junit:
        write_junit(arguments.junit, results)
    failed = sum(not metrics["passed"] for metrics in results)
    for path in campaigns:  # each on a local cluster of its own, after the scenarios
        failed += not _suite_campaign(path, Path(arguments.out), arguments.jobs)
    total = len(results) + len(campaigns)
    print(f"{total - failed} passed, {failed} failed")
    return 1 if failed else 0


def _suite_campaign(path: Path, out_root: Path, workers: int | None) -> bool:
    from fastrot.campaign import load_campaign, run_campaign

    campaign = load_campaign(path)
    out_dir = out_root / campaign.name
    outcome = run_campaign(campaign, out_dir, campaign.runs or 20, workers=workers, dashboard=":0",
                           log=lambda text: None)
    summary = _judge_campaign(campaign, out_dir, outcome)
    return summary is not None and outcome.status == "completed" and summary["passed_all"]


def _judge_campaign(campaign, out_dir: Path, outcome) -> dict | None:
    """Summarise a finished (or stopped) campaign into its folder and print its line and failed
    thresholds; None when its results could not be written (the reason printed)."""
    from fastrot.campaign import summarise, write_summary

    if outcome.status == "write_failed":
        print(f"fastrot: error: {outcome.reason}", file=sys.stderr)
        return None
    summary = summarise(outcome.rows.values(), campaign)
    write_summary(out_dir, campaign, summary, outcome)
    print(campaign_line(campaign.name, summary))
    for verdict in summary["verdicts"]:
        if not verdict["passed"]:
            print(f"    failed: {verdict['threshold']} = {verdict['value']!r} (limit {verdict['limit']!r})")
    return summary


def _replay(arguments: argparse.Namespace) -> int:
    from fastrot.runner import UsageError
    from fastrot.telemetry import replay

    import zipfile

    if not arguments.mavlink.strip():
        raise UsageError("--mavlink: an empty URL (e.g. udpout:127.0.0.1:14550)")
    try:
        replay(arguments.run_dir, arguments.mavlink, speed=arguments.speed)
    except (KeyError, ValueError, OSError, EOFError, zipfile.BadZipFile) as error:
        # a folder that is no run folder, a truncated or incomplete timeseries.npz, a bad URL, a port in use
        raise UsageError(f"replay {arguments.run_dir}: {error.args[0] if error.args else type(error).__name__}") from None
    return 0


def _campaign(arguments: argparse.Namespace) -> int:
    from fastrot.campaign import load_campaign, run_campaign
    from fastrot.catalog import resolve
    from fastrot.runner import UsageError

    signal.signal(signal.SIGTERM, _interrupt)
    for option, value in (("--runs", arguments.runs), ("--workers", arguments.workers)):
        if value is not None and value < 1:
            raise UsageError(f"{option} {value}: must be at least 1")
    campaign = load_campaign(resolve(arguments.scenario, "campaigns"))
    runs = arguments.runs if arguments.runs is not None else campaign.runs
    if runs is None:
        raise UsageError(f"{arguments.scenario}: how many runs? give --runs N (the file sets no campaign.runs)")
    out_dir = Path(arguments.out or f"runs/campaigns/{campaign.name}")
    outcome = run_campaign(campaign, out_dir, runs, scheduler=arguments.scheduler, workers=arguments.workers,
                           keep=arguments.keep, dashboard=arguments.dashboard_address)
    if not outcome.rows:
        print(f"fastrot: {campaign.name}: no run finished ({outcome.reason})", file=sys.stderr)
        return 130 if outcome.status == "interrupted" else 1
    summary = _judge_campaign(campaign, out_dir, outcome)
    if summary is None:
        return 1
    print(f"campaign folder: {out_dir} (summary.md, results.parquet)")
    if outcome.status == "interrupted":
        print(f"fastrot: {outcome.reason}", file=sys.stderr)
        return 130
    return 0 if summary["passed_all"] else 1


def campaign_line(name: str, summary: dict) -> str:
    low, high = summary["pass_rate_ci95"]
    return (f"{name:28} {summary['runs']:5d} runs   pass {summary['passed']}/{summary['runs']} = "
            f"{100 * summary['pass_rate']:.1f} % (95 % CI {100 * low:.1f}–{100 * high:.1f} %)  "
            f"{'PASS' if summary['passed_all'] else 'FAIL'}")


def _add_campaign_command(subparsers) -> None:
    from fastrot.campaign import KEEP

    parser = subparsers.add_parser(
        "campaign", help="fly a scenario many times across drawn parameters (Dask), with statistics")
    parser.add_argument("scenario", help="a scenario with a [campaign] table, a campaign file naming its scenario, "
                                         "or the name of a shipped campaign (fastrot list)")
    parser.add_argument("--runs", type=int, metavar="N", help="number of runs (default: the file's campaign.runs)")
    parser.add_argument("--out", metavar="DIR", help="results folder (default runs/campaigns/<name>); "
                                                     "the same folder again resumes")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="an existing Dask scheduler, e.g. tcp://host:8786 (default: a local cluster)")
    parser.add_argument("--workers", type=int, metavar="N",
                        help="worker processes of the local cluster (default: one per core)")
    parser.add_argument("--keep", choices=KEEP, default="failures",
                        help="which full run folders to write (default: failures and the 10 worst)")
    parser.add_argument("--dashboard-address", default=":8787", metavar="[HOST]:PORT",
                        help="the local cluster's dashboard (default :8787; :0 picks a free port)")
    parser.set_defaults(handler=_campaign)


def _list(arguments: argparse.Namespace) -> int:
    from fastrot.catalog import KINDS, describe, shipped

    for kind in KINDS:
        print(f"{kind} (fastrot {'run' if kind == 'scenarios' else 'campaign'} NAME):")
        for path in shipped(kind):
            print(f"  {path.stem:32} {describe(path)}")
    return 0


def _add_run_commands(subparsers) -> None:
    list_parser = subparsers.add_parser("list", help="list the scenarios and campaigns that ship with fastrot")
    list_parser.set_defaults(handler=_list)

    run_parser = subparsers.add_parser("run", help="fly one scenario and write its run folder")
    run_parser.add_argument("scenario", help="a scenario file, or the name of a shipped one (fastrot list)")
    run_parser.add_argument("--force", action="store_true",
                            help="replace what an earlier run left in --out (a folder that is not empty is refused)")
    run_parser.add_argument("--no-plots", action="store_true",
                            help="write no plots and no summary.md (most of a short run's wall time)")
    run_parser.add_argument("--out", metavar="DIR", help="run folder (default runs/<scenario name>)")
    run_parser.add_argument("--seed", type=int, help="override the scenario's random seed")
    run_parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                            help="override a scenario value, e.g. --set estimator.kpYaw=0.3 (repeatable)")
    _add_mavlink_options(run_parser, "also stream live MAVLink, e.g. udpout:127.0.0.1:14550")
    run_parser.set_defaults(handler=_run)

    suite_parser = subparsers.add_parser("suite", help="run scenarios (and campaigns) as a pass/fail regression suite")
    suite_parser.add_argument("paths", nargs="*", help="scenario or campaign files or names, or folders "
                                                       "(default: the shipped scenarios)")
    suite_parser.add_argument("--out", metavar="DIR", default="runs/suite", help="folder for the run folders")
    suite_parser.add_argument("--jobs", type=int, metavar="N", help="parallel processes (default: one per core)")
    suite_parser.add_argument("--junit", metavar="FILE", help="write JUnit XML here")
    suite_parser.set_defaults(handler=_suite)

    replay_parser = subparsers.add_parser("replay", help="stream a finished run folder as live MAVLink")
    replay_parser.add_argument("run_dir", help="a run folder written by `fastrot run`")
    _add_mavlink_options(replay_parser, "where to stream, e.g. udpout:127.0.0.1:14550", required=True)
    replay_parser.set_defaults(handler=_replay)


def _add_mavlink_options(parser, help_text: str, required: bool = False) -> None:
    parser.add_argument("--mavlink", metavar="URL", required=required, help=help_text)
    parser.add_argument("--speed", type=float, default=1.0, metavar="X",
                        help="live stream X times faster than real time (default 1)")


def _versions() -> str:
    """fastrot's version and those of the libraries its results depend on."""
    from importlib import metadata

    def version(name: str) -> str:
        try:
            return metadata.version(name)
        except metadata.PackageNotFoundError:
            return "not installed"

    names = ("jsbsim", "fmpy", "numpy", "pymavlink", "distributed", "pyarrow")
    return f"fastrot {__version__} (" + ", ".join(f"{name} {version(name)}" for name in names) + \
        f", Python {sys.version.split()[0]})"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fastrot", description="Testing attitude estimators under fast rotation.")
    parser.add_argument("--version", action="version", version=_versions())
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    _add_fmu_commands(subparsers)
    _add_run_commands(subparsers)
    _add_campaign_command(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    from fastrot.campaign.engine import CampaignError
    from fastrot.fmu import FmuBuildError
    from fastrot.runner import RunWriteError, UsageError

    arguments = build_parser().parse_args(argv)
    try:
        return arguments.handler(arguments)
    except (FmuBuildError, RunWriteError) as error:  # a build that failed, a run folder that could not be written
        print(f"fastrot: error: {error}", file=sys.stderr)
        return 1
    except (ScenarioError, UsageError, CampaignError) as error:
        # input a user can fix: one line naming the file and key or the argument, argparse's usage status
        print(f"fastrot: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as interrupt:  # outside a flight (which ends itself with its data written)
        print(f"fastrot: interrupted ({str(interrupt) or 'Ctrl-C'}); what was written so far stays", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
