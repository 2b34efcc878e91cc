"""Rerun recording and PNG of a shadow run (``twin shadow --out DIR``): the twin's predicted inclinometer reading
overlaid on the measured one.

Entities (timeline ``sim_time`` = record time): /shadow/pitch/{measured,predicted,residual}_deg and the same
for roll, from the log's /fmu/shadow channel; the SwingTable FMU's own signals under /twin/table; a blueprint
with one view per axis (measured and predicted overlaid) and one of the residuals.
"""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from ...log.atomic import write_atomic
from ...log.rerun.replay import time_column, write_recording


class ShadowScene:
    """The /fmu/shadow columns of each replayed batch under /shadow/<axis>/{measured,predicted,residual}_deg."""

    full_rate_instances = ()

    def start(self, rec, metadata) -> None:
        pass

    def batch(self, rec, batch) -> None:
        import rerun as rr

        if "shadow" not in batch.fmu:
            return
        times_ns, cols = batch.fmu["shadow"]
        t = time_column(times_ns)
        for axis in ("pitch", "roll"):
            for kind in ("measured", "predicted", "residual"):
                rec.send_columns(f"/shadow/{axis}/{kind}_deg", indexes=[t],
                                 columns=rr.Scalars.columns(scalars=cols[f"{axis}_{kind}_deg"]))


def shadow_blueprint():
    """The blueprint of a shadow recording (offline and live): one view per axis, measured and predicted
    overlaid, and one of the residuals."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(rrb.Vertical(
        rrb.TimeSeriesView(name="pitch: measured vs twin [deg]", origin="/shadow/pitch",
                           contents=["/shadow/pitch/measured_deg", "/shadow/pitch/predicted_deg"]),
        rrb.TimeSeriesView(name="roll: measured vs twin [deg]", origin="/shadow/roll",
                           contents=["/shadow/roll/measured_deg", "/shadow/roll/predicted_deg"]),
        rrb.TimeSeriesView(name="residuals (measured − twin) [deg]", origin="/shadow",
                           contents=["/shadow/pitch/residual_deg", "/shadow/roll/residual_deg"]),
    ), collapse_panels=True)


def shadow_recording(mcap_path: Path, rrd_path: Path) -> dict:
    """Stream the shadow log into ``rrd_path``: the overlay under /shadow/…, the FMU's own signals under
    /twin/table, every sample (records are 10–1000 Hz)."""
    return write_recording(mcap_path, rrd_path, {"table": "/twin/table", "shadow": None}, scene=ShadowScene(),
                           blueprint=shadow_blueprint())


def shadow_png(path: Path, rec, pitch_pred_rad, roll_pred_rad, result: dict) -> None:
    """Residuals over time per axis, and the window estimates of Δr4, Δr5 with ±1.96 se and the drift events."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8.0, 7.5), dpi=100, sharex=True)
    t = rec.time_s
    for ax, (name, pred) in zip(axes[:2], (("pitch", pitch_pred_rad), ("roll", roll_pred_rad))):
        res = getattr(rec, f"{name}_measured_deg") - np.degrees(pred)
        ax.plot(t, res * 1e3, lw=0.5, label="sample")
        for b in result["residual_blocks"]:
            ax.hlines([b[name]["bias_deg"] * 1e3], b["t_start_s"], b["t_end_s"], colors="k", lw=1.5)
        ax.set_ylabel(f"{name} residual [mdeg]")
        ax.set_title(f"{name}: measured − twin (black: bias per {result['settings']['block_s']:g} s block)")
    ax = axes[2]
    est = result["estimates"]
    if est:
        te = np.array([e["time_s"] for e in est])
        for p, c in (("delta_r4", "C0"), ("delta_r5", "C1")):
            v = np.array([e[f"{p}_mm"] for e in est])
            se = np.array([e[f"{p}_se_mm"] for e in est])
            ax.plot(te, v, "o-", ms=3, color=c, label=p.replace("delta_r", "Δr"))
            ax.fill_between(te, v - 1.96 * se, v + 1.96 * se, color=c, alpha=0.2)
    for ev in result["drift_events"]:
        ax.axvline(ev["time_s"], color="r", lw=1)
    ax.set_ylabel("window estimate [mm]")
    ax.set_xlabel("record time [s]")
    ax.legend(loc="best")
    fig.tight_layout()
    buf = io.BytesIO()   # rendered in memory, then written atomically: a full disk never leaves half a figure
    fig.savefig(buf, format="png")
    plt.close(fig)
    write_atomic(path, buf.getvalue())
