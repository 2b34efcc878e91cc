"""The identified model of a real table, read from ``twin identify --out DIR``'s ``identification.json``.

Used by ``twin commands`` (set points for the table's controller) and ``twin shadow`` (the twin beside the
table). The file holds the paper's plain fit at the top level and, when asked for, the mean-radius
(``mean_radius``) and load (``load``) fits; ``TableModel.from_identification`` takes the richest one present:
load > mean_radius > plain.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from ...core.control import Controller
from ...core.geometry import G_M_PER_S2, PAPER_TABLE, PITCH, ROLL, PlantParams, TableSpec
from ...errors import InputError


#: Support stiffness used when the identified compliance is not positive [N/mm].
RIGID_N_PER_MM = 1e12


class IdentifiedError(InputError, ValueError):
    """identification.json cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class TableModel:
    """Side differences Δr4, Δr5 [mm] with their standard errors and 95 % CIs [mm]; for the mean-radius and load
    models the layers' mean contour errors δ̄4, δ̄5 [mm] and the support compliance c [mm/kg]; groove spacings.

    ``model`` is the identification model the numbers come from ("plain", "radius", "load", or "given" for
    values typed on the command line); ``table`` the table it describes (its geometry, end stops, working range).
    """

    delta_r4_mm: float = 0.0
    delta_r5_mm: float = 0.0
    model: str = "given"
    mean_delta4_mm: float | None = None
    mean_delta5_mm: float | None = None
    compliance_mm_per_kg: float | None = None
    std_err_mm: tuple = (0.0, 0.0)
    ci95_mm: tuple = ((0.0, 0.0), (0.0, 0.0))
    L4_mm: float = PITCH.L_mm
    L5_mm: float = ROLL.L_mm
    source: str = ""
    extra: dict = field(default_factory=dict)
    table: TableSpec = PAPER_TABLE

    @classmethod
    def given(cls, table: TableSpec = PAPER_TABLE, **values) -> "TableModel":
        """Values typed on the command line, for ``table`` (groove spacings from it)."""
        return cls(**values, L4_mm=table.pitch.L_mm, L5_mm=table.roll.L_mm, table=table)

    @classmethod
    def from_identification(cls, path: Path, table: TableSpec = PAPER_TABLE) -> "TableModel":
        """The fit in ``path``; IdentifiedError when it was made for another table than ``table`` (a file without a
        "table" entry was made for the paper's table)."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise IdentifiedError(f"{path}: no such file") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise IdentifiedError(f"{path}: not a JSON file written by twin identify --out: {exc}") from None
        if not isinstance(doc, dict):
            raise IdentifiedError(f"{path}: expected a JSON object (identification.json of twin identify --out)")
        section, model = doc, "plain"
        if isinstance(doc.get("load"), dict):
            section, model = doc["load"], "load"
        elif isinstance(doc.get("mean_radius"), dict):
            section, model = doc["mean_radius"], "radius"
        try:
            names = list(section.get("parameters") or ["delta_r4_mm", "delta_r5_mm"])
            beta = [float(v) for v in section["beta"]] if "beta" in section else \
                [float(section["delta_r4_mm"]), float(section["delta_r5_mm"])]
            se = [float(v) for v in section.get("std_err_mm", [0.0] * len(beta))]
            ci = [tuple(float(x) for x in c) for c in section.get("ci95_mm", [(b, b) for b in beta])]
            L = doc.get("L_mm", {})
            L4, L5 = float(L.get("L4", table.pitch.L_mm)), float(L.get("L5", table.roll.L_mm))
        except (KeyError, TypeError, ValueError) as exc:
            raise IdentifiedError(f"{path}: key {exc}: missing or not a number (expected identification.json of "
                                  f"twin identify --out)") from None
        from ..inputs.table_file import same_table_or_error

        try:
            made_for = TableSpec.from_dict(doc["table"]) if isinstance(doc.get("table"), dict) else PAPER_TABLE
            same_table_or_error(table, made_for, "this fit")
        except ValueError as exc:
            raise IdentifiedError(f"{path}: table: {exc}") from None
        values = dict(zip(names, beta))
        for key in ("delta_r4_mm", "delta_r5_mm"):
            if key not in values:
                raise IdentifiedError(f"{path}: {key}: missing from the {model} fit")
        for key, v in [*values.items(), ("L4", L4), ("L5", L5), *(("std_err_mm", s) for s in se)]:
            if not math.isfinite(v):
                raise IdentifiedError(f"{path}: {key}: {v!r} is not a finite number")
        if L4 <= 0 or L5 <= 0:
            raise IdentifiedError(f"{path}: L_mm: groove spacings must be positive, got {L4}, {L5}")
        extra = {}
        ext = doc.get("extended")
        if isinstance(ext, dict) and isinstance(ext.get("beta"), list) and len(ext["beta"]) == 4:
            try:
                extra = {"extended_beta": [float(v) for v in ext["beta"]]}
            except (TypeError, ValueError):
                raise IdentifiedError(f"{path}: extended.beta: not numbers") from None
        return cls(values["delta_r4_mm"], values["delta_r5_mm"], model, values.get("mean_delta4_mm"),
                   values.get("mean_delta5_mm"), values.get("compliance_mm_per_kg"), tuple(se[:2]),
                   tuple(ci[:2]), L4, L5, str(path), extra, table)

    # -- what the model says about the table -------------------------------------------------------------
    def mean_deltas_mm(self) -> tuple[float, float]:
        """δ̄4, δ̄5: identified, or Δr/2 as M7 implies (side 1 the datum, δ1 = 0)."""
        d4 = self.mean_delta4_mm if self.mean_delta4_mm is not None else 0.5 * self.delta_r4_mm
        d5 = self.mean_delta5_mm if self.mean_delta5_mm is not None else 0.5 * self.delta_r5_mm
        return d4, d5

    def plant_params(self, base: PlantParams | None = None, noise_free: bool = True) -> PlantParams:
        """The table as the twin's plant: δ1 = δ̄ − Δr/2, δ2 = δ̄ + Δr/2 per layer; the support stiffness from the
        compliance, k_c = g / (2 n c) (rigid for c ≤ 0; ``base``'s when none was identified); a noise-free, unbiased, unquantised inclinometer
        (what the model predicts the reading to be) unless ``noise_free`` is False."""
        base = base or self.table.plant_params()
        d4, d5 = self.mean_deltas_mm()
        kw = dict(base.__dict__)
        kw.update(delta_pitch_side1_mm=d4 - 0.5 * self.delta_r4_mm, delta_pitch_side2_mm=d4 + 0.5 * self.delta_r4_mm,
                  delta_roll_side1_mm=d5 - 0.5 * self.delta_r5_mm, delta_roll_side2_mm=d5 + 0.5 * self.delta_r5_mm,
                  L4_mm=self.L4_mm, L5_mm=self.L5_mm)
        if self.compliance_mm_per_kg is not None:   # c ≤ 0 (a noisy fit of a stiff table): rigid supports
            c = self.compliance_mm_per_kg
            kw["contact_stiffness_N_per_mm"] = G_M_PER_S2 / (2.0 * base.pulleys_per_side * c) if c > 0 else RIGID_N_PER_MM
        if noise_free:
            kw.update(incl_bias_pitch_deg=0.0, incl_bias_roll_deg=0.0, incl_noise_deg=0.0, incl_quantum_deg=0.0)
        return PlantParams(**kw)

    def controller(self, mode: str) -> Controller:
        """The Compensator's parameters for ``mode`` from this model (unidentified ones at 0)."""
        d4, d5 = self.mean_deltas_mm()
        if mode == "extended" and "extended_beta" in self.extra:   # the extended fit's own Δr and offsets
            return Controller(mode, *self.extra["extended_beta"])
        return Controller(mode, self.delta_r4_mm, self.delta_r5_mm, mean_delta4_mm=d4, mean_delta5_mm=d5,
                          compliance_mm_per_kg=float(self.compliance_mm_per_kg or 0.0))

    def as_dict(self) -> dict:
        return {"model": self.model, "delta_r4_mm": self.delta_r4_mm, "delta_r5_mm": self.delta_r5_mm,
                "mean_delta4_mm": self.mean_deltas_mm()[0], "mean_delta5_mm": self.mean_deltas_mm()[1],
                "compliance_mm_per_kg": self.compliance_mm_per_kg, "std_err_mm": list(self.std_err_mm),
                "ci95_mm": [list(c) for c in self.ci95_mm], "L4_mm": self.L4_mm, "L5_mm": self.L5_mm,
                "source": self.source, "table": self.table.name}
