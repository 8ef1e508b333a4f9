"""Small SVG charts rendered in Python: histogram, box/strip plot, bar chart, line chart.

Every function returns one ``<svg>`` element as a string, to be placed inline in a page (no
script, no ``style`` attribute: only SVG presentation attributes, so a strict CSP holds). All
text is XML-escaped. Sizes are in SVG user units; the page's CSS scales the element.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from html import escape

PALETTE = ("#1f5fbf", "#e8731a", "#2a9d55", "#8e44ad", "#c0392b", "#7f8c8d")
AXIS = "#5a6473"
GRID = "#e3e6eb"
FONT = 'font-family="system-ui, sans-serif"'
MARGIN = {"left": 52, "right": 12, "top": 28, "bottom": 44}
LEGEND_ROW = 16  # extra top margin of a chart with a legend (drawn under the title)


@dataclass(frozen=True)
class BoxStats:
    """One box: whiskers (low, high), quartiles (q1, q3) and the median, in data units."""

    low: float
    q1: float
    median: float
    q3: float
    high: float


def _e(text: object) -> str:
    return escape(str(text), quote=True)


def _num(x: float) -> str:
    return f"{x:.2f}".rstrip("0").rstrip(".")


def tick_label(value: float) -> str:
    """A short label of a tick value (3 significant digits)."""
    if value == 0:
        return "0"
    return f"{value:.3g}"


def nice_ticks(lo: float, hi: float, count: int = 5) -> list[float]:
    """About ``count`` round tick values covering [lo, hi]."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return [0.0]
    if hi <= lo:
        lo, hi = lo - 1.0, hi + 1.0
    raw = (hi - lo) / max(count, 1)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.floor(lo / step) * step
    ticks = []
    value = first
    while value <= hi + step * 0.5:
        ticks.append(round(value, 10))
        value += step
    return ticks


class _Frame:
    """The plotting area of a chart and the mapping of data values to SVG y (and x)."""

    def __init__(
        self, width: int, height: int, y_lo: float, y_hi: float, *, legend: bool = False
    ) -> None:
        self.width, self.height = width, height
        self.x0, self.x1 = MARGIN["left"], width - MARGIN["right"]
        self.y0, self.y1 = height - MARGIN["bottom"], MARGIN["top"] + (LEGEND_ROW if legend else 0)
        self.ticks = nice_ticks(y_lo, y_hi)
        self.lo, self.hi = min(self.ticks[0], y_lo), max(self.ticks[-1], y_hi)
        if self.hi <= self.lo:
            self.hi = self.lo + 1.0

    def y(self, value: float) -> float:
        return self.y0 - (value - self.lo) / (self.hi - self.lo) * (self.y0 - self.y1)

    def y_axis(self, label: str) -> list[str]:
        out = []
        for t in self.ticks:
            y = _num(self.y(t))
            out.append(
                f'<line x1="{self.x0}" x2="{self.x1}" y1="{y}" y2="{y}" stroke="{GRID}"/>'
                f'<text x="{self.x0 - 6}" y="{y}" dy="0.32em" text-anchor="end" font-size="11" '
                f'fill="{AXIS}" {FONT}>{_e(tick_label(t))}</text>'
            )
        mid = _num((self.y0 + self.y1) / 2)
        out.append(
            f'<text x="12" y="{mid}" transform="rotate(-90 12 {mid})" text-anchor="middle" '
            f'font-size="12" fill="{AXIS}" {FONT}>{_e(label)}</text>'
        )
        out.append(
            f'<line x1="{self.x0}" x2="{self.x1}" y1="{self.y0}" y2="{self.y0}" stroke="{AXIS}"/>'
        )
        return out


TITLE_SIZE = 13  # px, bold
# A generous average advance of a bold sans-serif glyph (DejaVu Sans Bold, the widest common
# fallback, averages about 0.62 em over titles' letters, digits and spaces).
TITLE_EM_PER_CHAR = 0.64


