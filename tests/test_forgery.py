"""Forgeries of a real campaign log, each rewritten as a complete, valid MCAP file with the plain mcap writer and
every hash updated (artifacts, run_end.report_sha256, the manifest), so that the CRC and hash checks pass: each is
refused by twin verify or twin audit with the reason named. The genuine log passes; the re-execution of the
attached FMUs reproduces a campaign and a trajectory with faults bit for bit and finds one changed value."""
import json
import math

import numpy as np
import pytest

from twin.log.reader import read_log
from twin.log.verify import verify
from twin.runner.logtools.audit import audit, human_text
from twin.runner.logtools.resimulate import resimulate
from twin.runner.experiments.run import execute
from twin.runner.inputs.scenario import parse_scenario

from conftest import run_twin
from forge import copy_log, message_class, raw_messages, report_change, rewrite


def _failed(path) -> dict:
    return {c.name: c.detail for c in verify(path) if not c.ok}


@pytest.fixture(scope="module")
def genuine(signed_campaign):
    """The genuine log's audit (with the re-execution) and its step count."""
    log, _, _ = signed_campaign
    return log, audit(log)


def test_the_genuine_log_passes_verify_and_the_full_audit(genuine, signed_campaign):
    log, out = genuine
    assert _failed(log) == {}
    assert out["ok"] and out["verdict"] == "OK", out
    report = json.loads(next(a for a in _attachments(log) if a[0] == "report.json")[1])
    # every key of the report is accounted for, and every one of a finished campaign is certified
    assert set(out["claims"]) == set(report)
    assert all(c["status"] == "pass" for c in out["claims"].values()), out["claims"]
    assert set(report["audit_scope"]["certified_by_twin_audit"]) == set(report)
    # the re-execution: every step, every value, bit for bit
    r = out["resimulation"]
    steps = int(read_log(log).metadata["run_end"]["steps"])
    assert r["ok"] and r["first_difference"] is None and r["steps"] == steps and r["sessions"] == 8
    assert r["values"] > 100 * steps and all(r["fmus"].values())
    assert "table.payload_kg" in r["external_inputs"] and "compensator.target_pitch_rad" in r["external_inputs"]


def _attachments(path):
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return [(a.name, a.data) for a in make_reader(fh).iter_attachments()]


def test_flipped_truth_within_ci95_is_refused(signed_campaign, tmp_path):
    log, _, _ = signed_campaign

    def flip(r):
        r["truth_within_ci95"] = [not x for x in r["truth_within_ci95"]]
        r["identified_paper_model"]["truth_within_ci95"] = [not x for x in r["identified_paper_model"]
                                                            ["truth_within_ci95"]]

    forged = rewrite(log, tmp_path / "ci.mcap", attachment=report_change(flip))
    assert _failed(forged) == {}
    out = audit(forged, resimulate=False)
    assert not out["ok"]
    assert out["claims"]["truth_within_ci95"]["status"] == "fail"
    assert out["claims"]["identified_paper_model"]["status"] == "fail"
    assert "identified_paper_model.truth_within_ci95" in out["tables"]["identified_paper_model"]["where"]
    assert out["claims"]["validation"]["status"] == "pass"     # the untouched tables still pass


def test_claims_the_audit_used_to_skip_are_refused(signed_campaign, tmp_path):
    """truth, scenario, analysis and figures forged (and a claim the audit does not know added): each fails."""
    log, _, _ = signed_campaign

    def forge(r):
        r["truth"]["delta_r4_mm"] = -0.24
        r["scenario"]["description"] = "certified by an independent lab"
        r["analysis"]["pitch"]["tolerance_mm"] *= 2
        r["figures"] = r["figures"][:-1]
        r["certified"] = True

    forged = rewrite(log, tmp_path / "claims.mcap", attachment=report_change(forge))
    assert _failed(forged) == {}
    out = audit(forged, resimulate=False)
    assert not out["ok"]
    for key in ("truth", "scenario", "analysis", "figures", "certified"):
        assert out["claims"][key]["status"] == "fail", key
    assert "truth.delta_r4_mm" in out["claims"]["truth"]["where"]
    assert "analysis.pitch.tolerance_mm" in out["claims"]["analysis"]["where"]
    assert "does not know" in out["claims"]["certified"]["why"]
    text = human_text(out)
    assert "FAIL certified" in text and "FAIL truth " in text and "verdict: MISMATCH" in text


