"""Pictures people look at: BEV scenes with boxes and histograms, as PNG (matplotlib, Agg backend)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

CLASS_COLOURS = {"Car": "#1f77b4", "Pedestrian": "#d62728", "Cyclist": "#2ca02c"}
OTHER_COLOUR = "#7f7f7f"


@dataclass(frozen=True)
class BoxLayer:
    """A set of boxes drawn in one style. ``boxes`` is ``(N, 7)``; ``labels`` ``(N,)``."""

    name: str
    boxes: np.ndarray
    labels: Sequence[str]
    linestyle: str = "-"
    linewidth: float = 1.2
    colour: str | None = None  # None: by class


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: Path) -> Path:
    """Lay out, write atomically (temp file, then rename) and close a matplotlib figure."""
    import matplotlib.pyplot as plt

    from ss3dctl.engine.files import atomic_path

    fig.tight_layout()
    path = Path(path)
    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    return path


def draw_bev(ax, points: np.ndarray, layers: Sequence[BoxLayer], x_range=(-10.0, 75.0), y_range=(-42.0, 42.0), max_points: int = 120_000) -> None:
    """Draw points (coloured by height) and box layers on a matplotlib axis, x forward = up."""
    from ss3dctl.geometry.boxes import bev_corners

    pts = np.asarray(points)
    if len(pts) > max_points:  # keep the PNG light; subsample evenly
        pts = pts[:: int(np.ceil(len(pts) / max_points))]
    keep = (pts[:, 0] >= x_range[0]) & (pts[:, 0] <= x_range[1]) & (pts[:, 1] >= y_range[0]) & (pts[:, 1] <= y_range[1])
    pts = pts[keep]
    # Plot with x forward pointing up and y left pointing left: horizontal axis = -y.
    ax.scatter(-pts[:, 1], pts[:, 0], s=0.4, c=np.clip(pts[:, 2], -2.0, 1.0), cmap="viridis", linewidths=0, rasterized=True)
    for layer in layers:
        boxes = np.asarray(layer.boxes, dtype=np.float64).reshape(-1, 7)
        if len(boxes) == 0:
            continue
        corners = bev_corners(boxes)
        for box, poly, label in zip(boxes, corners, layer.labels):
            colour = layer.colour or CLASS_COLOURS.get(label, OTHER_COLOUR)
            closed = np.vstack([poly, poly[:1]])
            ax.plot(-closed[:, 1], closed[:, 0], layer.linestyle, color=colour, linewidth=layer.linewidth)
            front = box[:2] + 0.5 * box[3] * np.array([np.cos(box[6]), np.sin(box[6])])
            ax.plot([-box[1], -front[1]], [box[0], front[0]], layer.linestyle, color=colour, linewidth=layer.linewidth)
    ax.set_xlim(-y_range[1], -y_range[0])
    ax.set_ylim(*x_range)
    ax.set_aspect("equal")
    ax.set_xlabel("-y (m)")
    ax.set_ylabel("x (m)")


def bev_png(path: Path, points: np.ndarray, layers: Sequence[BoxLayer], title: str = "", **ranges) -> Path:
    """Write one BEV picture of a scene with its box layers to ``path`` (PNG)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 8), dpi=110)
    draw_bev(ax, points, layers, **ranges)
    handles = [plt.Line2D([], [], color=c, label=n) for n, c in CLASS_COLOURS.items()]
    handles += [plt.Line2D([], [], color="k", linestyle=l.linestyle, label=l.name) for l in layers]
    ax.legend(handles=handles, loc="upper right", fontsize=7)
    if title:
        ax.set_title(title)
    return save_png(fig, path)


def bev_panels_png(path: Path, panels: Sequence[tuple[str, np.ndarray, Sequence[BoxLayer]]], **ranges) -> Path:
    """Several BEV panels side by side (e.g. before / after break-background / after compose)."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, len(panels), figsize=(6 * len(panels), 6.5), dpi=100, squeeze=False)
    for ax, (title, points, layers) in zip(axes[0], panels):
        draw_bev(ax, points, layers, **ranges)
        ax.set_title(title)
    return save_png(fig, path)


def mining_histograms_png(report: dict, path: Path, classes: Sequence[str]) -> Path:
    """mine's histograms behind lambda_u and lambda_v per class (``report``: mine's per-class
    report), with the chosen breakpoint marked."""
    plt = _pyplot()
    fig, axes = plt.subplots(2, len(classes), figsize=(4 * len(classes), 6), dpi=100, squeeze=False)
    for col, c in enumerate(classes):
        for row, (key, lam, title) in enumerate((("dlf", "lambda_u", "classification loss"), ("dcs", "lambda_v", "1 - paired IoU"))):
            ax = axes[row][col]
            hist = report[c][key]["histogram"]
            if hist["counts"]:
                edges = np.asarray(hist["edges"])
                ax.bar(edges[:-1], hist["counts"], width=np.diff(edges), align="edge", color="#9ecae1", edgecolor="#3182bd")
                if np.isfinite(report[c][key][lam]):
                    capped = " (capped)" if report[c][key].get("capped") else ""
                    ax.axvline(report[c][key][lam], color="blue", linestyle="--", label=f"{lam} = {report[c][key][lam]:.3f}{capped}")
                    if report[c][key].get("capped") and np.isfinite(report[c][key]["breakpoint"]):
                        ax.axvline(report[c][key]["breakpoint"], color="grey", linestyle=":", label=f"breakpoint {report[c][key]['breakpoint']:.3f}")
                    ax.legend(fontsize=7)
            else:
                ax.text(0.5, 0.5, "too few candidates", ha="center", va="center", transform=ax.transAxes)
            ax.set_title(f"{c}: {title}", fontsize=9)
    return save_png(fig, path)
