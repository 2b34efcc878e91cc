"""The table's Rerun scene for ``twin replay``: entity names, the 3-D table and cylinders, derived error
series, and the default blueprint.

3-D convention (metres): world origin at the pitch groove centre O, z up, pitch about y, roll about x. The
table hangs from O like a cradle: its centre is l below O; the two layers are boxes posed by the logged pitch
(pitch layer) and the full /tf rotation (table top). Each cylinder is an arrow from its base hinge (at m from
O) to its rod end on the groove circle (at r from O), from the logged cylinder lengths and the forward
kinematics, drawn on an exact 10 ms grid plus the run's last step. The payload box is shown while the table
carries a payload (logged at the step of each change of ``table.payload_kg``, at full rate; cleared at 0 kg).

What is replayed (to keep the .rrd small): every /fmu field, /tf and the derived series at ``--rate`` (default
100 Hz: the first step of every 10 ms, and the last step), all /events, /params and the run metadata; ``--every
1`` replays every step.
"""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import numpy as np

from ...core.geometry import PAPER_TABLE, TableSpec
from ...core.kinematics import forward_rad, theta_m_rad
from ...fmu.ssp import CYLINDERS
from ...log.rerun.replay import time_column, write_recording

ENTITY_ROOT = {"table": "/table", "compensator": "/compensator", **{c: f"/cylinders/{c}" for c in CYLINDERS}}
ARROW_GRID_NS = 10_000_000      # cylinder arrows every 10 ms (exact on the log's integer-ns times)
DEFAULT_RATE_HZ = 100.0


def _cylinder_points(layer: str, side: int, length_mm: np.ndarray, table: TableSpec = PAPER_TABLE):
    """Base hinge and rod end [m] of one cylinder of ``table`` for each logged length."""
    g = table.layers[layer]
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


class Scene:
    """The 3-D scene of ``table`` (the log's own: its dimensions scale the boxes with the pitch layer's centre
    radius, 1 for the paper's table) and derived series, fed batch by batch by ``write_recording``."""

    def __init__(self, table: TableSpec = PAPER_TABLE):
        self.payload_kg = None
        self.table = table
        self.scale = table.pitch.l_mm / PAPER_TABLE.pitch.l_mm

    def start(self, rec, metadata) -> None:
        import rerun as rr

        l4, k = self.table.pitch.l_mm / 1e3, self.scale
        rec.log("/world/pitch_layer/box", rr.Boxes3D(centers=[[0, 0, -l4 + 0.03 * k]],
                                                      half_sizes=[[0.25 * k, 0.22 * k, 0.02 * k]],
                                                      colors=[[90, 140, 200]], labels=["pitch layer"]), static=True)
        rec.log("/world/table/box", rr.Boxes3D(centers=[[0, 0, -l4 + 0.08 * k]],
                                                half_sizes=[[0.24 * k, 0.24 * k, 0.02 * k]],
                                                colors=[[220, 160, 60]], labels=["table (roll layer)"]), static=True)

    def batch(self, rec, batch) -> None:
        import rerun as rr

        table = batch.fmu.get("table")
        comp = batch.fmu.get("compensator")
        if table is not None:
            t_ns, cols = table
            tc = time_column(t_ns)
            pitch = cols["pitch_rad"]
            q = np.column_stack([np.zeros_like(pitch), np.sin(pitch / 2), np.zeros_like(pitch), np.cos(pitch / 2)])
            rec.send_columns("/world/pitch_layer", indexes=[tc], columns=rr.Transform3D.columns(quaternion=q))
            for axis in ("pitch", "roll"):
                for key in (f"{axis}_rad", f"{axis}_measured_rad"):
                    rec.send_columns(f"/table/deg/{key.replace('_rad', '_deg')}", indexes=[tc],
                                     columns=rr.Scalars.columns(scalars=np.degrees(cols[key])))
            if comp is not None:
                tcomp, ccols = comp
                both, it, ic = np.intersect1d(t_ns, tcomp, assume_unique=True, return_indices=True)
                tb = time_column(both)
                for axis in ("pitch", "roll"):
                    target = ccols[f"target_{axis}_rad"]
                    rec.send_columns(f"/table/deg/target_{axis}_deg", indexes=[time_column(tcomp)],
                                     columns=rr.Scalars.columns(scalars=np.degrees(target)))
                    if len(both):
                        rec.send_columns(f"/table/error/{axis}_deg", indexes=[tb], columns=rr.Scalars.columns(
                            scalars=np.degrees(cols[f"{axis}_measured_rad"][it] - target[ic])))
        for inst, (layer, side) in CYLINDERS.items():
            ch = batch.fmu.get(inst)
            if ch is None:
                continue
            t_ns, cols = ch
            keep = t_ns % ARROW_GRID_NS == 0
            if batch.last:
                keep[-1] = True
            if not keep.any():
                continue
            base, vec = _cylinder_points(layer, side, cols["length_mm"][keep], self.table)
            rec.send_columns(f"/world/cylinders/{inst}", indexes=[time_column(t_ns[keep])],
                             columns=rr.Arrows3D.columns(origins=base, vectors=vec))

    full_rate_instances = ("table",)
    full_rate_fields = {"table": ("payload_kg",)}     # what ``full_rate`` reads (a live stream watches these)

    def full_rate(self, rec, instance, t_ns, cols) -> None:
        """Every step of the table: the payload box follows ``payload_kg`` to the step."""
        if instance == "table" and "payload_kg" in cols:
            self._payload(rec, t_ns, cols["payload_kg"])

    def _payload(self, rec, t_ns, payload_kg) -> None:
        """The payload box from each change of the payload on: drawn when > 0 kg, cleared at 0 kg."""
        import rerun as rr

        l4, s = self.table.pitch.l_mm / 1e3, self.scale
        prev = np.concatenate([[np.nan if self.payload_kg is None else self.payload_kg], payload_kg[:-1]])
        for k in np.flatnonzero(payload_kg != prev):
            kg = float(payload_kg[k])
            rec.set_time("sim_time", duration=np.timedelta64(int(t_ns[k]), "ns"))
            if kg > 0:
                rec.log("/world/table/payload", rr.Boxes3D(centers=[[0, 0, -l4 + 0.2 * s]],
                                                            half_sizes=[[0.15 * s, 0.15 * s, 0.1 * s]],
                                                            colors=[[160, 160, 160]], labels=[f"payload {kg:g} kg"]))
            else:
                rec.log("/world/table/payload", rr.Clear(recursive=False))
        self.payload_kg = float(payload_kg[-1])


