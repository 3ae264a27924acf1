"""Small line charts drawn with OpenCV (the planning plots), so no plotting library is needed.

A chart is returned as an RGB uint8 array; `mitk_ops.imageio.write_png` writes it (as BGR).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

# colour-blind safe (Okabe-Ito), RGB
PALETTE = ((0, 114, 178), (213, 94, 0), (0, 158, 115), (204, 121, 167), (230, 159, 0))
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass(frozen=True)
class Series:
    """One curve: points ``(x[i], y[i])`` (NaN y values leave a gap) and its legend label."""

    x: Sequence[float]
    y: Sequence[float]
    label: str
    dashed: bool = False


def _nice_ticks(low: float, high: float, target: int = 6) -> np.ndarray:
    """Round tick values covering ``low..high`` (1, 2 or 5 times a power of ten apart)."""
    span = max(high - low, 1e-12)
    raw = span / target
    magnitude = 10 ** np.floor(np.log10(raw))
    step = min((m * magnitude for m in (1, 2, 5, 10) if m * magnitude >= raw), default=raw)
    return np.arange(np.ceil(low / step) * step, high + step * 1e-6, step)


def _dashed_line(canvas, p, q, colour, dash_px: int = 8) -> None:
    length = float(np.hypot(q[0] - p[0], q[1] - p[1]))
    for start in np.arange(0.0, length, 2 * dash_px):
        a, b = start / max(length, 1e-9), min(start + dash_px, length) / max(length, 1e-9)
        u = (int(round(p[0] + a * (q[0] - p[0]))), int(round(p[1] + a * (q[1] - p[1]))))
        v = (int(round(p[0] + b * (q[0] - p[0]))), int(round(p[1] + b * (q[1] - p[1]))))
        cv2.line(canvas, u, v, colour, 2, cv2.LINE_AA)


def _text(canvas: np.ndarray, text: str, origin: tuple[int, int], scale: float = 0.45) -> None:
    cv2.putText(canvas, text, origin, _FONT, scale, (40, 40, 40), 1, cv2.LINE_AA)


def line_chart(
    series: Sequence[Series],
    *,
    title: str,
    x_label: str,
    y_label: str,
    y_range: tuple[float, float] | None = None,
    x_log: bool = False,
    guides: Sequence[tuple[float, str]] = (),
    size: tuple[int, int] = (480, 720),
) -> np.ndarray:
    """Draw curves on shared axes.

    Parameters
    ----------
    series : sequence of Series
    title, x_label, y_label : str
    y_range : (low, high), optional
        Default: the range of the data and the guides.
    x_log : bool
        Logarithmic x axis (ticks at the data's x values).
    guides : sequence of (y, label)
        Horizontal dashed lines (targets, tolerances).
    size : (rows, cols)

    Returns
    -------
    chart : (rows, cols, 3) uint8, RGB

    Examples
    --------
    >>> chart = line_chart([Series([1, 2, 3], [0.2, 0.8, 0.99], "P")], title="t",
    ...                    x_label="n", y_label="p")
    >>> chart.shape, chart.dtype
    ((480, 720, 3), dtype('uint8'))
    """
    rows, cols = size
    canvas = np.full((rows, cols, 3), 255, np.uint8)
    left, right, top, bottom = 78, cols - 20, 40, rows - 60

    def axis_x(x):
        x = np.asarray(x, np.float64)
        return np.log10(x) if x_log else x

    all_x = np.concatenate([np.asarray(s.x, np.float64) for s in series])
    all_y = np.concatenate([np.asarray(s.y, np.float64) for s in series])
    all_y = all_y[np.isfinite(all_y)]
    x_low, x_high = float(axis_x(all_x).min()), float(axis_x(all_x).max())
    if x_high == x_low:
        x_low, x_high = x_low - 1, x_high + 1
    if y_range is None:
        values = np.concatenate([all_y, [g[0] for g in guides]])
        y_range = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
    y_low, y_high = y_range
    if y_high == y_low:
        y_low, y_high = y_low - 1, y_high + 1

    def to_u(x):
        return left + (axis_x(x) - x_low) / (x_high - x_low) * (right - left)

    def to_v(y):
        return bottom - (np.asarray(y, np.float64) - y_low) / (y_high - y_low) * (bottom - top)

    cv2.rectangle(canvas, (left, top), (right, bottom), (90, 90, 90), 1)
    for tick in _nice_ticks(y_low, y_high):
        v = int(round(float(to_v(tick))))
        cv2.line(canvas, (left, v), (right, v), (225, 225, 225), 1)
        _text(canvas, f"{tick:g}", (26, v + 5))
    x_ticks = np.unique(all_x)
    if x_log or x_ticks.size > 12:
        x_ticks = x_ticks if x_log else _nice_ticks(x_low, x_high, 10)
    for tick in x_ticks:
        u = int(round(float(to_u(tick))))
        cv2.line(canvas, (u, bottom), (u, bottom + 5), (90, 90, 90), 1)
        _text(canvas, f"{tick:g}", (u - 10, bottom + 20))
    for y, label in guides:
        v = int(round(float(to_v(y))))
        for u in range(left, right, 12):
            cv2.line(canvas, (u, v), (min(u + 6, right), v), (120, 120, 120), 1)
        _text(canvas, label, (right - 8 * len(label) - 5, v - 5), 0.4)
    for i, s in enumerate(series):
        colour = PALETTE[i % len(PALETTE)]
        points = [
            (int(round(u)), int(round(v)))
            for u, v in zip(to_u(s.x), to_v(s.y), strict=True)
            if np.isfinite(u) and np.isfinite(v)
        ]
        for p, q in zip(points[:-1], points[1:], strict=False):
            if s.dashed:
                _dashed_line(canvas, p, q, colour)
            else:
                cv2.line(canvas, p, q, colour, 2, cv2.LINE_AA)
        for p in points:
            cv2.circle(canvas, p, 3, colour, -1, cv2.LINE_AA)
        legend_v = top + 15 + 18 * i
        cv2.line(canvas, (left + 10, legend_v), (left + 35, legend_v), colour, 2)
        _text(canvas, s.label, (left + 42, legend_v + 5))
    _text(canvas, title, (left, 25), 0.55)
    _text(canvas, x_label, ((left + right) // 2 - 4 * len(x_label), rows - 20))
    # the y label runs up the left edge: drawn on a strip, rotated
    strip = np.full((20, bottom - top, 3), 255, np.uint8)
    _text(strip, y_label, (max(0, (bottom - top) // 2 - 4 * len(y_label)), 15))
    canvas[top:bottom, 2:22] = np.rot90(strip)
    return canvas
