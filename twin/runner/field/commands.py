"""`twin commands`: the four cylinder set points a real table's controller loads, per target pose.

For each target (pitch, roll) [deg]: the Compensator's command for the chosen mode (the same core functions the
Compensator FMU calls, ``Controller.commands_mm``; both cylinders of a layer get the layer's command), the pose
the identified model predicts for those lengths (``twin.core.plant.pose_rad`` on the table the model
describes), and the range checks: a target beyond the table's working range or a command beyond its cylinders'
end stops is refused with the reason and gets no set points. The table is the model's (``TableModel.table``).
"""
from __future__ import annotations

import math

import numpy as np

from ...core.kinematics import check_stroke_range
from ...core.plant import pose_rad
from .identified import TableModel

SETPOINT_COLUMNS = ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm")
COLUMNS = ("target", "target_pitch_deg", "target_roll_deg", *SETPOINT_COLUMNS, "predicted_pitch_deg",
           "predicted_roll_deg", "status", "reason")


def command_rows(targets_deg, model: TableModel, mode: str, payload_kg: float = 0.0) -> list[dict]:
    """One dict per target with the columns of ``COLUMNS`` (set points and prediction None when refused)."""
    plant = model.plant_params()
    controller = model.controller(mode)
    table = model.table
    rows = []
    for i, (p_deg, r_deg) in enumerate(np.asarray(targets_deg, dtype=float).reshape(-1, 2), start=1):
        row = {"target": i, "target_pitch_deg": float(p_deg), "target_roll_deg": float(r_deg)}
        reason = None
        for axis, v in (("pitch", p_deg), ("roll", r_deg)):
            if not abs(math.radians(v)) <= table.angle_limit_rad + 1e-12:
                reason = f"{axis} target {v:+.4f} deg is beyond ±{table.angle_limit_deg:g} deg"
                break
        s4 = s5 = None
        if reason is None:
            s4, s5 = controller.commands_mm(math.radians(p_deg), math.radians(r_deg), plant, payload_kg, table)
            for s, layer in ((s4, "pitch"), (s5, "roll")):
                try:
                    check_stroke_range(float(s), table.layers[layer], f"{mode} command")
                except ValueError as exc:
                    reason = str(exc)
                    break
        if reason is None:
            pitch, roll = pose_rad(float(s4), float(s4), float(s5), float(s5), plant, float(payload_kg),
                                   table.pitch, table.roll)
            row.update(dict(zip(SETPOINT_COLUMNS, (float(s4), float(s4), float(s5), float(s5)))))
            row.update(predicted_pitch_deg=math.degrees(pitch), predicted_roll_deg=math.degrees(roll),
                       status="ok", reason="")
        else:
            row.update({c: None for c in SETPOINT_COLUMNS})
            row.update(predicted_pitch_deg=None, predicted_roll_deg=None, status="refused", reason=reason)
        rows.append(row)
    return rows


def csv_cells(row: dict) -> list:
    """A row for the CSV: floats with 12 decimals (1e-12 mm), refused cells empty."""
    out = []
    for c in COLUMNS:
        v = row[c]
        out.append("" if v is None else (f"{v:.12f}" if isinstance(v, float) else v))
    return out


def load_targets_csv(path) -> np.ndarray:
    """Targets (pitch_deg, roll_deg) from a CSV with those columns; DataError names file, line and column."""
    from ..inputs.csvtable import read_csv_columns
    from ..inputs.scenario import LIMITS

    cols, _lines = read_csv_columns(path, ("pitch_deg", "roll_deg"), max_bytes=LIMITS["commands: targets file"].hi,
                                    max_rows=LIMITS["commands: targets rows"].hi, what="a targets file")
    return np.column_stack([cols["pitch_deg"], cols["roll_deg"]])
