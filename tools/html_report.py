"""report.html: one offline page per run, replay or campaign, from the directory's files alone.

``write_run_report(DIR)``, ``write_replay_report(DIR)`` and ``write_campaign_report(DIR)`` read what
``kfsitl run``, ``kfsitl replay`` and ``kfsitl campaign`` wrote into DIR and write DIR/report.html;
``write_replay_set_report(DIR)`` the page of ``kfsitl replay --filter all``'s OUT (its filters side by side);
``report_dir(DIR)`` (``kfsitl report DIR``) tells which kind DIR is from its files and does the same, so
the page written at the end of a command and the one regenerated later are the same code on the same
files. The page (tools/templates/report.html.j2, Jinja2, autoescaped) embeds every figure as a
``data:image/png;base64`` <img>, one per figure, and fetches nothing: no src= or href= holds a URL.

Which files make which kind (the first that matches):
    campaign   campaign.json (and runs.parquet, series/)
    run        report.json (and estimate.csv, truth.csv; nees.csv, timing.json, innovations.csv if written)
    replay     compare.json (and estimate.csv, reference.csv; ekf2.csv, innovations.csv if written)
    replay-set compare.md and at least one <filter>/compare.json (each <filter>/ a replay directory)
"""

from __future__ import annotations

from pathlib import Path

from links.atomic_file import write_text
from tools.html_data import ReportInputError

REPORT_FILE = "report.html"
TEMPLATE = "report.html.j2"
KIND_FILES = (("campaign", "campaign.json"), ("run", "report.json"), ("replay", "compare.json"))
NEEDED = {"run": ("report.json", "estimate.csv", "truth.csv"),
          "replay": ("compare.json", "estimate.csv", "reference.csv"),
          "campaign": ("campaign.json", "runs.parquet")}
SET_TABLE = "compare.md"
SET_NEEDED = ("compare.json", "estimate.csv", "reference.csv")      # in each <filter>/ of a replay set


def kind_of(out_dir: Path) -> str:
    """``run`` | ``replay`` | ``campaign`` | ``replay-set`` from the files in ``out_dir``; ReportInputError when
    none fits."""
    d = Path(out_dir)
    if not d.exists():
        raise ReportInputError(f"report: no such directory {str(d)!r}")
    if not d.is_dir():
        raise ReportInputError(f"report: {str(d)!r} is not a directory")
    for kind, marker in KIND_FILES:
        if (d / marker).is_file():
            missing = [f for f in NEEDED[kind] if not (d / f).is_file()]
            if missing:
                raise ReportInputError(f"report: {str(d)!r} looks like a {kind} directory ({marker}) but has no "
                                       f"{', '.join(missing)}")
            return kind
    if (d / SET_TABLE).is_file():
        return _replay_set(d)
    raise ReportInputError(f"report: {str(d)!r} is not a kfsitl run, replay or campaign directory (no report.json, "
                           f"compare.json, campaign.json or compare.md)")


def _replay_set(d: Path) -> str:
    from tools.html_pages_replay_set import set_members

    members = set_members(d)
    if not members:
        raise ReportInputError(f"report: {str(d)!r} looks like a replay set ({SET_TABLE}) but has no "
                               f"<filter>/compare.json")
    for f in members:
        missing = [n for n in SET_NEEDED if not (d / f / n).is_file()]
        if missing:
            raise ReportInputError(f"report: {str(d / f)!r} of the replay set has no {', '.join(missing)}")
    return "replay-set"


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("kfsitl")
    except PackageNotFoundError:
        return "(not installed)"


def render(context: dict) -> str:
    from jinja2 import Environment, FileSystemLoader, StrictUndefined, select_autoescape

    env = Environment(loader=FileSystemLoader(Path(__file__).parent / "templates"),
                      autoescape=select_autoescape(["html", "j2"]), undefined=StrictUndefined,
                      trim_blocks=True, lstrip_blocks=True)
    return env.get_template(TEMPLATE).render(version=_version(), **context)


def _write(out_dir: Path, context: dict) -> Path:
    d = Path(out_dir)
    context.setdefault("files", sorted(p.name for p in d.iterdir() if p.is_file() and p.name != REPORT_FILE))
    html = render(context)
    path = d / REPORT_FILE
    write_text(path, html)             # atomic (temp file + rename): a reader never sees half a page
    return path


def _quiet_warnings(fn, *args):
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN rows before alignment: gaps in the lines
        return fn(*args)


def write_run_report(out_dir: Path) -> Path:
    from tools.html_pages_run import run_context

    return _write(out_dir, _quiet_warnings(run_context, Path(out_dir)))


def write_replay_report(out_dir: Path) -> Path:
    from tools.html_pages_run import replay_context

    return _write(out_dir, _quiet_warnings(replay_context, Path(out_dir)))


def write_campaign_report(out_dir: Path) -> Path:
    from tools.html_pages_campaign import campaign_context

    return _write(out_dir, _quiet_warnings(campaign_context, Path(out_dir)))


def write_replay_set_report(out_dir: Path) -> Path:
    from tools.html_pages_replay_set import replay_set_context

    return _write(out_dir, _quiet_warnings(replay_set_context, Path(out_dir)))


WRITERS = {"run": write_run_report, "replay": write_replay_report, "campaign": write_campaign_report,
           "replay-set": write_replay_set_report}


def report_dir(out_dir: Path) -> tuple[str, Path]:
    """(kind, path of the report.html written) for a run, replay, campaign or replay-set directory."""
    kind = kind_of(out_dir)
    return kind, WRITERS[kind](Path(out_dir))
