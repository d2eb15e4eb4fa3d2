"""``kfsitl report DIR``: report.html again from a run, replay or campaign directory's files (tools/html_report.py).

A bad DIR (missing, not a kfsitl directory, an unreadable report.json or CSV) is one ``kfsitl: error:`` line and
exit 2 (UsageError).
"""

from __future__ import annotations

import time
from pathlib import Path

from tools.cli_common import UsageError
from tools.html_data import ReportInputError
from tools.html_report import REPORT_FILE, report_dir


def cmd_report(args) -> int:
    """``kfsitl report DIR``: regenerate DIR/report.html; bad DIR → UsageError (exit 2)."""
    t0 = time.process_time()
    try:
        kind, path = report_dir(Path(args.dir))
    except ReportInputError as e:
        raise UsageError(str(e)) from None
    except OSError as e:                # writing the page (a read-only folder, a full disk)
        raise UsageError(f"report: cannot write {str(Path(args.dir) / REPORT_FILE)!r}: {e.strerror or e}") from None
    if not args.quiet:
        print(f"kfsitl report: {kind} page {path} ({path.stat().st_size // 1024} kB, "
              f"{time.process_time() - t0:.1f} CPU s)")
    return 0


def add_report_parser(sub) -> None:
    r = sub.add_parser("report", help="regenerate report.html of a run, replay or campaign directory",
                       description="Write DIR/report.html again from the files of a run, replay or campaign "
                                   "directory alone (no re-run): a single offline page with its figures embedded.")
    r.add_argument("dir", metavar="DIR", help="the output directory of kfsitl run, replay (also --filter all's) or "
                                              "campaign")
    r.add_argument("--quiet", action="store_true", help="print nothing but errors")
