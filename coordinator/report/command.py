"""``faultplane report RUN.mcap -o report.html``."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from ..cli import UsageError


def add_report_parser(add_parser: Any) -> None:
    """Add ``report`` with the ``faultplane`` subparsers' ``add_parser``."""
    report = add_parser("report", help="an HTML report of a capture (.mcap): rates, gaps, "
                                       "fault bands, verdicts")
    report.add_argument("file", help="the .mcap file (a finished capture)")
    report.add_argument("-o", "--output", metavar="HTML",
                        help="the page to write (default: the capture's name with .html)")
    report.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    from . import ReportError, render_report

    output = Path(args.output) if args.output else Path(args.file).with_suffix(".html")
    if output.resolve() == Path(args.file).resolve():
        raise UsageError("report writes an HTML page: give an output other than the capture")
    try:
        written = render_report(args.file, output)
    except ReportError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot write {output}: {exc.strerror or exc}") from None
    print(written)
    return 0
