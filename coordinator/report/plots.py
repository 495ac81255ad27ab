"""The report's plots, one inline SVG per captured channel: its message rate and its
inter-arrival gap over the run, every fault block a labelled band, every kill, pause
and respawn a marker, every measured reaction or recovery a point.

Drawn with matplotlib's object API (``Figure``, no ``pyplot``: no global state, no GUI
backend, safe in a pytest process). Text stays text in the SVG (``svg.fonttype:
none``), and each band, label and marker carries an ``id`` (its ``gid``) that the page's
data names, so a browser (and a test) finds them: ``<plot>-<band id>``,
``<plot>-<band id>-label``, ``<plot>-rate-bg`` (the rate axes' area), ...
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np

from .run_data import FaultBand, Marker, Measurement, TopicSeries

# Colours of the fault kinds (others: the next of the palette), and of the markers.
KIND_COLOURS = {"drop": "#d62728", "delay": "#ff7f0e", "corrupt": "#9467bd",
                "duplicate": "#17becf", "reorder": "#8c564b", "limit_rate": "#bcbd22",
                "limit_bandwidth": "#e377c2"}
PALETTE = ("#1f77b4", "#2ca02c", "#7f7f7f", "#aec7e8", "#98df8a")
MARKER_COLOURS = {"node_kill": "#000000", "node_exit": "#555555", "node_respawn": "#2ca02c",
                  "node_pause": "#1f77b4", "node_resume": "#17becf"}
BAND_ALPHA = 0.18
MIN_WINDOW_S = 0.5
POINTS = 150  # rate windows across the run
LABEL_CHAR_PT = 3.9  # width of a character of a 7 pt label, about
AXES_WIDTH_PT = 640.0  # of a 10 inch figure
LEVEL_STEP = 0.09
MAX_LEVELS = 8


def kind_colour(kind: str, kinds: Sequence[str]) -> str:
    if kind in KIND_COLOURS:
        return KIND_COLOURS[kind]
    others = sorted(k for k in set(kinds) if k not in KIND_COLOURS)
    return PALETTE[others.index(kind) % len(PALETTE)] if kind in others else PALETTE[0]


def rate_window(duration: float) -> float:
    """The rate's window: 0.5 s, or longer for long runs (about 150 windows a run)."""
    return max(MIN_WINDOW_S, duration / POINTS)


def rate_and_gap(times: np.ndarray[Any, np.dtype[np.float64]], duration: float
                 ) -> tuple[np.ndarray[Any, Any], np.ndarray[Any, Any], np.ndarray[Any, Any]]:
    """Sample times, the rate (messages/s over the window ending there) and the longest
    wait for a message within the step ending there (the gap since the previous message,
    or since the start, still open at the step's end included: a stream that stopped
    shows a growing gap, not nothing)."""
    window = rate_window(duration)
    step = window / 4
    grid = np.arange(step, duration + step, step)
    times = np.sort(times[(times >= 0) & (times <= grid[-1])])
    upto = np.searchsorted(times, grid, side="right")
    since = np.searchsorted(times, grid - window, side="right")
    spans = np.minimum(grid, window)  # the first windows start at the capture's start
    rate = (upto - since) / spans
    previous = np.concatenate(([0.0], times[:-1]))
    gaps = times - previous  # each arrival's gap since the one before (or the start)
    starts = np.searchsorted(times, grid - step, side="right")
    last = np.where(upto > 0, times[np.maximum(upto - 1, 0)], 0.0) if times.size else \
        np.zeros_like(grid)
    gap = grid - last
    for i in np.nonzero(upto > starts)[0]:
        gap[i] = max(gap[i], float(gaps[starts[i]:upto[i]].max()))
    return grid, rate, gap


def _label_seconds(label: str, duration: float) -> float:
    """About how many seconds of the x axis a band label covers (7 pt text)."""
    return (len(label) + 2) * LABEL_CHAR_PT / AXES_WIDTH_PT * duration


def label_places(spans: list[tuple[float, float, str]], duration: float
                 ) -> list[tuple[int, bool]]:
    """Where each band's label goes: its line (0: the top), and whether it ends at the
    band's end (near the right edge) instead of starting at its start; a label takes the
    first line where it overlaps no other."""
    taken: list[list[tuple[float, float]]] = []
    places = []
    for start, end, label in spans:
        width = _label_seconds(label, duration)
        right = start + width > duration
        left_edge = end - width if right else start
        span = (left_edge, left_edge + width)
        level = next((n for n, spans_on in enumerate(taken)
                      if all(span[1] < a or span[0] > b for a, b in spans_on)), len(taken))
        if level == len(taken):
            taken.append([])
        taken[level].append(span)
        places.append((level % MAX_LEVELS, right))
    return places


