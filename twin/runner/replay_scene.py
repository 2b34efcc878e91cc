"""The table's Rerun scene for ``twin replay``: entity names, the 3-D table and cylinders, derived error
series, and the default blueprint.

3-D convention (metres): world origin at the pitch groove centre O, z up, pitch about y, roll about x. The
table hangs from O like a cradle: its centre is l below O; the two layers are boxes posed by the logged pitch
(pitch layer) and the full /tf rotation (table top). Each cylinder is an arrow from its base hinge (at m from
O) to its rod end on the groove circle (at r from O), from the logged cylinder lengths and the forward
kinematics, drawn at 100 Hz.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from ..core.geometry import LAYERS
from ..core.kinematics import forward_rad, theta_m_rad
from ..fmu.ssp import CYLINDERS
from ..log.replay import read_log, write_recording

ENTITY_ROOT = {"table": "/table", "compensator": "/compensator", **{c: f"/cylinders/{c}" for c in CYLINDERS}}
SCENE_RATE_HZ = 100.0


def _cylinder_points(layer: str, side: int, length_mm: np.ndarray):
    """Base hinge and rod end [m] of one cylinder for each logged length."""
    g = LAYERS[layer]
    x = np.asarray(forward_rad(np.clip(length_mm, g.s_min_mm - 1.0, g.s_max_mm + 1.0), g))
    th = theta_m_rad(g)
    a0 = -np.pi / 2 - th
    lateral = (g.L_mm / 2e3) * (1 if side == 2 else -1)
    hinge_2d = g.m_mm / 1e3 * np.array([np.cos(a0), np.sin(a0)])
    rod_2d = g.r_mm / 1e3 * np.stack([np.cos(a0 + th + x), np.sin(a0 + th + x)], axis=1)
    n = len(x)
    if layer == "pitch":   # plane x–z, sides at ±y
        base = np.tile([hinge_2d[0], lateral, hinge_2d[1]], (n, 1))
        end = np.column_stack([rod_2d[:, 0], np.full(n, lateral), rod_2d[:, 1]])
    else:                  # plane y–z, sides at ±x
        base = np.tile([lateral, hinge_2d[0], hinge_2d[1]], (n, 1))
        end = np.column_stack([np.full(n, lateral), rod_2d[:, 0], rod_2d[:, 1]])
    return base, end - base


def scene(rec, log) -> None:
    import rerun as rr

    table = log.fmu("table")
    comp = log.fmu("compensator")
    l4 = LAYERS["pitch"].l_mm / 1e3
    rec.log("/world/pitch_layer/box", rr.Boxes3D(centers=[[0, 0, -l4 + 0.03]], half_sizes=[[0.25, 0.22, 0.02]],
                                                  colors=[[90, 140, 200]], labels=["pitch layer"]), static=True)
    rec.log("/world/table/box", rr.Boxes3D(centers=[[0, 0, -l4 + 0.08]], half_sizes=[[0.24, 0.24, 0.02]],
                                            colors=[[220, 160, 60]], labels=["table (roll layer)"]), static=True)
    rec.log("/world/table/payload", rr.Boxes3D(centers=[[0, 0, -l4 + 0.2]], half_sizes=[[0.15, 0.15, 0.1]],
                                                colors=[[160, 160, 160]]), static=True)
    if table is not None:
        t = rr.TimeColumn("sim_time", duration=table.times_s)
        pitch = table.columns["pitch_rad"]
        q = np.column_stack([np.zeros_like(pitch), np.sin(pitch / 2), np.zeros_like(pitch), np.cos(pitch / 2)])
        rec.send_columns("/world/pitch_layer", indexes=[t], columns=rr.Transform3D.columns(quaternion=q))
        for axis in ("pitch", "roll"):
            for key in (f"{axis}_rad", f"{axis}_measured_rad"):
                rec.send_columns(f"/table/deg/{key.replace('_rad', '_deg')}", indexes=[t],
                                 columns=rr.Scalars.columns(scalars=np.degrees(table.columns[key])))
            if comp is not None and len(comp.times_ns) == len(table.times_ns):
                target = comp.columns[f"target_{axis}_rad"]
                rec.send_columns(f"/table/deg/target_{axis}_deg", indexes=[t],
                                 columns=rr.Scalars.columns(scalars=np.degrees(target)))
                rec.send_columns(f"/table/error/{axis}_deg", indexes=[t], columns=rr.Scalars.columns(
                    scalars=np.degrees(table.columns[f"{axis}_measured_rad"] - target)))
    for inst, (layer, side) in CYLINDERS.items():
        ch = log.fmu(inst)
        if ch is None:
            continue
        ts = ch.times_s
        keep = np.flatnonzero(np.diff(np.floor(ts * SCENE_RATE_HZ), prepend=-1) > 0)
        base, vec = _cylinder_points(layer, side, ch.columns["length_mm"][keep])
        rec.send_columns(f"/world/cylinders/{inst}", indexes=[rr.TimeColumn("sim_time", duration=ts[keep])],
                         columns=rr.Arrows3D.columns(origins=base, vectors=vec))


def blueprint():
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.Spatial3DView(name="table", origin="/world"),
                         rrb.TextLogView(name="events", origin="/events")),
            rrb.Vertical(
                rrb.TimeSeriesView(name="angles [deg]", origin="/table/deg"),
                rrb.TimeSeriesView(name="errors (measured − target) [deg]", origin="/table/error"),
                rrb.TimeSeriesView(name="cylinder lengths [mm]", origin="/cylinders",
                                   contents=["/cylinders/*/length_mm", "/cylinders/*/length_cmd_mm"]),
                rrb.TimeSeriesView(name="chamber pressures [Pa]", origin="/cylinders",
                                   contents=["/cylinders/*/p_a_Pa", "/cylinders/*/p_b_Pa"]),
            ),
            column_shares=[2, 3],
        ),
        collapse_panels=True,
    )


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def replay(log_path: Path, save: Path | None = None) -> dict:
    """Write the recording (``save`` or LOG.rrd next to the log); open the viewer when a display exists and no
    ``save`` was asked for."""
    log_path = Path(log_path)
    log = read_log(log_path)
    out = Path(save) if save else log_path.with_suffix(".rrd")
    run_id = log.metadata.get("run", {}).get("run_id")
    write_recording(log, out, ENTITY_ROOT, scene=scene, blueprint=blueprint(), recording_id=run_id)
    opened = False
    if save is None and has_display() and shutil.which("rerun"):
        subprocess.Popen(["rerun", str(out)])
        opened = True
    counts = {c.topic: len(c.times_ns) for c in log.channels.values()}
    return {"rrd": str(out), "viewer": opened, "messages": counts}
