"""The pytest plugin's side of reports: ``--faultplane-report DIR`` writes one page per
capture of each test (named after the test), with the test's outcome and requirements."""

from __future__ import annotations

import logging
import re
from pathlib import Path

from .run_data import TestOutcome

log = logging.getLogger("faultplane.report")

_UNSAFE = re.compile(r"[^A-Za-z0-9_.-]+")


def report_path(directory: Path, nodeid: str, n: int) -> Path:
    """``DIR/tests_x.py__test_y_param_.html`` for the ``n``-th capture of a test
    (``-2``, ``-3``, ... after the first)."""
    stem = _UNSAFE.sub("_", nodeid.replace("::", "__")).strip("_")[:150] or "test"
    return directory / (f"{stem}.html" if n == 1 else f"{stem}-{n}.html")


def write_test_reports(captures: list[Path], directory: Path, test: TestOutcome
                       ) -> tuple[list[Path], list[str]]:
    """The reports written for ``captures`` (those still on disk), and the problems of
    those that could not be (one line each, naming the capture)."""
    from . import ReportError, render_report

    written: list[Path] = []
    problems: list[str] = []
    for n, capture in enumerate(captures, start=1):
        try:
            written.append(render_report(capture, report_path(directory, test.nodeid, n),
                                         test=test))
        except (ReportError, OSError) as exc:
            problems.append(f"no report of {capture}: {exc}")
        except Exception as exc:  # a bug in the report must not fail the test run
            log.exception("faultplane: the report of %s failed", capture)
            problems.append(f"no report of {capture}: {type(exc).__name__}: {exc}")
    return written, problems
