"""Thin argparse layer over the library. One handler turns a GeorefError into `error: <file>: <problem>`, exit 1.

Exit codes: 0 success, 1 known error (one line, no traceback), 2 bad usage (argparse).
Heavy imports happen inside the command handlers so that `georef-fg --help` is fast.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path
from typing import Sequence

from georef_fg.errors import GeorefError

log = logging.getLogger("georef_fg")


def _cmd_inspect(args: argparse.Namespace) -> int:
    from georef_fg.inspection import format_inspection, inspect_path

    info = inspect_path(Path(args.path), crs=args.crs, plot_dir=args.plot)
    print(json.dumps(info, indent=2) if args.json else format_inspection(info))
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from georef_fg.sim.scenarios import simulate

    out = simulate(Path(args.scenario), Path(args.out), seed=args.seed, epochs=args.epochs,
                   progress=not args.quiet)
    print(f"dataset written to {out}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from georef_fg.pipeline import run_from_cli

    run_from_cli(Path(args.source), Path(args.out), estimators=args.estimators, epochs=args.epochs,
                 config=None if not args.config else [Path(c) for c in args.config], resume=args.resume,
                 progress=not args.quiet, report=not args.no_report, checkpoint_every=args.checkpoint_every)
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from georef_fg.evaluation.summary import evaluate_results_dir, format_summary_table

    summary = evaluate_results_dir(Path(args.results), reference=None if args.reference is None
                                   else Path(args.reference))
    print(format_summary_table(summary))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from georef_fg.report.html import build_report

    path = build_report(Path(args.results))
    print(f"report written to {path}")
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from georef_fg.studies.runner import run_study_from_cli

    run_study_from_cli(Path(args.study), Path(args.out), scheduler=args.scheduler, dask_local=args.dask_local,
                       workers=args.workers, realisations=args.realisations, epochs=args.epochs,
                       resume=args.resume, progress=not args.quiet)
    return 0


def _non_negative_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {v}")
    return v


def _estimator_list(text: str) -> tuple[str, ...]:
    names = tuple(s.strip() for s in text.split(",") if s.strip())
    if not names:
        raise argparse.ArgumentTypeError("give at least one estimator name")
    return names


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="georef-fg", description=__doc__.splitlines()[0])
    p.add_argument("--verbose", "-v", action="store_true", help="log at INFO level to stderr")
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("inspect", help="statistics of a building model, DTM, scan file, dataset, scenario or results "
                                       "folder (assignment counts vs the thesis Table 5.1)")
    s.add_argument("path")
    s.add_argument("--json", action="store_true", help="print JSON")
    s.add_argument("--crs", help="CRS of the file when it names none (EPSG code, URN)")
    s.add_argument("--plot", type=Path, default=None, help="write plan-view / point-cloud PNGs to this folder")
    s.set_defaults(func=_cmd_inspect)

    s = sub.add_parser("simulate", help="simulate a scenario into a dataset directory")
    s.add_argument("scenario")
    s.add_argument("--out", required=True)
    s.add_argument("--seed", type=int, default=None)
    s.add_argument("--epochs", type=int, default=None, help="only the first N epochs (short datasets)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_simulate)

    s = sub.add_parser("run", help="run estimators on a scenario (simulated first) or a dataset directory")
    s.add_argument("source", help="SCENARIO.toml or DATASET_DIR")
    s.add_argument("--out", required=True)
    s.add_argument("--estimators", type=_estimator_list, default=None,
                   help="comma-separated: lkf,iekf,isam2,smoother,fixed-lag (default: the config's list)")
    s.add_argument("--epochs", type=int, default=None)
    s.add_argument("--config", action="append", default=None, metavar="CONFIG",
                   help="TOML with an [estimation] table laid over the scenario's / dataset's settings (the keys "
                        "it sets replace theirs), e.g. scenarios/settings/robust.toml; repeatable, laid over in "
                        "order (e.g. robust.toml, then model_planes.toml)")
    s.add_argument("--resume", action="store_true",
                   help="continue a killed run: finished estimators are kept, the LKF/IEKF continue from their "
                        "newest epoch checkpoint, the graph estimators restart")
    s.add_argument("--checkpoint-every", type=_non_negative_int, default=None, metavar="N",
                   help="epoch checkpoints every N epochs (overrides estimation.checkpoint_every_epochs, "
                        "default 500; 0: none)")
    s.add_argument("--no-report", action="store_true", help="skip figures and report.html")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_run)

    s = sub.add_parser("evaluate", help="re-evaluate a results directory against a reference")
    s.add_argument("results")
    s.add_argument("--reference", default=None, help="CSV: time, east, north, up (project CRS)")
    s.set_defaults(func=_cmd_evaluate)

    s = sub.add_parser("report", help="rebuild figures and report.html of a results directory")
    s.add_argument("results")
    s.set_defaults(func=_cmd_report)

    s = sub.add_parser("study", help="Monte Carlo / sensitivity study (process pool or Dask)")
    s.add_argument("study")
    s.add_argument("--out", required=True)
    g = s.add_mutually_exclusive_group()
    g.add_argument("--scheduler", default=None, help="address of a running dask scheduler")
    g.add_argument("--dask-local", type=int, default=None, metavar="N", help="Dask LocalCluster with N workers")
    g.add_argument("--workers", type=int, default=None, help="local process pool size")
    s.add_argument("--realisations", type=int, default=None)
    s.add_argument("--epochs", type=int, default=None)
    s.add_argument("--resume", action="store_true")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=_cmd_study)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s: %(name)s: %(message)s", stream=sys.stderr)
    logging.captureWarnings(True)
    try:
        return int(args.func(args) or 0)
    except GeorefError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
