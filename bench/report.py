"""What every benchmark outputs: a rich table on stdout, JSON and plots in bench/results/.

A benchmark builds one :class:`Report`, adds tables, targets (a figure against the
issue's bound) and raw data, optionally plots, and calls :meth:`Report.save`. The JSON
carries the machine and the load average at start and end, since figures taken on a
shared machine only mean something next to the load they were taken under.
"""

from __future__ import annotations

import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table
from rich.text import Text

RESULTS_DIR = Path(__file__).resolve().parent / "results"

# Wide enough for the tables when the output is a file or a pipe (the runner's log).
console = Console(width=None if sys.stdout.isatty() else 150)


# ---------------------------------------------------------------------- statistics
def percentile(values: Sequence[float], q: float) -> float:
    """The ``q``-th percentile (0..100) with linear interpolation; NaN if empty."""
    if not values:
        return math.nan
    ordered = sorted(values)
    if len(ordered) == 1:
        return float(ordered[0])
    pos = (len(ordered) - 1) * q / 100.0
    low = math.floor(pos)
    high = min(low + 1, len(ordered) - 1)
    return float(ordered[low] + (ordered[high] - ordered[low]) * (pos - low))


def summarize(values: Sequence[float]) -> dict[str, float]:
    """n, min, p50, p90, p99, max and mean of a distribution."""
    vals = [float(v) for v in values]
    if not vals:
        return {"n": 0, "min": math.nan, "p50": math.nan, "p90": math.nan, "p99": math.nan,
                "max": math.nan, "mean": math.nan}
    return {"n": len(vals), "min": min(vals), "p50": percentile(vals, 50),
            "p90": percentile(vals, 90), "p99": percentile(vals, 99), "max": max(vals),
            "mean": sum(vals) / len(vals)}


def median_interval(values: Sequence[float]) -> tuple[float, float]:
    """A distribution-free 95 % confidence interval of the median of ``values``: the order
    statistics at ranks n/2 ∓ 0.98·√n (the binomial's normal approximation)."""
    vals = sorted(float(v) for v in values)
    if not vals:
        return math.nan, math.nan
    half = 0.98 * math.sqrt(len(vals))
    low = max(0, math.floor(len(vals) / 2 - half))
    high = min(len(vals) - 1, math.ceil(len(vals) / 2 + half) - 1)
    return vals[low], vals[high]


def fmt(value: float | int | None, digits: int = 3) -> str:
    """A number for a table: ``digits`` significant-ish decimals, '-' for None/NaN."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    if isinstance(value, int):
        return str(value)
    if abs(value) >= 100:
        return f"{value:.1f}"
    return f"{value:.{digits}f}"


# ---------------------------------------------------------------------- machine
def _lscpu_model() -> str:
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=5).stdout
    except (OSError, subprocess.SubprocessError):
        return platform.processor()
    for line in out.splitlines():
        if line.startswith("Model name:"):
            return line.split(":", 1)[1].strip()
    return platform.processor()


def _version(dist: str) -> str:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "not installed"


def _mem_total_gib() -> float:
    with open("/proc/meminfo") as fh:
        for line in fh:
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024 / 1024, 1)
    return math.nan


def git_state() -> dict[str, str]:
    """The commit measured, and the files outside bench/ that differed from it."""
    root = Path(__file__).resolve().parent.parent

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True,
                                  timeout=10).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""
    dirty = [line[3:] for line in git("status", "--porcelain").splitlines()
             if not line[3:].startswith("bench/")]
    return {"commit": git("rev-parse", "HEAD"), "dirty_outside_bench": ", ".join(dirty)}


def machine() -> dict[str, Any]:
    """Where the figures come from (``nproc``, CPU, memory, kernel, versions)."""
    return {
        "nproc": os.cpu_count(),
        "cpu": _lscpu_model(),
        "mem_total_gib": _mem_total_gib(),
        "kernel": platform.release(),
        "python": platform.python_version(),
        "rclpy": _version("ros-jazzy-rclpy"),
        "zenoh": _version("eclipse-zenoh"),
        "faultplane": _version("faultplane"),
        "hostname": platform.node(),
    }


# ---------------------------------------------------------------------- report
@dataclass
class Target:
    """One figure against the issue's bound: ``value <op> limit``."""

    name: str
    value: float
    limit: float
    unit: str
    op: str = "<="
    note: str = ""

    @property
    def met(self) -> bool:
        if math.isnan(self.value):
            return False
        if self.op == "<=":
            return self.value <= self.limit
        if self.op == ">=":
            return self.value >= self.limit
        raise ValueError(f"unknown comparison {self.op!r}")