def fitted_width(width: int, title: str) -> int:
    """``width``, widened if needed so the title (drawn from the left margin) fits in it."""
    needed = MARGIN["left"] + TITLE_EM_PER_CHAR * TITLE_SIZE * len(title) + MARGIN["right"]
    return max(width, math.ceil(needed))


def _svg(width: int, height: int, title: str, body: Sequence[str]) -> str:
    head = (
        f'<svg xmlns="http://www.w3.org/2000/svg" class="chart" viewBox="0 0 {width} {height}" '
        f'width="{width}" height="{height}" role="img" aria-label="{_e(title)}">'
        f"<title>{_e(title)}</title>"
        f'<text x="{MARGIN["left"]}" y="16" font-size="{TITLE_SIZE}" font-weight="600" '
        f'fill="#1d2430" {FONT}>{_e(title)}</text>'
    )
    return head + "".join(body) + "</svg>"


def _legend(names: Sequence[str]) -> list[str]:
    """Colour keys in a row under the title."""
    out, xi, y = [], float(MARGIN["left"]), 34.0
    for i, name in enumerate(names):
        colour = PALETTE[i % len(PALETTE)]
        out.append(
            f'<rect x="{_num(xi)}" y="{_num(y - 9)}" width="10" height="10" fill="{colour}"/>'
            f'<text x="{_num(xi + 14)}" y="{_num(y)}" font-size="11" fill="{AXIS}" {FONT}>'
            f"{_e(name)}</text>"
        )
        xi += 28 + 7 * len(str(name))
    return out


def _x_labels(frame: _Frame, labels: Sequence[str], centres: Sequence[float]) -> list[str]:
    rotate = len(labels) > 8
    out = []
    for label, cx in zip(labels, centres, strict=True):
        y = frame.y0 + 16
        turn = f' transform="rotate(-30 {_num(cx)} {y})"' if rotate else ""
        anchor = "end" if rotate else "middle"
        out.append(
            f'<text x="{_num(cx)}" y="{y}" text-anchor="{anchor}" font-size="11" fill="{AXIS}" '
            f"{FONT}{turn}>{_e(label)}</text>"
        )
    return out


def histogram(
    counts: Sequence[float],
    edges: Sequence[float],
    *,
    title: str,
    x_label: str = "",
    y_label: str = "density",
    width: int = 320,
    height: int = 200,
) -> str:
    """Bars of ``counts`` (length B) over bins ``edges`` (length B + 1)."""
    width = fitted_width(width, title)
    if len(edges) != len(counts) + 1:
        raise ValueError("histogram needs len(edges) == len(counts) + 1")
    frame = _Frame(width, height, 0.0, max([*counts, 0.0]) or 1.0)
    body = frame.y_axis(y_label)
    lo, hi = float(edges[0]), float(edges[-1])
    span = (hi - lo) or 1.0

    def x(v: float) -> float:
        return frame.x0 + (v - lo) / span * (frame.x1 - frame.x0)

    for c, a, b in zip(counts, edges[:-1], edges[1:], strict=True):
        top = frame.y(c)
        body.append(
            f'<rect x="{_num(x(a))}" y="{_num(top)}" width="{_num(max(x(b) - x(a) - 1, 0.5))}" '
            f'height="{_num(frame.y0 - top)}" fill="{PALETTE[0]}"/>'
        )
    for t in nice_ticks(lo, hi, 4):
        if lo <= t <= hi:
            body.append(
                f'<text x="{_num(x(t))}" y="{frame.y0 + 14}" text-anchor="middle" font-size="11" '
                f'fill="{AXIS}" {FONT}>{_e(tick_label(t))}</text>'
            )
    body.append(
        f'<text x="{_num((frame.x0 + frame.x1) / 2)}" y="{height - 8}" text-anchor="middle" '
        f'font-size="12" fill="{AXIS}" {FONT}>{_e(x_label)}</text>'
    )
    return _svg(width, height, title, body)


