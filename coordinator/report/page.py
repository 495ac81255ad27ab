"""The report's HTML page: self-contained (inline CSS and SVG, no script to run, nothing
fetched), its data embedded as JSON (``<script type="application/json"
id="faultplane-report-data">``) for tools and tests."""

from __future__ import annotations

import html
import json
from typing import Any

from ..capture_inspect import describe_event
from .plots import kind_colour, topic_svg
from .run_data import RunData, TestOutcome, measurement_text

DATA_ELEMENT_ID = "faultplane-report-data"

STYLE = """
body { font: 14px/1.4 system-ui, sans-serif; margin: 1.5em auto; max-width: 1100px;
       color: #222; padding: 0 1em; }
h1 { font-size: 1.5em; margin-bottom: 0.2em; } h2 { font-size: 1.2em; margin-top: 1.6em; }
table { border-collapse: collapse; margin: 0.5em 0; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left;
         vertical-align: top; }
th { background: #f3f3f3; }
#faults td:first-child { white-space: nowrap; }
.passed { color: #1a7f37; font-weight: bold; } .failed { color: #cf222e; font-weight: bold; }
.skipped, .not-measured { color: #9a6700; font-weight: bold; }
.outcome { font-size: 1.1em; padding: 0.4em 0.8em; display: inline-block;
           border-radius: 4px; background: #f6f8fa; }
.swatch { display: inline-block; width: 0.9em; height: 0.9em; margin-right: 0.3em;
          vertical-align: -0.1em; }
.plot svg { width: 100%; height: auto; display: block; }
.plot { margin: 0.8em 0 1.4em; }
code, .mono { font-family: ui-monospace, monospace; font-size: 0.92em; }
details { margin: 0.6em 0; } summary { cursor: pointer; }
"""


def _e(value: Any) -> str:
    return html.escape(str(value), quote=True)


def _table(header: list[str], rows: list[list[str]], *, table_id: str,
           row_attrs: list[str] | None = None) -> str:
    """A table; cells are HTML already (escape them first)."""
    head = "".join(f"<th>{_e(h)}</th>" for h in header)
    body = []
    for n, row in enumerate(rows):
        attrs = row_attrs[n] if row_attrs else ""
        body.append(f"<tr{attrs}>" + "".join(f"<td>{cell}</td>" for cell in row) + "</tr>")
    return (f'<table id="{table_id}"><thead><tr>{head}</tr></thead><tbody>'
            + "".join(body) + "</tbody></table>")


def _verdict_section(run: RunData, test: TestOutcome | None) -> str:
    parts = ["<h2>Verdict</h2>"]
    if test is not None:
        parts.append(f'<p id="test-outcome" class="outcome">test <code>{_e(test.nodeid)}'
                     f'</code>: <span class="{_e(test.outcome)}">{_e(test.outcome)}</span>'
                     + (f"<br><span class='mono'>{_e(test.message)}</span>"
                        if test.message else "") + "</p>")
    else:
        outcome = run.metadata.get("outcome", "") or "unknown"
        parts.append(f'<p id="test-outcome" class="outcome">capture block: '
                     f'<span class="{"passed" if outcome == "ok" else "failed"}">'
                     f"{_e(outcome)}</span> (no test outcome: reported from the file)</p>")
    verdicts = run.verdicts(test)
    if verdicts:
        rows = [[_e(v.requirement),
                 f'<span class="{_e(v.verdict.replace(" ", "-"))}">{_e(v.verdict)}</span>',
                 "<br>".join(_e(x) for x in v.evidence) or "-"] for v in verdicts]
        attrs = [f' data-requirement="{_e(v.requirement)}" data-verdict="{_e(v.verdict)}"'
                 for v in verdicts]
        parts.append(_table(["requirement", "verdict", "evidence"], rows, table_id="verdicts",
                            row_attrs=attrs))
    else:
        parts.append('<p id="verdicts">No requirement named (mark the test with '
                     "<code>@pytest.mark.faultplane_requirement(\"ID\")</code>).</p>")
    if run.measurements:
        rows = [[_e(m.event), _e(m.topic), f"<code>{_e(m.predicate)}</code>",
                 _e(m.kind), "never" if m.seconds is None else f"{m.seconds:.3f} s",
                 "-" if m.within is None else f"{m.within:g} s",
                 f'<span class="{"passed" if m.ok else "failed"}">'
                 f'{"ok" if m.ok else "FAILED"}</span>',
                 _e(m.requirement or "-"), _e(m.detail or "-")] for m in run.measurements]
        parts.append("<h3>Reactions and recoveries</h3>" + _table(
            ["measured", "topic", "predicate", "fault", "took", "within", "result",
             "requirement", "detail"], rows, table_id="measurements",
            row_attrs=[f' data-measurement="{_e(m.id)}" title="{_e(measurement_text(m))}"'
                       for m in run.measurements]))
    return "".join(parts)