def _retruth(path, name: str, value: float):
    """A forger's rewrite of a plant parameter everywhere it is written: /params, the parameters metadata, the
    attached scenario.toml and the report (truth and the flags derived from it)."""
    from twin.core.geometry import PlantParams
    from twin.runner.experiments.run import plant_truth

    params_cls = message_class(path, "/params")
    table = next(m for m in read_log(path).topic("/params")[0].messages if m.instance == "table")
    old = dict(zip(table.names, table.values))[name]

    def message(topic, seq, t, data):
        if topic == "/params":
            m = params_cls.FromString(data)
            if m.instance == "table":
                m.values[list(m.names).index(name)] = value
                data = m.SerializeToString()
        return seq, t, data

    def metadata(rec, meta):
        return {**meta, f"plant.{name}": json.dumps(value)} if rec == "parameters" else meta

    def attachment(att, data):
        if att == "scenario.toml":
            text = data.decode()
            assert f"{name} = {old!r}" in text
            return text.replace(f"{name} = {old!r}", f"{name} = {value!r}").encode()
        if att == "report.json":
            r = json.loads(data)
            r["scenario"]["plant"][name] = value
            truth = r["truth"] = plant_truth(PlantParams(**r["scenario"]["plant"]))
            for part, ci in ((r, r["identified"]["ci95_mm"]),
                             (r["identified_paper_model"], r["identified_paper_model"]["ci95_mm"])):
                part["truth_within_ci95"] = [bool(lo <= t <= hi) for (lo, hi), t in
                                             zip(ci, (truth["delta_r4_mm"], truth["delta_r5_mm"]))]
            return json.dumps(r, indent=2).encode()
        return data

    return message, metadata, attachment


