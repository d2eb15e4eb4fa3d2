"""``kfsitl campaign``: its flags, the checks of the user's input, the campaign and its console summary.

    kfsitl campaign SPEC.toml [--scheduler tcp://HOST:8786 | --workers K] [--out DIR] [--resume] [--quiet]
    kfsitl campaign --scenarios A,B --filters eskf,inekf --seeds 1-30 [--dtypes float64] [...]
    kfsitl campaign compare A/ B/ [--alpha P] [--json FILE]

Bad input (spec keys and values, ``--seeds`` syntax, a missing scenario or spec file, a bad scheduler
address) is one ``kfsitl: error: ...`` line and exit 2, before any work starts. Ctrl-C stops the campaign,
keeps every finished run and exits 130; ``--resume`` then finishes it.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path

from tools.cli_common import EXIT_INTERRUPTED, UsageError, positive_float

_SCHEDULER = re.compile(r"^(tcp|tls)://(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):(\d{1,5})$")


def _workers(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number of workers, got {s!r}") from None
    if not 1 <= v <= 1024:
        raise argparse.ArgumentTypeError(f"must be in [1, 1024], got {s!r}")
    return v


def _scheduler(s: str) -> str:
    m = _SCHEDULER.match(s)
    if not m or not 1 <= int(m.group(3)) <= 65535:
        raise argparse.ArgumentTypeError(f"expected tcp://HOST:PORT, got {s!r}")
    return s


def _alpha(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a probability, got {s!r}") from None
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {s!r}")
    return v


def add_campaign_parser(sub) -> None:
    c = sub.add_parser("campaign", help="Monte Carlo campaign on Dask: scenarios × filters × seeds × overrides",
                       description="Run scenarios × filters × seeds × firmware overrides × dtypes on Dask (a local "
                                   "cluster of processes, or --scheduler): each (scenario, seed, overrides) runs the "
                                   "plant once and feeds its recorded sensor stream to every filter. Writes "
                                   "runs.parquet, campaign.json, campaign.md and PNGs. `kfsitl campaign compare A/ B/` "
                                   "tests which metrics moved between two campaigns (Wilcoxon signed-rank on paired "
                                   "seeds).")
    c.add_argument("target", nargs="*", metavar="SPEC.toml | compare A/ B/",
                   help="the campaign spec file (or the shorthand flags below), or `compare A/ B/`")
    where = c.add_mutually_exclusive_group()
    where.add_argument("--scheduler", type=_scheduler, default=None, metavar="tcp://HOST:PORT",
                       help="an existing Dask scheduler (default: a local cluster)")
    where.add_argument("--workers", type=_workers, default=None, metavar="K",
                       help="local cluster: K worker processes, one thread each (default: the CPU count)")
    c.add_argument("--out", default=None, metavar="DIR", help="output directory (default: runs/campaign-<name>/)")
    c.add_argument("--resume", action="store_true",
                   help="skip runs whose result exists in OUT under the same key (code version, scenario file "
                        "hash, seed, filter, overrides, dtype)")
    c.add_argument("--scenarios", default=None, metavar="A,B", help="shorthand without a spec: scenarios")
    c.add_argument("--filters", default=None, metavar="F1,F2", help="shorthand: filters (default: eskf)")
    c.add_argument("--seeds", default=None, metavar="1-30", help="shorthand: seeds, e.g. 1-30 or 1,4,7-9")
    c.add_argument("--dtypes", default=None, metavar="float64[,float32]", help="shorthand: dtypes (default: float64)")
    c.add_argument("--duration", type=positive_float, default=None, metavar="S",
                   help="simulated seconds per run (replaces the spec's duration_s; default: each scenario's own)")
    c.add_argument("--alpha", type=_alpha, default=0.01, metavar="P",
                   help="compare: significance level of the Wilcoxon test (default: 0.01)")
    c.add_argument("--json", default=None, metavar="FILE", help="compare: also write the comparison as JSON")
    c.add_argument("--quiet", action="store_true", help="print nothing but errors (no progress bar)")


def _spec(args):
    from tools.campaign_spec import CampaignSpecError, load_spec, spec_from_flags

    shorthand = [f for f in ("scenarios", "filters", "seeds", "dtypes") if getattr(args, f) is not None]
    try:
        if args.target:
            if len(args.target) != 1:
                raise UsageError(f"campaign: expected one spec file, got {' '.join(args.target)!r}")
            if shorthand:
                raise UsageError(f"campaign: --{shorthand[0]} is shorthand for a spec: give one or the other")
            spec = load_spec(args.target[0])
        else:
            if args.scenarios is None or args.seeds is None:
                raise UsageError("campaign: give a spec file, or --scenarios A,B and --seeds 1-30 "
                                 "(and --filters, default eskf)")
            spec = spec_from_flags(args.scenarios, args.filters or "eskf", args.seeds, args.dtypes)
    except CampaignSpecError as e:
        raise UsageError(str(e)) from None
    if args.duration is not None:
        spec.duration_s = float(args.duration)
    return spec


def _print_summary(doc: dict, out: Path) -> None:
    t = doc["totals"]
    print(f"  {doc['runs']} runs: {doc['ok']} ok, {doc['failed']} failed"
          + (f" ({doc['resumed']} from an earlier run)" if doc["resumed"] else "")
          + f"; {t['wall_s']:.1f} s wall, {t['runs_cpu_s']:.1f} CPU s in runs")
    for g in doc["groups"]:
        r = g["rmse"]
        a = g["anees"].get("9dof")
        an = f"  ANEES 9dof {a['value']:.2f} [{a['lower']:.2f}, {a['upper']:.2f}]" if a else ""
        med = {k: ("n/a" if v["median"] is None else f"{v['median']:.3f}") for k, v in r.items()}
        print(f"  {g['scenario']:14s} {g['filter']:7s} {g['dtype']} {g['overrides']}: roll {med['roll']}° "
              f"pitch {med['pitch']}° yaw {med['yaw']}° horiz {med['horizontal']} m{an}")
    for f in doc["failures"][:10]:
        print(f"  failed: {f['scenario']} {f['filter']} seed {f['seed']} {f['overrides']}: {f['error']}")
    print(f"  outputs in {out}/ (runs.parquet, campaign.json, campaign.md, report.html, {', '.join(doc['figures'])})")


def cmd_campaign(args) -> int:
    from tools.cli_common import check_out_file

    if args.target and args.target[0] == "compare":
        from tools.campaign_compare import cmd_compare

        check_out_file(args.json, "--json")
        return cmd_compare(args)
    spec = _spec(args)
    out = Path(args.out) if args.out else Path("runs") / f"campaign-{spec.name}"
    from tools.outputs import OutputPathError, prepare_out_dir

    try:
        prepare_out_dir(out)
    except OutputPathError as e:
        raise UsageError(str(e)) from None
    from tools.campaign import CampaignError, run_campaign

    try:
        doc = run_campaign(spec, out, workers=args.workers, scheduler=args.scheduler, resume=args.resume,
                           quiet=args.quiet)
    except CampaignError as e:
        raise UsageError(str(e)) from None
    except KeyboardInterrupt:
        from tools.campaign_store import ResultStore

        n = len(ResultStore(out).done_keys())
        print(f"kfsitl: interrupted: {n} of {spec.n_runs()} runs are done in {out}/results/; "
              f"run again with --resume to finish", file=sys.stderr)
        return EXIT_INTERRUPTED
    from tools.html_report import write_campaign_report

    write_campaign_report(out)          # report.html, from the folder's files alone (as `kfsitl report`)
    if not args.quiet:
        _print_summary(doc, out)
    return 0