def view_specs() -> list[dict]:
    """The default blueprint's views: kind, name, origin and the entity queries (explicit paths or a subtree
    ``…/**``; Rerun 0.41 has no wildcard inside a path). ``blueprint()`` builds from this list."""
    lengths = [f"/cylinders/{c}/{f}" for c in CYLINDERS for f in ("length_mm", "length_cmd_mm")]
    pressures = [f"/cylinders/{c}/{f}" for c in CYLINDERS for f in ("p_a_Pa", "p_b_Pa")]
    return [
        {"kind": "Spatial3DView", "name": "table", "origin": "/world", "contents": ["/world/**"]},
        {"kind": "TextLogView", "name": "events", "origin": "/events", "contents": ["/events/**"]},
        {"kind": "TextDocumentView", "name": "run metadata", "origin": "/run", "contents": ["/run/**"]},
        {"kind": "TimeSeriesView", "name": "angles [deg]", "origin": "/table/deg", "contents": ["/table/deg/**"]},
        {"kind": "TimeSeriesView", "name": "errors (measured − target) [deg]", "origin": "/table/error",
         "contents": ["/table/error/**"]},
        {"kind": "TimeSeriesView", "name": "cylinder lengths [mm]", "origin": "/cylinders", "contents": lengths},
        {"kind": "TimeSeriesView", "name": "chamber pressures [Pa]", "origin": "/cylinders", "contents": pressures},
    ]


