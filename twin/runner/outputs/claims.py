"""What ``twin audit`` certifies in a report: every top-level key of ``report.json``, per run kind, is either
recomputed by the audit (and compared) or listed here as not audited, with the reason.

``RECOMPUTED`` says how the audit gets each key's value without reading the report; ``NOT_AUDITED`` says why a
key is not certified. A report key in neither table is an unknown claim, and the audit fails it. Every report
carries ``audit_scope`` (``audit_scope(kind, keys)``): which of its parts an audit can certify and which not; the
audit recomputes that entry too. Knows the report's keys, nothing of how they are computed.
"""
from __future__ import annotations

#: key -> how the audit recomputes it (the same for every kind that has the key)
RECOMPUTED = {
    "kind": "the run metadata's kind",
    "scenario": "the attached scenario.toml parsed again with the logged overrides; equal to the parameters "
                "metadata, its plant equal to the table's /params and its step to the run's step",
    "truth": "the table FMU's parameters in /params (the re-execution ties them to every logged signal)",
    "truth_within_ci95": "the recomputed 95 % intervals of Δr4, Δr5 against the /params truth",
    "identified": "the radius fit redone from the raw /fmu/* signals (moves by the logged rules), with its "
                  "compensated-model text",
    "identified_paper_model": "the paper's plain fit redone from the raw signals (a campaign's: with its "
                              "truth_within_ci95 against the /params truth)",
    "identified_extended": "the extended fit redone from the raw signals",
    "identified_load_model": "the load fit redone from the raw signals of both identification sessions",
    "validation": "the validation metrics of the design moves rebuilt from the raw signals",
    "validation_true_pose": "the same metrics on the true pose",
    "reductions": "from the recomputed validation metrics",
    "load_sensitivity": "from the recomputed validation metrics",
    "design": "U_runs(runs²) rebuilt from the scenario",
    "percent_error_note": "the code's fixed text",
    "analysis": "the numerical analysis of the nominal geometry redone with the settings it states and the "
                "scenario's seed (it does not depend on the run's signals)",
    "figures": "the names of the figures the run writes (the PNG files are not in the log: their pixels are "
               "not audited)",
    "points": "the trajectory rows rebuilt from the raw signals",
    "audit_scope": "this table, for the report's kind and keys",
}

_ENDED = "the run's own account of how it ended; an unfinished run is labelled, not certified"
#: key -> why the audit does not certify it
NOT_AUDITED = {
    "partial": _ENDED,
    "partial_reason": _ENDED,
    "status": _ENDED,
    "error": _ENDED,
    "sim_time_s": _ENDED,
    "rows_done": _ENDED,
    "files_written_partial": "names of files beside the log, not in it",
}

#: keys of a partial report whose values are rows of an unfinished run: the audit rebuilds finished runs only
PARTIAL_ROWS = "rows of an unfinished run (a partial report): the audit rebuilds the results of a finished run only"


def claim_rule(key: str, partial: bool = False) -> tuple[str, str] | None:
    """("recomputed", how) or ("not audited", why) for a report key, or None for a key the audit does not know."""
    if partial and key not in ("kind", "audit_scope") and key not in NOT_AUDITED:
        return "not audited", PARTIAL_ROWS
    if key in RECOMPUTED:
        return "recomputed", RECOMPUTED[key]
    if key in NOT_AUDITED:
        return "not audited", NOT_AUDITED[key]
    return None


def audit_scope(keys, partial: bool = False) -> dict:
    """The report's own statement of what ``twin audit`` certifies in it (``keys``: the report's other keys)."""
    keys = [k for k in keys if k != "audit_scope"]
    certified = [k for k in keys if (claim_rule(k, partial) or ("",))[0] == "recomputed"]
    return {"certified_by_twin_audit": certified + ["audit_scope"],
            "not_certified": {k: claim_rule(k, partial)[1] for k in keys
                              if (claim_rule(k, partial) or ("",))[0] == "not audited"},
            "how": "twin audit LOG.mcap recomputes each certified key from the log (and re-executes its FMUs); "
                   "see docs/audit.md"}