def box_plot(
    categories: Sequence[str],
    series: Mapping[str, Sequence[BoxStats | None]],
    *,
    title: str,
    y_label: str = "",
    points: Mapping[str, Sequence[Sequence[float]]] | None = None,
    width: int = 640,
    height: int = 260,
) -> str:
    """Side-by-side boxes per category, one per series, with optional strip points.

    ``series[name][c]`` is the box of series ``name`` in category ``c`` (None = no data);
    ``points[name][c]`` the raw values drawn as a strip over it (offsets are deterministic).
    """
    width = fitted_width(width, title)
    names = list(series)
    values = [v for boxes in series.values() for b in boxes if b for v in (b.low, b.high)]
    values += [v for pts in (points or {}).values() for group in pts for v in group]
    lo, hi = min(values, default=0.0), max(values, default=1.0)
    frame = _Frame(width, height, lo, hi, legend=len(names) > 1)
    body = frame.y_axis(y_label)
    slot = (frame.x1 - frame.x0) / max(len(categories), 1)
    box_w = min(28.0, slot * 0.7 / max(len(names), 1))
    centres = []
    for c in range(len(categories)):
        centre = frame.x0 + slot * (c + 0.5)
        centres.append(centre)
        for s, name in enumerate(names):
            cx = centre + (s - (len(names) - 1) / 2) * box_w * 1.2
            colour = PALETTE[s % len(PALETTE)]
            box = series[name][c]
            if box is not None:
                body.append(_box(frame, box, cx, box_w, colour))
            for i, v in enumerate((points or {}).get(name, [[]] * len(categories))[c]):
                dx = ((i * 7) % 11 - 5) / 5 * box_w * 0.35
                body.append(
                    f'<circle cx="{_num(cx + dx)}" cy="{_num(frame.y(v))}" r="2.6" '
                    f'fill="{colour}" fill-opacity="0.55" stroke="#ffffff" stroke-width="0.5"/>'
                )
    body += _x_labels(frame, categories, centres)
    if len(names) > 1:
        body += _legend(names)
    return _svg(width, height, title, body)


def _box(frame: _Frame, box: BoxStats, cx: float, w: float, colour: str) -> str:
    y_lo, y_q1, y_md, y_q3, y_hi = (
        frame.y(v) for v in (box.low, box.q1, box.median, box.q3, box.high)
    )
    left, c = _num(cx - w / 2), _num(cx)
    return (
        f'<line x1="{c}" x2="{c}" y1="{_num(y_lo)}" y2="{_num(y_hi)}" stroke="{colour}"/>'
        f'<rect x="{left}" y="{_num(y_q3)}" width="{_num(w)}" height="{_num(max(y_q1 - y_q3, 1))}" '
        f'fill="{colour}" fill-opacity="0.25" stroke="{colour}"/>'
        f'<line x1="{left}" x2="{_num(cx + w / 2)}" y1="{_num(y_md)}" y2="{_num(y_md)}" '
        f'stroke="{colour}" stroke-width="2"/>'
    )