class Report:
    """One benchmark's output: tables, targets, data; printed as it goes, saved as JSON."""

    def __init__(self, name: str, title: str, *, quick: bool) -> None:
        self.name = name
        self.title = title
        self.quick = quick
        self.started = time.time()
        self.load_start = os.getloadavg()
        self.tables: list[dict[str, Any]] = []
        self.targets: list[Target] = []
        self.data: dict[str, Any] = {}
        self.notes: list[str] = []
        self.plots: list[str] = []
        console.rule(f"[bold]{title}" + (" (quick)" if quick else ""))

    def table(self, title: str, columns: Sequence[str], rows: Sequence[Sequence[Any]], *,
              left: int = 1) -> None:
        """Print a table now and keep it for the JSON (the first ``left`` columns are text)."""
        table = Table(title=title, title_justify="left")
        for i, col in enumerate(columns):
            table.add_column(col, justify="left" if i < left else "right")
        text_rows = [[c if isinstance(c, str) else fmt(c) for c in row] for row in rows]
        for row in text_rows:
            table.add_row(*row)
        console.print(table)
        plain = [[Text.from_markup(c).plain for c in row] for row in text_rows]  # no [red]
        self.tables.append({"title": title, "columns": list(columns), "rows": plain})

    def distribution_table(self, title: str, labels: Mapping[str, str],
                           samples: Mapping[str, Sequence[float]]) -> None:
        """One row per ``labels`` key: its label and n, min, p50, p99, max of its samples."""
        rows = []
        for key, label in labels.items():
            s = summarize(samples[key])
            rows.append([label, s["n"], s["min"], s["p50"], s["p99"], s["max"]])
        self.table(title, ["interval", "n", "min", "p50", "p99", "max"], rows)

    def target(self, name: str, value: float, limit: float, unit: str, *, op: str = "<=",
               note: str = "") -> Target:
        target = Target(name, float(value), float(limit), unit, op, note)
        self.targets.append(target)
        return target

    def note(self, text: str) -> None:
        console.print(f"[dim]{text}")
        self.notes.append(text)

    def print_targets(self) -> None:
        if not self.targets:
            return
        table = Table(title=f"{self.title}: targets", title_justify="left")
        for col in ("target", "measured", "bound", "result"):
            table.add_column(col, justify="left" if col == "target" else "right")
        for t in self.targets:
            result = "[green]met" if t.met else "[red]MISSED"
            table.add_row(t.name, f"{fmt(t.value)} {t.unit}", f"{t.op} {fmt(t.limit)} {t.unit}",
                          result)
        console.print(table)

    def save(self) -> Path:
        """Write ``bench/results/<name>.json`` and print the targets."""
        self.print_targets()
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        out = RESULTS_DIR / f"{self.name}.json"
        doc = {
            "benchmark": self.name,
            "title": self.title,
            "quick": self.quick,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z", time.localtime(self.started)),
            "duration_s": round(time.time() - self.started, 1),
            "load_average_start": list(self.load_start),
            "load_average_end": list(os.getloadavg()),
            "machine": machine(),
            "git": git_state(),
            "argv": sys.argv,
            "targets": [dict(asdict(t), met=t.met) for t in self.targets],
            "tables": self.tables,
            "notes": self.notes,
            "plots": self.plots,
            "data": self.data,
        }
        out.write_text(json.dumps(doc, indent=1, default=_json_default, allow_nan=True))
        console.print(f"[dim]results: {out}" + "".join(f", {p}" for p in self.plots))
        return out

    # ------------------------------------------------------------------ plots
    def _figure(self) -> Any:
        try:
            import matplotlib
        except ImportError:
            return None
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        return plt

    def _save_plot(self, plt: Any, fig: Any, suffix: str) -> None:
        RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        path = RESULTS_DIR / f"{self.name}{suffix}.png"
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        self.plots.append(str(path))

    def histogram(self, series: Mapping[str, Sequence[float]], *, xlabel: str, title: str,
                  suffix: str = "", bins: int = 60, log_y: bool = True) -> None:
        """Overlaid histograms of several distributions (skipped without matplotlib)."""
        plt = self._figure()
        if plt is None or not any(series.values()):
            return
        fig, ax = plt.subplots(figsize=(8, 4.5))
        lo = min(min(v) for v in series.values() if v)
        hi = max(max(v) for v in series.values() if v)
        edges = [lo + (hi - lo) * i / bins for i in range(bins + 1)] if hi > lo else bins
        for label, values in series.items():
            if values:
                ax.hist(values, bins=edges, histtype="step", linewidth=1.4, label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("count")
        if log_y:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.legend(fontsize=8)
        self._save_plot(plt, fig, suffix)

    def lines(self, x: Sequence[float], series: Mapping[str, Sequence[float]], *, xlabel: str,
              ylabel: str, title: str, suffix: str = "", log_y: bool = False) -> None:
        """y against x for several series (cost against load)."""
        plt = self._figure()
        if plt is None:
            return
        fig, ax = plt.subplots(figsize=(8, 4.5))
        for label, ys in series.items():
            ax.plot(list(x)[:len(ys)], list(ys), marker="o", label=label)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if log_y:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        self._save_plot(plt, fig, suffix)

    def boxes(self, groups: Mapping[str, Sequence[float]], *, ylabel: str, title: str,
              suffix: str = "", log_y: bool = False) -> None:
        """One box per group (a distribution against load)."""
        plt = self._figure()
        if plt is None or not groups:
            return
        fig, ax = plt.subplots(figsize=(8, 4.5))
        labels = list(groups)
        ax.boxplot([list(groups[k]) for k in labels], whis=(1, 99), showfliers=True)
        ax.set_xticks(range(1, len(labels) + 1), labels)
        ax.set_ylabel(ylabel)
        if log_y:
            ax.set_yscale("log")
        ax.set_title(title)
        ax.grid(alpha=0.3, axis="y")
        self._save_plot(plt, fig, suffix)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, set | frozenset | tuple):
        return list(obj)
    raise TypeError(f"not JSON-able: {type(obj).__name__}")
