"""Reading a faultplane report page in tests: its embedded data, and the text of each
element that has an id (the plots' bands, labels and markers, the tables' rows)."""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

from faultplane.report.page import DATA_ELEMENT_ID

VOID = {"meta", "br", "img", "link", "input", "hr", "col", "area", "base", "wbr", "source"}


class _Elements(HTMLParser):
    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.stack: list[tuple[str, str | None, dict[str, str]]] = []
        self.text: dict[str, list[str]] = {}
        self.attrs: dict[str, dict[str, str]] = {}
        self.rows: list[dict[str, str]] = []  # every <tr>'s attributes and text

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = {k: v or "" for k, v in attrs}
        element_id = values.get("id")
        if element_id is not None:
            self.text.setdefault(element_id, [])
            self.attrs[element_id] = values
        if tag == "tr":
            self.rows.append({**values, "_text": ""})
        if tag not in VOID:
            self.stack.append((tag, element_id, values))

    def handle_startendtag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        values = {k: v or "" for k, v in attrs}
        if "id" in values:
            self.text.setdefault(values["id"], [])
            self.attrs[values["id"]] = values

    def handle_endtag(self, tag: str) -> None:
        while self.stack:
            open_tag, _, _ = self.stack.pop()
            if open_tag == tag:
                break

    def handle_data(self, data: str) -> None:
        for _, element_id, _ in self.stack:
            if element_id is not None:
                self.text[element_id].append(data)
        if self.rows and any(tag == "tr" for tag, _, _ in self.stack):
            self.rows[-1]["_text"] += data + " "


@dataclass
class ReportPage:
    html: str
    data: dict[str, Any]
    text: dict[str, str] = field(default_factory=dict)  # element id -> its text
    attrs: dict[str, dict[str, str]] = field(default_factory=dict)
    rows: list[dict[str, str]] = field(default_factory=list)

    def verdicts(self) -> dict[str, str]:
        """The verdict table: requirement -> verdict, as its rows say."""
        return {r["data-requirement"]: r["data-verdict"] for r in self.rows
                if "data-requirement" in r}


def read_report(path: Path) -> ReportPage:
    html = path.read_text(encoding="utf-8")
    match = re.search(rf'<script type="application/json" id="{DATA_ELEMENT_ID}">(.*?)'
                      r"</script>", html, re.S)
    assert match, f"{path} has no {DATA_ELEMENT_ID} data block"
    parser = _Elements()
    parser.feed(html)
    return ReportPage(html=html, data=json.loads(match.group(1)),
                      text={k: " ".join("".join(v).split()) for k, v in parser.text.items()},
                      attrs=parser.attrs, rows=parser.rows)


def assert_self_contained(html: str) -> None:
    """Nothing to fetch: no external stylesheet, script, image, font or frame."""
    assert "<link" not in html and "@import" not in html
    assert not re.search(r"<script[^>]*\bsrc=", html)
    assert not re.search(r"""\b(?:src|href|xlink:href)=["'](?!#|data:)""", html), \
        re.findall(r"""\b(?:src|href|xlink:href)=["'][^"']*""", html)[:5]
    assert not re.search(r"url\((?!#|data:)", html)


# Runs in the browser: where each plot's axes, band, label and marker are on the page
# (CSS pixels, page coordinates), and the verdict table as the browser shows it.
MEASURE_JS = """
(() => {
  const data = JSON.parse(document.getElementById('DATA_ID').textContent);
  const box = (id) => {
    const el = document.getElementById(id);
    if (!el) return null;
    const r = el.getBoundingClientRect();
    return {left: r.left + window.scrollX, top: r.top + window.scrollY,
            width: r.width, height: r.height, text: el.textContent.trim()};
  };
  const plots = data.topics.map((t, n) => ({
    topic: t.topic, plot: box('p' + n), svg: !!document.querySelector('#p' + n + ' svg'),
    rate: box('p' + n + '-rate-bg'), gap: box('p' + n + '-gap-bg'),
    bands: data.bands.map(b => ({id: b.id, band: box('p' + n + '-' + b.id),
                                 label: box('p' + n + '-' + b.id + '-label')})),
    markers: data.markers.map(m => ({id: m.id, line: box('p' + n + '-' + m.id),
                                     label: box('p' + n + '-' + m.id + '-label')})),
  }));
  const verdicts = [...document.querySelectorAll('#verdicts tr[data-requirement]')].map(
    r => ({requirement: r.dataset.requirement, shown: r.cells[1].innerText.trim()}));
  const outcome = document.getElementById('test-outcome');
  return {data, plots, verdicts, outcome: outcome ? outcome.innerText : null,
          width: document.documentElement.scrollWidth};
})()
""".replace("DATA_ID", DATA_ELEMENT_ID)