def test_parameters_forged_with_the_report_are_refused_by_the_re_execution(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    message, metadata, attachment = _retruth(log, "delta_roll_side2_mm", -0.60)
    forged = rewrite(log, tmp_path / "params.mcap", message=message, metadata=metadata, attachment=attachment)
    assert _failed(forged) == {}
    out = audit(forged)
    assert not out["ok"] and out["verdict"] == "MISMATCH"
    # every claim agrees with the forged parameters: only the FMUs say otherwise
    assert out["claims"]["truth"]["status"] == "pass" and out["claims"]["scenario"]["status"] == "pass"
    assert out["claims"]["truth_within_ci95"]["status"] == "pass"
    d = out["resimulation"]["first_difference"]
    assert d is not None and d["session"] == 0 and d["channel"].startswith("/fmu/")
    assert d["logged"] != d["resimulated"]
    text = human_text(out)
    assert "FAIL resimulation" in text and f"step {d['step']}" in text


def test_a_removed_step_with_sequences_renumbered_is_refused_by_verify(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    data = read_log(log)
    step_ns = 1_000_000
    moves = [m for m in data.topic("/moves")[0].messages if m.kind == "move" and m.experiment == "uniform_design"]
    k = (moves[2].move_start_ns + moves[2].window_end_ns) // 2 // step_ns     # mid-move

    def drop(topic, seq, t, data):
        if topic.startswith(("/fmu/", "/tf")) and seq == k:
            return None
        return (seq - 1 if seq > k else seq), t, data

    def end(name, meta):
        return {**meta, "steps": str(int(meta["steps"]) - 1)} if name == "run_end" else meta

    forged = rewrite(log, tmp_path / "step.mcap", message=drop, metadata=end)
    failed = _failed(forged)
    assert set(failed) == {"steps"}, failed                 # counts and sequence alone did not see it
    assert f"sequence {k}" in failed["steps"] and "log_time" in failed["steps"]
    proc = run_twin("verify", forged, check_code=1)
    assert "FAIL steps" in proc.stdout
    # the same with the later log times moved back one step too: verify cannot see it, the FMUs can
    def drop_and_retime(topic, seq, t, data):
        if topic.startswith(("/fmu/", "/tf")) and seq == k:
            return None
        return (seq - 1, t - step_ns, data) if seq > k else (seq, t, data)

    forged = rewrite(log, tmp_path / "retimed.mcap", message=drop_and_retime, metadata=end)
    assert _failed(forged) == {}
    d = resimulate(forged)["first_difference"]
    assert d is not None and d["step"] == k


def _delete_one(log, tmp_path, name, record):
    """/fmu/table's message of a mid-run step deleted and declared lost in a hand-made ``recovered`` record."""
    step = 1000       # inside session 0 (the identification)

    def drop(topic, seq, t, data):
        return None if topic == "/fmu/table" and seq == step else (seq, t, data)

    return rewrite(log, tmp_path / name, message=drop, extra_metadata=[("recovered", record(step))]), step


def test_a_hand_made_loss_declaration_is_not_trusted(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    forged, _ = _delete_one(log, tmp_path, "declared.mcap", lambda step: {
        "source": "campaign.mcap", "lost_messages": "1", "lost_by_topic": json.dumps({"/fmu/table": 1})})
    failed = _failed(forged)
    assert "recovery source" in failed and "SHA-256" in failed["recovery source"]
    assert "counts" in failed                    # the losses it declares are not subtracted


def test_a_loss_declared_elsewhere_than_the_gap_is_refused(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    forged, step = _delete_one(log, tmp_path, "elsewhere.mcap", lambda step: {
        "source": "campaign.mcap", "source_sha256": "ab" * 32, "lost_messages": "1",
        "lost_by_topic": json.dumps({"/fmu/table": 1}),
        "lost_time_ranges_ns": json.dumps({"/fmu/table": [[(step + 50) * 10**6, (step + 60) * 10**6]]})})
    failed = _failed(forged)
    assert "steps" in failed and "outside the time ranges" in failed["steps"], failed


def test_a_recovered_log_is_labelled_not_certified(signed_campaign, tmp_path):
    """A loss declared with everything right (the source's SHA-256, the exact range): verify labels the log
    recovered; the audit says which results depend on the lost step and does not say OK."""
    log, _, _ = signed_campaign
    import hashlib

    digest = hashlib.sha256(log.read_bytes()).hexdigest()
    forged, step = _delete_one(log, tmp_path, "labelled.mcap", lambda step: {
        "source": log.name, "source_sha256": digest, "lost_messages": "1",
        "lost_by_topic": json.dumps({"/fmu/table": 1}), "damaged_regions": "[]", "truncated": "false",
        "lost_time_ranges_ns": json.dumps({"/fmu/table": [[step * 10**6, step * 10**6]]})})
    checks = {c.name: c for c in verify(forged)}
    assert all(c.ok for c in checks.values()), checks
    assert "1 messages lost" in checks["recovered"].detail
    out = audit(forged)
    assert not out["ok"] and out["verdict"] == "NOT CERTIFIED"
    assert out["recovered"]["lost_steps"] == 1 and [tuple(r) for r in out["recovered"]["lost_step_ranges"]] == \
        [(step, step)]
    for key in ("identified", "validation", "truth_within_ci95", "reductions"):
        assert out["claims"][key]["status"] == "lost" and f"steps {step}–{step}" in out["claims"][key]["why"]
    assert out["claims"]["design"]["status"] == "pass"        # what does not depend on the signals still checks
    r = out["resimulation"]     # re-executed up to the lost step, bit for bit, and not ok
    assert r["ok"] is False and r["lost_from_step"] == step and r["first_difference"] is None and r["steps"] == step
    text = human_text(out)
    assert "LOST identified" in text and "verdict: NOT CERTIFIED" in text and "verdict: OK" not in text
    assert f"steps 0 … {step - 1} reproduced bit for bit" in text


def test_one_changed_output_value_is_found_at_its_step(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    cls = message_class(log, "/fmu/cyl_roll_1")
    step = 7777
    seen = {}

    def nudge(topic, seq, t, data):
        if topic == "/fmu/cyl_roll_1" and seq == step:
            m = cls.FromString(data)
            seen["before"] = m.pressure_a_Pa if hasattr(m, "pressure_a_Pa") else None
            field = next(f.name for f in m.DESCRIPTOR.fields if "velocity" in f.name)
            setattr(m, field, math.nextafter(getattr(m, field), math.inf))    # one ulp
            seen["field"], seen["value"] = field, getattr(m, field)
            data = m.SerializeToString()
        return seq, t, data

    forged = rewrite(log, tmp_path / "ulp.mcap", message=nudge)
    r = resimulate(forged)
    d = r["first_difference"]
    assert not r["ok"] and d["channel"] == "/fmu/cyl_roll_1" and d["field"] == seen["field"]
    assert d["step"] == step and d["logged"] == seen["value"] and d["resimulated"] != d["logged"]
    assert math.nextafter(d["resimulated"], math.inf) == d["logged"]


TRAJECTORY = """name = "traj_faults"
kind = "trajectory"
[experiment]
points = [[0.0, 2.0, 0.0], [0.4, -2.0, 1.0], [0.8, 0.0, 0.5]]
[[faults]]
time_s = 0.2
instance = "cyl_roll_2"
kind = "leakage"
value = 2e-11
[[faults]]
time_s = 0.5
instance = "cyl_pitch_1"
kind = "sensor_drift"
value = 40.0
"""


def test_a_trajectory_with_faults_is_re_executed_bit_for_bit(tmp_path):
    res = execute(parse_scenario(TRAJECTORY, "traj.toml"), tmp_path, progress=False)
    assert res.status == "fault", (res.status, res.error)            # the drift makes the pair diverge
    log = res.run_dir / f"{res.run_id}.mcap"
    r = resimulate(log)
    steps = int(read_log(log).metadata["run_end"]["steps"])
    assert r["ok"], r["first_difference"]
    assert r["steps"] == steps and r["first_difference"] is None
    data = read_log(log)
    leak = data.fmu("cyl_roll_2").columns["fault_leakage_m3_per_s_Pa"]
    drift = data.fmu("cyl_pitch_1").columns["fault_sensor_drift_mm_s"]
    tp = data.fmu("compensator").columns["target_pitch_rad"]
    assert leak[0] == 0 and leak[-1] == 2e-11 and drift[-1] == 40.0
    assert len(np.unique(tp)) >= 3          # the targets changed, the last time when the pair fault froze them
    out = audit(log)
    assert out["verdict"] == "NOT CERTIFIED" and out["resimulation"]["ok"]
    assert out["claims"]["points"]["status"] == "not audited"


def test_docs_list_every_claim_rule():
    from conftest import ROOT
    from twin.runner.outputs.claims import NOT_AUDITED, RECOMPUTED

    text = (ROOT / "docs" / "audit.md").read_text()
    for key in [*RECOMPUTED, *NOT_AUDITED]:
        assert f"`{key}`" in text, key


def test_forged_moves_and_tf_records_are_refused(signed_campaign, tmp_path):
    """/moves and /tf are not used by the audit but checked against what the raw signals give."""
    log, _, _ = signed_campaign
    move_cls, tf_cls = message_class(log, "/moves"), message_class(log, "/tf")
    done = {"move": 0, "tf": 0}

    def forge(topic, seq, t, data):
        if topic == "/moves" and not done["move"]:
            m = move_cls.FromString(data)
            if m.kind == "move" and m.experiment == "uniform_design":
                m.pitch_measured_rad += 1e-6
                data, done["move"] = m.SerializeToString(), seq
        elif topic == "/tf" and seq == 4321:
            m = tf_cls.FromString(data)
            m.rotation.w -= 1e-9
            data, done["tf"] = m.SerializeToString(), seq
        return seq, t, data

    forged = rewrite(log, tmp_path / "moves.mcap", message=forge)
    assert done["move"] and done["tf"] and _failed(forged) == {}
    out = audit(forged, resimulate=False)
    assert not out["ok"]
    assert not out["checks"]["moves_channel"]["ok"] and out["checks"]["moves_channel"]["max_abs_diff"] >= 1e-6
    assert not out["checks"]["tf_channel"]["ok"]
    assert out["tables"]["validation"]["ok"]          # the report still agrees with the raw signals


def test_attached_fmus_that_are_not_the_projects_are_refused(signed_campaign, tmp_path):
    """The SSP re-packed with one more entry: it runs the same FMUs (the re-execution would reproduce every
    signal), but it is not what this twin builds from its sources."""
    import io
    import zipfile

    log, _, _ = signed_campaign

    def repack(name, data):
        if name != "HLTST.ssp":
            return data
        out = io.BytesIO()
        with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
            for item in src.infolist():
                dst.writestr(item, src.read(item))
            dst.writestr("resources/approved.txt", "approved")
        return out.getvalue()

    forged = rewrite(log, tmp_path / "ssp.mcap", attachment=repack)
    assert _failed(forged) == {}
    out = audit(forged, resimulate=False)
    assert not out["ok"] and out["provenance"]["ok"] is False and out["provenance"]["differ"] == ["HLTST.ssp"]
    assert all(c["status"] == "pass" for c in out["claims"].values())
    assert "FAIL fmu_provenance" in human_text(out)


def test_a_huge_declared_step_count_is_bounded_work(signed_campaign, tmp_path):
    """run_end.steps = 10^12 with every missing step 'declared lost' over an open range: verify and audit
    answer quickly (no allocation by the step count) and never certify it."""
    import hashlib
    import time

    log, _, _ = signed_campaign
    data = read_log(log)
    steps = int(data.metadata["run_end"]["steps"])
    huge = 10**12
    per_step = {ch.topic for ch in data.channels.values() if ch.topic.startswith(("/fmu/", "/tf"))}
    record = {"source": log.name, "source_sha256": hashlib.sha256(log.read_bytes()).hexdigest(),
              "lost_messages": str(len(per_step) * (huge - steps)),
              "lost_by_topic": json.dumps({t: huge - steps for t in per_step}),
              "lost_time_ranges_ns": json.dumps({t: [[steps * 10**6, None]] for t in per_step})}

    def end(name, meta):
        return {**meta, "steps": str(huge)} if name == "run_end" else meta

    forged = rewrite(log, tmp_path / "huge.mcap", metadata=end, extra_metadata=[("recovered", record)])
    t0 = time.monotonic()
    verify(forged)
    out = audit(forged, resimulate=True)
    assert time.monotonic() - t0 < 120
    assert not out["ok"] and out["verdict"] != "OK"
