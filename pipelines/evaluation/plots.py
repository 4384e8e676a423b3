"""Small PNG charts drawn with OpenCV (matplotlib is not a dependency of this project).

Two chart kinds, both taking ``series``: ``{name: (xs, ys)}``, one colour per name, in order:

- :func:`line_plot` / :func:`line_plot_image`: lines with markers (sweeps: a metric against a setting).
- :func:`scatter_plot` / :func:`scatter_plot_image`: markers only, each point optionally labelled
  (trade-off charts such as a speed/quality Pareto plot).

Each ``*_image`` function returns the chart as a ``(H, W, 3)`` uint8 **RGB** array, so several charts
can be put side by side with :func:`panel_grid` and written with :func:`save_png` (atomic); the
path variants draw and write in one call. Non-finite points (NaN, inf) are skipped and break a line;
on a log axis, non-positive values are skipped too. Axis ticks are "nice" numbers (1, 2, 5 x 10^k),
or decades on a log axis, unless ``xticks`` gives ``[(value, label), ...]`` explicitly (categorical
axes: put the categories at 0, 1, 2, ... and label them). Text is OpenCV's Hershey font, ASCII only.

    from pipelines.evaluation.plots import line_plot
    line_plot("psnr.png", {"model": ([0, 45, 90], [24.1, 22.0, 21.3])}, "Roll", "degrees", "PSNR (dB)")
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pointweave.atomic import atomic_file

__all__ = ["PlotStyle", "PALETTE", "line_plot", "line_plot_image", "scatter_plot", "scatter_plot_image",
           "panel_grid", "save_png", "nice_ticks", "log_ticks"]

Series = dict[str, tuple[Sequence[float], Sequence[float]]]
Ticks = Sequence[tuple[float, str]]

# matplotlib's "tab10" colours, RGB
PALETTE: tuple[tuple[int, int, int], ...] = (
    (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189),
    (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207),
)
_FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class PlotStyle:
    """Sizes in pixels. ``width``/``height`` are the whole chart, legend included."""

    width: int = 560
    height: int = 380
    margin_left: int = 64
    margin_right: int = 16
    margin_top: int = 34
    margin_bottom: int = 50
    font_scale: float = 0.42
    title_scale: float = 0.5
    line_width: int = 2
    marker_radius: int = 4
    background: tuple[int, int, int] = (255, 255, 255)
    grid: tuple[int, int, int] = (225, 225, 225)
    ink: tuple[int, int, int] = (40, 40, 40)


def nice_ticks(lo: float, hi: float, target: int = 5) -> list[float]:
    """Ticks at multiples of 1, 2 or 5 x 10^k covering ``[lo, hi]`` with about ``target`` steps."""
    if not (math.isfinite(lo) and math.isfinite(hi)) or hi <= lo:
        return [lo] if math.isfinite(lo) else []
    raw = (hi - lo) / max(1, target)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks, k = [], 0
    while first + k * step <= hi + 1e-9 * step:
        ticks.append(round(first + k * step, 12))
        k += 1
    return ticks


def log_ticks(lo: float, hi: float) -> list[float]:
    """Decades in ``[lo, hi]`` (``lo > 0``); with fewer than two, also 2 and 5 x 10^k."""
    if not (lo > 0 and hi >= lo):
        return []
    e0, e1 = math.floor(math.log10(lo)), math.ceil(math.log10(hi))
    eps = 1e-9
    decades = [10.0 ** e for e in range(e0, e1 + 1) if lo * (1 - eps) <= 10.0 ** e <= hi * (1 + eps)]
    if len(decades) >= 2:
        step = max(1, math.ceil(len(decades) / 8))  # at most ~8 labels, e.g. 1e-4 ... 1e4 every 2nd
        return decades[::step]
    return [m * 10.0 ** e for e in range(e0, e1 + 1) for m in (1, 2, 5)
            if lo * (1 - eps) <= m * 10.0 ** e <= hi * (1 + eps)]


def _fmt(value: float) -> str:
    if value == 0:
        return "0"
    if abs(value) >= 1e4 or abs(value) < 1e-2:
        return f"{value:.0e}".replace("e+0", "e").replace("e-0", "e-").replace("e+", "e")
    return f"{value:.3g}"


def _finite_pairs(xs: Sequence[float], ys: Sequence[float], log_x: bool,
                  log_y: bool) -> list[tuple[float, float] | None]:
    """Points in order, ``None`` where one is unusable (a break in the line)."""
    out: list[tuple[float, float] | None] = []
    for x, y in zip(xs, ys, strict=True):
        x = float("nan") if x is None else float(x)
        y = float("nan") if y is None else float(y)
        ok = math.isfinite(x) and math.isfinite(y) and (not log_x or x > 0) and (not log_y or y > 0)
        out.append((x, y) if ok else None)
    return out


def _range(values: list[float], log: bool) -> tuple[float, float]:
    if not values:
        return (1.0, 10.0) if log else (0.0, 1.0)
    lo, hi = min(values), max(values)
    if log:
        lo, hi = math.log10(lo), math.log10(hi)
    if hi - lo < 1e-12:
        pad = 0.5 if log else max(abs(lo) * 0.05, 0.5)
        lo, hi = lo - pad, hi + pad
    else:
        pad = 0.06 * (hi - lo)
        lo, hi = lo - pad, hi + pad
    return (10 ** lo, 10 ** hi) if log else (lo, hi)


def _text(img: np.ndarray, text: str, org: tuple[int, int], scale: float, color, anchor: str = "left",
          thickness: int = 1) -> None:
    (w, h), _ = cv2.getTextSize(text, _FONT, scale, thickness)
    x, y = org
    if anchor == "center":
        x -= w // 2
    elif anchor == "right":
        x -= w
    cv2.putText(img, text, (int(x), int(y)), _FONT, scale, color, thickness, cv2.LINE_AA)


def _chart(series: Series, title: str, xlabel: str, ylabel: str, log_x: bool, log_y: bool, connect: bool,
           labels: dict[str, Sequence[str]] | None, xticks: Ticks | None, style: PlotStyle,
           y_range: tuple[float, float] | None) -> np.ndarray:
    st = style
    names = list(series)
    legend_w = 0
    if names:
        legend_w = max(cv2.getTextSize(n, _FONT, st.font_scale, 1)[0][0] for n in names) + 40
    img = np.full((st.height, st.width, 3), st.background, np.uint8)  # drawn in RGB order throughout
    x0, y0 = st.margin_left, st.margin_top
    x1, y1 = st.width - st.margin_right - legend_w, st.height - st.margin_bottom
    pts = {n: _finite_pairs(*series[n], log_x, log_y) for n in names}
    all_x = [p[0] for v in pts.values() for p in v if p is not None]
    all_y = [p[1] for v in pts.values() for p in v if p is not None]
    if xticks:
        all_x += [float(v) for v, _ in xticks if (not log_x or v > 0)]
    xlo, xhi = _range(all_x, log_x)
    ylo, yhi = y_range if y_range is not None else _range(all_y, log_y)

    def px(x: float) -> int:
        t = (math.log10(x) - math.log10(xlo)) / (math.log10(xhi) - math.log10(xlo)) if log_x else \
            (x - xlo) / (xhi - xlo)
        return int(round(x0 + t * (x1 - x0)))

    def py(y: float) -> int:
        t = (math.log10(y) - math.log10(ylo)) / (math.log10(yhi) - math.log10(ylo)) if log_y else \
            (y - ylo) / (yhi - ylo)
        return int(round(y1 - t * (y1 - y0)))

    # grid and ticks
    xt = list(xticks) if xticks else [(v, _fmt(v)) for v in (log_ticks(xlo, xhi) if log_x else nice_ticks(xlo, xhi))]
    yt = [(v, _fmt(v)) for v in (log_ticks(ylo, yhi) if log_y else nice_ticks(ylo, yhi))]
    for v, lab in xt:
        if (log_x and v <= 0) or not (xlo <= v <= xhi):
            continue
        cv2.line(img, (px(v), y0), (px(v), y1), st.grid, 1)
        _text(img, lab, (px(v), y1 + 16), st.font_scale, st.ink, "center")
    for v, lab in yt:
        if (log_y and v <= 0) or not (ylo <= v <= yhi):
            continue
        cv2.line(img, (x0, py(v)), (x1, py(v)), st.grid, 1)
        _text(img, lab, (x0 - 6, py(v) + 4), st.font_scale, st.ink, "right")
    cv2.rectangle(img, (x0, y0), (x1, y1), st.ink, 1)
    _text(img, title, ((x0 + x1) // 2, y0 - 12), st.title_scale, st.ink, "center")
    _text(img, xlabel, ((x0 + x1) // 2, st.height - 12), st.font_scale, st.ink, "center")
    if ylabel:  # rotated: draw on a strip, turn it, paste it left of the axis
        (w, h), base = cv2.getTextSize(ylabel, _FONT, st.font_scale, 1)
        strip = np.full((h + base + 4, w + 4, 3), st.background, np.uint8)
        _text(strip, ylabel, (2, h + 2), st.font_scale, st.ink)
        strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
        top = max(0, (y0 + y1) // 2 - strip.shape[0] // 2)
        strip = strip[: img.shape[0] - top]
        img[top:top + strip.shape[0], 2:2 + strip.shape[1]] = strip
    if not all_y:
        _text(img, "no finite data", ((x0 + x1) // 2, (y0 + y1) // 2), st.font_scale, st.ink, "center")

    # data, clipped to the plot box
    layer = img.copy()
    notes: list[tuple[str, tuple[int, int], tuple[int, int, int]]] = []
    for i, name in enumerate(names):
        colour = PALETTE[i % len(PALETTE)]
        prev = None
        for k, p in enumerate(pts[name]):
            if p is None:
                prev = None
                continue
            q = (px(p[0]), py(p[1]))
            if connect and prev is not None:
                cv2.line(layer, prev, q, colour, st.line_width, cv2.LINE_AA)
            cv2.circle(layer, q, st.marker_radius, colour, -1, cv2.LINE_AA)
            if labels and name in labels and k < len(labels[name]) and labels[name][k]:
                notes.append((str(labels[name][k]), (q[0] + 6, q[1] - 6), colour))
            prev = q
    img[y0:y1 + 1, x0:x1 + 1] = layer[y0:y1 + 1, x0:x1 + 1]
    for note, org, colour in notes:  # point labels may run past the box into the margin
        _text(img, note, org, st.font_scale * 0.9, colour)
    # legend, right of the plot box
    for i, name in enumerate(names):
        colour = PALETTE[i % len(PALETTE)]
        ly = y0 + 12 + 18 * i
        lx = x1 + 10
        if connect:
            cv2.line(img, (lx, ly - 4), (lx + 20, ly - 4), colour, st.line_width, cv2.LINE_AA)
        cv2.circle(img, (lx + 10, ly - 4), st.marker_radius, colour, -1, cv2.LINE_AA)
        _text(img, name, (lx + 26, ly), st.font_scale, st.ink)
    return img


def line_plot_image(series: Series, title: str = "", xlabel: str = "", ylabel: str = "", log_x: bool = False,
                    log_y: bool = False, xticks: Ticks | None = None, style: PlotStyle | None = None,
                    y_range: tuple[float, float] | None = None) -> np.ndarray:
    """A line chart ``(H, W, 3)`` uint8 RGB: one line with markers per series ``{name: (xs, ys)}``."""
    return _chart(series, title, xlabel, ylabel, log_x, log_y, True, None, xticks, style or PlotStyle(), y_range)


def scatter_plot_image(series: Series, title: str = "", xlabel: str = "", ylabel: str = "", log_x: bool = False,
                       log_y: bool = False, labels: dict[str, Sequence[str]] | None = None,
                       xticks: Ticks | None = None, style: PlotStyle | None = None,
                       y_range: tuple[float, float] | None = None) -> np.ndarray:
    """A scatter chart ``(H, W, 3)`` uint8 RGB; ``labels[name][k]`` (optional) is written beside point k."""
    return _chart(series, title, xlabel, ylabel, log_x, log_y, False, labels, xticks, style or PlotStyle(), y_range)


def save_png(path: str | os.PathLike, image: np.ndarray) -> Path:
    """Write an ``(H, W, 3)`` uint8 RGB array as PNG, atomically (write, then rename)."""
    path = Path(path)
    with atomic_file(path, overwrite=True, suffix=".png") as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: OpenCV could not write the PNG")
    return path


def panel_grid(images: Sequence[np.ndarray], cols: int | None = None,
               background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Charts ``[(H_i, W_i, 3)]`` in a grid of ``cols`` columns (default: up to 3), row-major."""
    if not images:
        raise ValueError("panel_grid needs at least one image")
    cols = cols or min(3, len(images))
    rows = math.ceil(len(images) / cols)
    h = max(im.shape[0] for im in images)
    w = max(im.shape[1] for im in images)
    out = np.full((rows * h, cols * w, 3), background, np.uint8)
    for i, im in enumerate(images):
        r, c = divmod(i, cols)
        out[r * h:r * h + im.shape[0], c * w:c * w + im.shape[1]] = im
    return out


def line_plot(path: str | os.PathLike, series: Series, title: str = "", xlabel: str = "", ylabel: str = "",
              log_x: bool = False, **kwargs) -> Path:
    """Draw :func:`line_plot_image` and write it to ``path`` (PNG); returns the path."""
    return save_png(path, line_plot_image(series, title, xlabel, ylabel, log_x=log_x, **kwargs))


def scatter_plot(path: str | os.PathLike, series: Series, title: str = "", xlabel: str = "", ylabel: str = "",
                 log_x: bool = False, **kwargs) -> Path:
    """Draw :func:`scatter_plot_image` and write it to ``path`` (PNG); returns the path."""
    return save_png(path, scatter_plot_image(series, title, xlabel, ylabel, log_x=log_x, **kwargs))
