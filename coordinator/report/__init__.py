"""``faultplane report``: one self-contained HTML page per capture, to look at a run.

::

    from faultplane.report import render_report
    render_report("run.mcap", "report.html")      # also: faultplane report run.mcap -o ...

The page shows, per captured channel, the message rate and the inter-arrival gap over
the run with every fault block as a band labelled by its kind and parameters, kills,
pauses and respawns as markers; the requirement verdicts with the measured reactions
and recoveries (the timeline's ``reaction`` and ``recovery`` events); each fault's
counters; the run's identity (seeds, git commit, versions). It needs no network (inline
SVG and CSS, no script to run) and embeds its data as JSON. See docs/capture.md.

The package: ``run_data`` (what the page shows, read from the file), ``plots`` (the
SVG plots, matplotlib), ``page`` (the HTML), ``command`` (the command line).
matplotlib is the ``report`` extra (``pip install 'faultplane[report]'``).
"""

from __future__ import annotations

import logging
import os
import tempfile
from pathlib import Path

from .run_data import ReportError, RunData, TestOutcome, load_run

log = logging.getLogger("faultplane.report")

__all__ = ["ReportError", "RunData", "TestOutcome", "load_run", "render_report"]


def render_report(capture: str | os.PathLike[str], output: str | os.PathLike[str], *,
                  test: TestOutcome | None = None) -> Path:
    """Write the report of the capture file ``capture`` to ``output`` (an ``.html``
    file; parents are created; replaced atomically) and return its path. ``test``: the
    pytest test that made it, for its outcome and requirement IDs (the pytest plugin's
    ``--faultplane-report`` passes it).

    Raises :class:`ReportError` (naming the file) if the capture is missing, not MCAP,
    not finished or not a faultplane capture, or matplotlib is not installed.
    """
    try:
        import matplotlib  # noqa: F401 (the plots need it: say so before reading)
    except ImportError:
        raise ReportError("faultplane report needs matplotlib: pip install "
                          "'faultplane[report]'") from None
    from .page import render_page

    run = load_run(capture)
    text = render_page(run, test)
    target = Path(output)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, temporary = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.",
                                     suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        os.chmod(temporary, 0o644)
        os.replace(temporary, target)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise
    log.info("faultplane: report of %s written to %s", capture, target)
    return target
