"""Matplotlib figures (PNG, Agg backend; no display needed)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
# loaded now, not at the first figure: a stop (KeyboardInterrupt) that lands inside an extension module's first
# import leaves it half-registered, and the partial report drawn after the stop could not import it again
from matplotlib.backends import backend_agg  # noqa: E402,F401
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def heat_map_png(path: Path, stroke_mm, param_mm, values_percent, title: str, ylabel: str) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=110)
    lim = float(np.max(np.abs(values_percent)))
    im = ax.pcolormesh(stroke_mm, param_mm, values_percent, shading="nearest", cmap="RdBu_r", vmin=-lim, vmax=lim)
    fig.colorbar(im, ax=ax, label="error [%]")
    ax.set_xlabel("cylinder stroke s [mm]")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def residual_png(path: Path, layer, stroke_mm, residual_mm, title: str) -> None:
    fig, ax = plt.subplots(figsize=(6.4, 3.6), dpi=110)
    for name, marker in (("pitch", "o"), ("roll", "s")):
        sel = np.asarray(layer) == name
        if np.any(sel):
            ax.plot(np.flatnonzero(sel) + 1, np.asarray(residual_mm)[sel] * 1000.0, marker, label=name)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_xlabel("row")
    ax.set_ylabel("measured - model stroke [µm]")
    ax.set_title(title)
    ax.legend()
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def bars_png(path: Path, labels, groups: dict, ylabel: str, title: str) -> None:
    """Grouped bars: ``groups`` maps series name -> values (one per label)."""
    fig, ax = plt.subplots(figsize=(7.0, 3.8), dpi=110)
    n = len(groups)
    width = 0.8 / max(n, 1)
    x = np.arange(len(labels))
    for k, (name, vals) in enumerate(groups.items()):
        ax.bar(x + (k - (n - 1) / 2) * width, vals, width, label=name)
    ax.set_xticks(x, labels, rotation=0)
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def scatter_design_png(path: Path, points_deg, title: str) -> None:
    p = np.asarray(points_deg)
    fig, ax = plt.subplots(figsize=(4.2, 4.2), dpi=110)
    ax.plot(p[:, 0], p[:, 1], "o")
    for i, (a, b) in enumerate(p, start=1):
        ax.annotate(str(i), (a, b), textcoords="offset points", xytext=(3, 3), fontsize=7)
    ax.set_xlim(-5.2, 5.2)
    ax.set_ylim(-5.2, 5.2)
    ax.set_xlabel("target pitch [deg]")
    ax.set_ylabel("target roll [deg]")
    ax.set_title(title)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _save(fig, path: Path) -> None:
    """PNG bytes rendered in memory, then written atomically (a full disk never leaves half a figure)."""
    import io

    from ...log.atomic import write_atomic

    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    write_atomic(path, buf.getvalue())
