"""Render docs/architecture.dot.txt (DOT with pinned positions) to docs/architecture.svg.

Only the subset the source uses: nodes with label/pos/width/height, edges with label
and style. Graphviz is not needed (``neato -n -Tsvg`` renders the same source too).

    python docs/make_diagram.py
"""

from __future__ import annotations

import html
import re
from pathlib import Path

HERE = Path(__file__).resolve().parent
ATTRS = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')
NODE = re.compile(r"^\s*(\w+)\s*\[(.*)\];")
EDGE = re.compile(r"^\s*(\w+)\s*->\s*(\w+)\s*\[(.*)\];")


def parse(text: str) -> tuple[dict[str, dict[str, str]], list[tuple[str, str, dict[str, str]]]]:
    nodes: dict[str, dict[str, str]] = {}
    edges: list[tuple[str, str, dict[str, str]]] = []
    for line in text.splitlines():
        if line.strip().startswith("//"):
            continue
        edge = EDGE.match(line)
        if edge:
            edges.append((edge.group(1), edge.group(2), dict(ATTRS.findall(edge.group(3)))))
            continue
        node = NODE.match(line)
        if node:
            nodes[node.group(1)] = dict(ATTRS.findall(node.group(2)))
    return nodes, edges


def box(attrs: dict[str, str]) -> tuple[float, float, float, float]:
    x, y = (float(v) for v in attrs["pos"].split(","))
    return x, y, float(attrs.get("width", 200)), float(attrs.get("height", 60))


def anchor(a: tuple[float, float, float, float],
           b: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    acx, acy, bcx, bcy = ax + aw / 2, ay + ah / 2, bx + bw / 2, by + bh / 2
    if abs(bcx - acx) * ah > abs(bcy - acy) * aw:  # mostly horizontal
        sx = ax + aw if bcx > acx else ax
        ex = bx if bcx > acx else bx + bw
        return sx, acy, ex, bcy
    sy = ay + ah if bcy > acy else ay
    ey = by if bcy > acy else by + bh
    return acx, sy, bcx, ey


def render(nodes: dict[str, dict[str, str]],
           edges: list[tuple[str, str, dict[str, str]]]) -> str:
    boxes = {name: box(attrs) for name, attrs in nodes.items()}
    width = max(x + w for x, _, w, _ in boxes.values()) + 40
    height = max(y + h for _, y, _, h in boxes.values()) + 40
    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
           f'font-family="sans-serif" font-size="12">',
           '<defs><marker id="arrow" markerWidth="10" markerHeight="7" refX="10" refY="3.5" '
           'orient="auto"><polygon points="0 0, 10 3.5, 0 7" fill="#444"/></marker></defs>',
           f'<rect width="{width:.0f}" height="{height:.0f}" fill="white"/>']
    for src, dst, attrs in edges:
        sx, sy, ex, ey = anchor(boxes[src], boxes[dst])
        dash = ' stroke-dasharray="6,4"' if attrs.get("style") == "dashed" else ""
        out.append(f'<line x1="{sx:.0f}" y1="{sy:.0f}" x2="{ex:.0f}" y2="{ey:.0f}" '
                   f'stroke="#444"{dash} marker-end="url(#arrow)"/>')
        if attrs.get("label"):
            out.append(f'<text x="{(sx + ex) / 2:.0f}" y="{(sy + ey) / 2 - 4:.0f}" '
                       f'text-anchor="middle" fill="#225">{html.escape(attrs["label"])}</text>')
    for name, attrs in nodes.items():
        x, y, w, h = boxes[name]
        out.append(f'<rect x="{x:.0f}" y="{y:.0f}" width="{w:.0f}" height="{h:.0f}" rx="8" '
                   'fill="#eef4fb" stroke="#35577d"/>')
        lines = attrs.get("label", name).split("\\n")
        top = y + h / 2 - (len(lines) - 1) * 8
        for i, line in enumerate(lines):
            weight = ' font-weight="bold"' if i == 0 else ""
            out.append(f'<text x="{x + w / 2:.0f}" y="{top + i * 16 + 4:.0f}" '
                       f'text-anchor="middle"{weight}>{html.escape(line)}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def main() -> None:
    nodes, edges = parse((HERE / "architecture.dot.txt").read_text())
    (HERE / "architecture.svg").write_text(render(nodes, edges))


if __name__ == "__main__":
    main()