def _faults_section(run: RunData) -> str:
    if not run.bands and not run.markers:
        return "<h2>Faults</h2><p>No fault during the capture.</p>"
    kinds = [b.kind for b in run.bands]
    rows = []
    for b in run.bands:
        # The counters that moved (every kind's names are listed, most stay 0); seen last.
        moved = [(k, v) for k, v in b.counters.items() if v and k != "seen"]
        if b.counters:
            moved.append(("seen", b.counters.get("seen", 0)))
        counters = ", ".join(f"{k} {v}" for k, v in moved) or \
            ("(still installed at the end)" if b.open_at_end else "-")
        rows.append([
            f'<span class="swatch" style="background:{kind_colour(b.kind, kinds)}"></span>'
            + _e(b.kind), _e(b.topic),
            "<code>" + _e(", ".join(f"{k}={v}" for k, v in b.params.items()) or "-")
            + "</code>", _e("-" if b.seed is None else b.seed), _e(b.placement or "-"),
            f"{b.start:.3f} s", f"{b.end:.3f} s", _e(counters), f"<code>{_e(b.fault_id)}</code>"])
    parts = ["<h2>Faults</h2>"]
    if rows:
        parts.append(_table(["kind", "topic", "parameters", "seed", "placement", "from",
                             "to", "counters", "fault id"], rows, table_id="faults",
                            row_attrs=[f' data-band="{_e(b.id)}"' for b in run.bands]))
    if run.markers:
        parts.append(_table(
            ["at", "event", "what"],
            [[f"{m.time:.3f} s", _e(m.label), _e(m.detail)] for m in run.markers],
            table_id="markers", row_attrs=[f' data-marker="{_e(m.id)}"' for m in run.markers]))
    return "".join(parts)


def _plots_section(run: RunData) -> str:
    parts = ["<h2>Topics</h2>"]
    if not run.topics:
        parts.append("<p>No topic was recorded.</p>")
    for n, series in enumerate(run.topics):
        plot_id = f"p{n}"
        svg = topic_svg(plot_id, series, run.duration, run.bands, run.markers,
                        run.measurements)
        parts.append(f'<div class="plot" id="{plot_id}" data-topic="{_e(series.topic)}">'
                     f"<h3>{_e(series.topic)} <small>{_e(series.type)}, "
                     f"{series.messages} messages</small></h3>{svg}</div>")
    return "".join(parts)


def _identity_section(run: RunData) -> str:
    rows = [[_e(k), f"<span class='mono'>{_e(v)}</span>"] for k, v in run.identity().items()]
    return "<h2>Run</h2>" + _table(["", ""], rows, table_id="identity")


def _timeline_section(run: RunData) -> str:
    lines = []
    for e in run.events:
        stamp = e.get("time")
        at = f"{float(stamp) - run.origin:+9.3f} s" if isinstance(stamp, int | float) else ""
        lines.append(f"{_e(at)}  {_e(e.get('event', '?'))}  {_e(describe_event(e))}")
    return (f"<details><summary>Timeline: {len(run.events)} events on "
            "/faultplane/events</summary><pre>" + "\n".join(lines) + "</pre></details>")


def render_page(run: RunData, test: TestOutcome | None) -> str:
    """The whole page."""
    title = test.nodeid if test is not None else (run.metadata.get("test_id") or
                                                   run.path.name)
    data = json.dumps(run.to_json(test), default=str, sort_keys=True, allow_nan=False)
    data = data.replace("</", "<\\/")  # never ends the script element early
    return (
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
        f"<title>faultplane report: {_e(title)}</title><style>{STYLE}</style></head><body>"
        f"<h1>faultplane report</h1><p class='mono'>{_e(title)}</p>"
        + _verdict_section(run, test) + _faults_section(run) + _plots_section(run)
        + _identity_section(run) + _timeline_section(run)
        + f'<script type="application/json" id="{DATA_ELEMENT_ID}">{data}</script>'
        "</body></html>\n")