def topic_svg(plot_id: str, series: TopicSeries, duration: float, bands: list[FaultBand],
              markers: list[Marker], measurements: list[Measurement]) -> str:
    """The ``<svg>`` element of one channel's plot."""
    import matplotlib
    from matplotlib.figure import Figure

    grid, rate, gap = rate_and_gap(series.times, duration)
    kinds = [b.kind for b in bands]
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": plot_id,
                                "font.size": 8}):
        fig = Figure(figsize=(10, 3.6), layout="constrained")
        rate_ax, gap_ax = fig.subplots(2, 1, sharex=True, height_ratios=[3, 2])
        rate_ax.patch.set_gid(f"{plot_id}-rate-bg")
        gap_ax.patch.set_gid(f"{plot_id}-gap-bg")
        rate_ax.step(grid, rate, where="post", color="#1f77b4", linewidth=1.0,
                     gid=f"{plot_id}-rate")
        gap_ax.step(grid, gap, where="post", color="#444444", linewidth=1.0,
                    gid=f"{plot_id}-gap")
        rate_ax.set_ylabel(f"msgs/s ({rate_window(duration):g} s window)")
        gap_ax.set_ylabel("gap (s)")
        gap_ax.set_xlabel("seconds since the capture started")
        rate_ax.set_ylim(0, max(float(rate.max(initial=0.0)) * 1.3, 1.0))
        gap_ax.set_ylim(0, max(float(gap.max(initial=0.0)) * 1.15, 0.1))
        for ax in (rate_ax, gap_ax):
            ax.set_xlim(0, duration)
            ax.grid(True, linewidth=0.3, alpha=0.6)
        places = label_places([(b.start, b.end, b.label) for b in bands], duration)
        for band, (level, right) in zip(bands, places, strict=True):
            colour = kind_colour(band.kind, kinds)
            rate_ax.axvspan(band.start, band.end, color=colour, alpha=BAND_ALPHA, lw=0,
                            gid=f"{plot_id}-{band.id}")
            gap_ax.axvspan(band.start, band.end, color=colour, alpha=BAND_ALPHA, lw=0,
                           gid=f"{plot_id}-{band.id}-gap")
            rate_ax.text(band.end if right else band.start, 0.97 - LEVEL_STEP * level,
                         band.label, transform=rate_ax.get_xaxis_transform(), va="top",
                         ha="right" if right else "left", color=colour, fontsize=7,
                         clip_on=True, gid=f"{plot_id}-{band.id}-label",
                         bbox={"facecolor": "white", "alpha": 0.7, "lw": 0, "pad": 0.5})
        for marker in markers:
            colour = MARKER_COLOURS.get(marker.event, "#000000")
            for ax, suffix in ((rate_ax, ""), (gap_ax, "-gap")):
                ax.axvline(marker.time, color=colour, linestyle="--", linewidth=0.9,
                           gid=f"{plot_id}-{marker.id}{suffix}")
            gap_ax.text(marker.time, 0.95, " " + marker.label, rotation=90, va="top",
                        ha="right", transform=gap_ax.get_xaxis_transform(), color=colour,
                        fontsize=6.5, clip_on=True, gid=f"{plot_id}-{marker.id}-label")
        for m in measurements:
            if m.topic != series.topic or m.at is None:
                continue
            colour = "#2ca02c" if m.ok else "#d62728"
            rate_ax.plot([m.at], [0.5], transform=rate_ax.get_xaxis_transform(),
                         marker="v" if m.event == "reaction" else "^", color=colour,
                         markersize=7, gid=f"{plot_id}-{m.id}")
            rate_ax.text(m.at, 0.42, f"{m.event} {m.seconds:.3f} s",
                         transform=rate_ax.get_xaxis_transform(), ha="center", va="top",
                         color=colour, fontsize=6.5, clip_on=True,
                         gid=f"{plot_id}-{m.id}-label")
        out = io.StringIO()
        fig.savefig(out, format="svg", metadata={"Date": None})
    text = out.getvalue()
    return text[text.index("<svg"):]  # inline: no XML declaration or doctype