def blueprint(end_ns: int | None = None):
    """The default layout; with ``end_ns`` (the log's last time) the plots open on the whole run [0, end]."""
    import rerun as rr
    import rerun.blueprint as rrb

    axis = None
    if end_ns:
        axis = rrb.archetypes.TimeAxis(view_range=rr.TimeRange(start=rr.TimeRangeBoundary.absolute(nanos=0),
                                                               end=rr.TimeRangeBoundary.absolute(nanos=int(end_ns))))

    def make(v):
        extra = {"axis_x": axis} if v["kind"] == "TimeSeriesView" and axis is not None else {}
        return getattr(rrb, v["kind"])(name=v["name"], origin=v["origin"], contents=v["contents"], **extra)

    views = {v["name"]: make(v) for v in view_specs()}
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(views["table"], rrb.Tabs(views["events"], views["run metadata"]), row_shares=[3, 2]),
            rrb.Vertical(views["angles [deg]"], views["errors (measured − target) [deg]"],
                         views["cylinder lengths [mm]"], views["chamber pressures [Pa]"]),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(state="collapsed", timeline="sim_time", play_state="following"),
        collapse_panels=True,
    )


def query_matches(query: str, entity_path: str) -> bool:
    """Rerun's entity path filter for one query: an exact path, or ``prefix/**`` for a subtree."""
    if query.endswith("/**"):
        root = query[:-3]
        return entity_path == root or entity_path.startswith(root + "/")
    return entity_path == query


def has_display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def replay(log_path: Path, save: Path | None = None, every: int | None = None, rate_hz: float | None = None) -> dict:
    """Write the recording (``save`` or LOG.rrd next to the log), streaming the log; per-step series at
    ``rate_hz`` (default 100 Hz) or every ``every``-th step. Open the viewer when a display exists and no
    ``save`` was asked for."""
    from mcap.reader import make_reader

    log_path = Path(log_path)
    out = Path(save) if save else log_path.with_suffix(".rrd")
    with open(log_path, "rb") as fh:
        reader = make_reader(fh)
        metas = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        run_meta = metas.get("run", {})
        stats = reader.get_summary().statistics
    if every is None and rate_hz is None:
        rate_hz = DEFAULT_RATE_HZ
    from ..inputs.table_file import table_from_parameters

    table = table_from_parameters(metas.get("parameters", {}))   # the log's own table
    counts = write_recording(log_path, out, ENTITY_ROOT, scene=Scene(table),
                             blueprint=blueprint(stats.message_end_time if stats else None),
                             recording_id=run_meta.get("run_id"), every=every or 1, rate_hz=rate_hz)
    opened = False
    if save is None and has_display() and shutil.which("rerun"):
        subprocess.Popen(["rerun", str(out)])
        opened = True
    return {"rrd": str(out), "viewer": opened, "messages": counts["messages"], "rows_sent": counts["rows_sent"],
            "every": every, "rate_hz": rate_hz}


def viewer_unavailable() -> str | None:
    """Why the Rerun viewer cannot render headless here (None when it can): it needs the ``rerun`` binary,
    ``xvfb-run`` (Debian ``xvfb``) and a Vulkan driver (``mesa-vulkan-drivers``, ``libvulkan1``)."""
    if not shutil.which("rerun"):
        return "no rerun binary on PATH"
    if not shutil.which("xvfb-run"):
        return "no xvfb-run (apt-get install xvfb)"
    icd = [p for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d") for p in Path(d).glob("*.json")] \
        if any(Path(d).is_dir() for d in ("/usr/share/vulkan/icd.d", "/etc/vulkan/icd.d")) else []
    if not icd:
        return "no Vulkan driver (apt-get install mesa-vulkan-drivers libvulkan1)"
    return None


def screenshot(rrd: Path, png: Path, size: str = "1600x1000", timeout_s: float = 300.0) -> Path:
    """Render ``rrd`` in the real viewer headless (Xvfb, software Vulkan) and save a screenshot to ``png``.
    The virtual screen is twice the window so the pointer (at the screen's centre) stays off the window."""
    w, h = (int(v) for v in size.lower().split("x"))
    png = Path(png)
    png.unlink(missing_ok=True)
    env = {**os.environ, "WGPU_BACKEND": "vulkan"}
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)
    cmd = ["xvfb-run", "-a", "-s", f"-screen 0 {2 * w + 64}x{2 * h + 64}x24", "rerun", "--window-size", size,
           "--screenshot-to", str(png), str(rrd)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, env=env, encoding="utf-8",
                          errors="replace")
    if proc.returncode != 0 or not png.is_file():
        raise RuntimeError(f"rerun --screenshot-to failed (exit {proc.returncode}): {proc.stderr[-2000:]}")
    return png
