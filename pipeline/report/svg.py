"""Small SVG figures written directly: a scatter plot with polylines and a line chart.

Coordinates are data units; `Frame` maps them into the figure's pixel box with equal
scale on both axes (for maps of cameras) or independent scales (for charts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from html import escape

import numpy as np


@dataclass
class Frame:
    """A data-to-pixel map of an SVG figure (y up in data, down in pixels)."""

    width: int
    height: int
    lo: np.ndarray  # (2,) data minimum
    hi: np.ndarray  # (2,) data maximum
    margin: int = 34
    equal: bool = True
    parts: list[str] = field(default_factory=list)

    @classmethod
    def around(cls, points: np.ndarray, width: int, height: int, equal: bool = True, pad: float = 0.05) -> "Frame":
        pts = np.asarray(points, float).reshape(-1, 2)
        pts = pts[np.all(np.isfinite(pts), axis=1)]
        lo, hi = (pts.min(axis=0), pts.max(axis=0)) if len(pts) else (np.zeros(2), np.ones(2))
        span = np.maximum(hi - lo, 1e-9)
        return cls(width, height, lo - pad * span, hi + pad * span, equal=equal)

    def _scale(self) -> np.ndarray:
        box = np.array([self.width - 2 * self.margin, self.height - 2 * self.margin], float)
        s = box / np.maximum(self.hi - self.lo, 1e-12)
        return np.full(2, s.min()) if self.equal else s

    def px(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) data -> (N, 2) pixels."""
        xy = np.asarray(xy, float).reshape(-1, 2)
        s = self._scale()
        centre_data = (self.lo + self.hi) / 2
        centre_px = np.array([self.width / 2, self.height / 2])
        p = (xy - centre_data) * s
        return np.column_stack([centre_px[0] + p[:, 0], centre_px[1] - p[:, 1]])

    def points(self, xy, color: str, r: float = 1.2, opacity: float = 0.6) -> None:
        for x, y in self.px(xy):
            self.parts.append(f'<circle cx="{x:.1f}" cy="{y:.1f}" r="{r}" fill="{color}" fill-opacity="{opacity}"/>')

    def polyline(self, xy, color: str, width: float = 2.0, dash: str = "") -> None:
        pts = " ".join(f"{x:.1f},{y:.1f}" for x, y in self.px(xy))
        extra = f' stroke-dasharray="{dash}"' if dash else ""
        self.parts.append(f'<polyline points="{pts}" fill="none" stroke="{color}" stroke-width="{width}"{extra}/>')

    def arrows(self, starts, ends, color: str, width: float = 1.5) -> None:
        for (x0, y0), (x1, y1) in zip(self.px(starts), self.px(ends)):
            self.parts.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" stroke="{color}" stroke-width="{width}"/>')

    def label(self, xy, text: str, color: str = "#222") -> None:
        (x, y), = self.px(xy)
        self.parts.append(f'<text x="{x + 4:.1f}" y="{y - 4:.1f}" font-size="11" fill="{color}">{escape(text)}</text>')

    def axes(self, xlabel: str, ylabel: str, ticks: bool = False) -> None:
        m, w, h = self.margin, self.width, self.height
        self.parts.append(f'<rect x="{m}" y="{m}" width="{w - 2 * m}" height="{h - 2 * m}" fill="none" stroke="#bbb"/>')
        self.parts.append(f'<text x="{w / 2:.0f}" y="{h - 8}" font-size="12" text-anchor="middle" fill="#444">{escape(xlabel)}</text>')
        self.parts.append(
            f'<text x="12" y="{h / 2:.0f}" font-size="12" text-anchor="middle" fill="#444" transform="rotate(-90 12 {h / 2:.0f})">{escape(ylabel)}</text>'
        )
        if ticks:
            for frac in (0.0, 0.5, 1.0):
                xv = self.lo[0] + frac * (self.hi[0] - self.lo[0])
                yv = self.lo[1] + frac * (self.hi[1] - self.lo[1])
                (px, _), = self.px([[xv, self.lo[1]]])
                (_, py), = self.px([[self.lo[0], yv]])
                self.parts.append(f'<text x="{px:.0f}" y="{h - m + 14}" font-size="10" text-anchor="middle" fill="#666">{xv:.4g}</text>')
                self.parts.append(f'<text x="{m - 4}" y="{py + 3:.0f}" font-size="10" text-anchor="end" fill="#666">{yv:.4g}</text>')

    def legend(self, items: list[tuple[str, str]]) -> None:
        y = self.margin + 14
        for color, text in items:
            self.parts.append(f'<rect x="{self.margin + 8}" y="{y - 9}" width="10" height="10" fill="{color}"/>')
            self.parts.append(f'<text x="{self.margin + 24}" y="{y}" font-size="11" fill="#333">{escape(text)}</text>')
            y += 15

    def svg(self, title: str) -> str:
        body = "\n".join(self.parts)
        return (
            f'<svg xmlns="http://www.w3.org/2000/svg" width="{self.width}" height="{self.height}" viewBox="0 0 {self.width} {self.height}" '
            f'role="img" aria-label="{escape(title)}"><title>{escape(title)}</title>{body}</svg>'
        )


def line_chart(x, series: list[tuple[str, str, np.ndarray]], width: int, height: int, xlabel: str, ylabel: str, title: str) -> str:
    """A chart of one or more (label, colour, y) series over x (independent axis scales)."""
    x = np.asarray(x, float)
    ys = [np.asarray(y, float) for _, _, y in series]
    pts = np.concatenate([np.column_stack([x, y]) for y in ys]) if ys else np.zeros((0, 2))
    f = Frame.around(pts, width, height, equal=False, pad=0.02)
    f.margin = 46
    f.axes(xlabel, ylabel, ticks=True)
    for (label, color, _), y in zip(series, ys):
        f.polyline(np.column_stack([x, y]), color, 1.6)
    if len(series) > 1:
        f.legend([(c, label) for label, c, _ in series])
    return f.svg(title)