def bar_chart(
    labels: Sequence[str],
    values: Sequence[float],
    *,
    title: str,
    y_label: str = "",
    errors: Sequence[float] | None = None,
    width: int = 480,
    height: int = 240,
) -> str:
    """One bar per label (negative values go down from 0), with optional ± error bars."""
    width = fitted_width(width, title)
    errs = list(errors) if errors is not None else [0.0] * len(values)
    finite = [(v, e) for v, e in zip(values, errs, strict=True) if math.isfinite(v)]
    lo = min([0.0, *(v - abs(e) for v, e in finite)])
    hi = max([0.0, *(v + abs(e) for v, e in finite)])
    frame = _Frame(width, height, lo, hi if hi > lo else lo + 1.0)
    body = frame.y_axis(y_label)
    slot = (frame.x1 - frame.x0) / max(len(labels), 1)
    centres, zero = [], frame.y(0.0)
    for i, (v, e) in enumerate(zip(values, errs, strict=True)):
        cx = frame.x0 + slot * (i + 0.5)
        centres.append(cx)
        if not math.isfinite(v):
            continue
        top, w = frame.y(v), min(40.0, slot * 0.6)
        body.append(
            f'<rect x="{_num(cx - w / 2)}" y="{_num(min(top, zero))}" width="{_num(w)}" '
            f'height="{_num(max(abs(zero - top), 0.5))}" fill="{PALETTE[0]}"/>'
        )
        if e and math.isfinite(e):
            a, b = _num(frame.y(v - abs(e))), _num(frame.y(v + abs(e)))
            left, right, c = _num(cx - 5), _num(cx + 5), _num(cx)
            ink = 'stroke="#1d2430"'
            body.append(
                f'<line x1="{c}" x2="{c}" y1="{a}" y2="{b}" {ink}/>'
                f'<line x1="{left}" x2="{right}" y1="{a}" y2="{a}" {ink}/>'
                f'<line x1="{left}" x2="{right}" y1="{b}" y2="{b}" {ink}/>'
            )
    body.append(
        f'<line x1="{frame.x0}" x2="{frame.x1}" y1="{_num(zero)}" y2="{_num(zero)}" '
        f'stroke="{AXIS}"/>'
    )
    body += _x_labels(frame, labels, centres)
    return _svg(width, height, title, body)


def line_chart(
    x: Sequence[float],
    series: Mapping[str, Sequence[float | None]],
    *,
    title: str,
    x_label: str = "",
    y_label: str = "",
    width: int = 480,
    height: int = 220,
) -> str:
    """One polyline (with dots) per series over the shared ``x`` values; None = a gap."""
    width = fitted_width(width, title)
    ys = [v for vals in series.values() for v in vals if v is not None and math.isfinite(v)]
    lo, hi = min(ys, default=0.0), max(ys, default=1.0)
    frame = _Frame(width, height, lo, hi, legend=len(series) > 1)
    body = frame.y_axis(y_label)
    x_lo, x_hi = (min(x), max(x)) if len(x) else (0.0, 1.0)
    span = (x_hi - x_lo) or 1.0

    def px(v: float) -> float:
        return frame.x0 + 8 + (v - x_lo) / span * (frame.x1 - frame.x0 - 16)

    for i, (name, vals) in enumerate(series.items()):
        colour = PALETTE[i % len(PALETTE)]
        pts = [(px(a), frame.y(b)) for a, b in zip(x, vals, strict=True) if _ok(b)]
        if len(pts) > 1:
            path = " ".join(f"{_num(a)},{_num(b)}" for a, b in pts)
            body.append(
                f'<polyline points="{path}" fill="none" stroke="{colour}" '
                f'stroke-width="1.8"><title>{_e(name)}</title></polyline>'
            )
        body += [f'<circle cx="{_num(a)}" cy="{_num(b)}" r="2.8" fill="{colour}"/>' for a, b in pts]
    every = max(1, math.ceil(len(x) / 12))
    for t in list(x)[::every]:
        body.append(
            f'<text x="{_num(px(t))}" y="{frame.y0 + 14}" text-anchor="middle" font-size="11" '
            f'fill="{AXIS}" {FONT}>{_e(tick_label(t))}</text>'
        )
    body.append(
        f'<text x="{_num((frame.x0 + frame.x1) / 2)}" y="{height - 8}" text-anchor="middle" '
        f'font-size="12" fill="{AXIS}" {FONT}>{_e(x_label)}</text>'
    )
    if len(series) > 1:
        body += _legend(list(series))
    return _svg(width, height, title, body)


def _ok(v: float | None) -> bool:
    return v is not None and math.isfinite(v)
