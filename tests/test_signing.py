"""Signed logs: twin keygen, --sign-key, twin verify --key on a real signed campaign (the session's), refused
unsigned, with another key, after any one-byte change and after a rewrite with every hash updated."""
import json
import os
import stat

import pytest

from twin.log.signing import SigningError, check_signature, keygen, load_private_key, signature_path, sign_log

from conftest import run_twin
from forge import copy_log, report_change, rewrite


def test_keygen_writes_a_private_key_only_its_owner_reads(tmp_path):
    proc = run_twin("keygen", tmp_path / "keys", check_code=0)
    private, public = tmp_path / "keys" / "twin-signing.key", tmp_path / "keys" / "twin-signing.pub"
    assert str(private) in proc.stdout and str(public) in proc.stdout
    assert stat.S_IMODE(private.stat().st_mode) == 0o600
    assert b"BEGIN PRIVATE KEY" in private.read_bytes() and b"BEGIN PUBLIC KEY" in public.read_bytes()
    before = private.read_bytes()
    proc = run_twin("keygen", tmp_path / "keys", check_code=2)            # never overwritten
    assert "exists" in proc.stderr and private.read_bytes() == before
    assert not [p for p in (tmp_path / "keys").iterdir() if p.name.startswith(".")]   # no temporaries left
    run_twin("keygen", tmp_path / "no" / "such" / "keys", check_code=2)


def test_a_readable_private_key_is_refused_before_the_run(tmp_path):
    private, _ = keygen(tmp_path / "k")
    for mode in (0o640, 0o604, 0o644, 0o620):
        os.chmod(private, mode)
        with pytest.raises(SigningError, match=f"mode {mode:04o} .*chmod 600"):
            load_private_key(private)
    proc = run_twin("run", "scenarios/trajectory_demo.toml", "--out", tmp_path / "out", "--sign-key", private,
                    check_code=2)
    assert "mode 0620" in proc.stderr and "Traceback" not in proc.stderr
    assert not (tmp_path / "out").exists()                                  # refused before any work
    os.chmod(private, 0o600)
    (tmp_path / "junk.key").write_text("not a key")
    os.chmod(tmp_path / "junk.key", 0o600)
    assert "not an unencrypted PEM" in run_twin("run", "scenarios/trajectory_demo.toml", "--out", tmp_path / "out",
                                                "--sign-key", tmp_path / "junk.key", check_code=2).stderr


def test_the_signed_campaign_verifies_with_its_key(signed_campaign):
    log, _, public = signed_campaign
    sig = json.loads(signature_path(log).read_text())
    assert sig["algorithm"] == "Ed25519" and sig["bytes"] == log.stat().st_size
    proc = run_twin("verify", log, "--key", public, check_code=0)
    assert "PASS signature" in proc.stdout and "verdict: OK" in proc.stdout


def test_another_key_and_an_unsigned_log_are_refused(signed_campaign, tmp_path):
    log, _, _ = signed_campaign
    _, other = keygen(tmp_path / "other")
    proc = run_twin("verify", log, "--key", other, check_code=1)
    assert "FAIL signature" in proc.stdout and "another key" in proc.stdout
    unsigned = copy_log(log, tmp_path, with_signature=False)
    proc = run_twin("verify", unsigned, "--key", signed_campaign[2], check_code=1)
    assert "FAIL signature" in proc.stdout and "unsigned" in proc.stdout
    assert run_twin("verify", unsigned, check_code=0)         # without --key: the hashes still hold


def test_any_one_byte_change_after_signing_is_refused(signed_campaign, tmp_path):
    log, _, public = signed_campaign
    copy = copy_log(log, tmp_path)
    data = copy.read_bytes()
    for at in (0, 9, len(data) // 7, len(data) // 2, len(data) - 40, len(data) - 1):
        changed = bytearray(data)
        changed[at] ^= 0x20
        copy.write_bytes(bytes(changed))
        ok, why = check_signature(copy, public)
        assert not ok and "changed after signing" in why, at
    copy.write_bytes(data)
    assert check_signature(copy, public)[0]
    # the signature file itself changed: one byte of the signature
    doc = json.loads(signature_path(copy).read_text())
    sig = bytearray(__import__("base64").b64decode(doc["signature"]))
    sig[5] ^= 1
    doc["signature"] = __import__("base64").b64encode(bytes(sig)).decode()
    signature_path(copy).write_text(json.dumps(doc))
    ok, why = check_signature(copy, public)
    assert not ok and "does not verify" in why


def test_a_rewrite_with_every_hash_updated_is_refused(signed_campaign, tmp_path):
    log, _, public = signed_campaign

    def nicer(r):
        r["validation"][2]["mean_abs_error_percent"] *= 0.5

    forged = rewrite(log, tmp_path / log.name, attachment=report_change(nicer))
    proc = run_twin("verify", forged, check_code=0)                       # every hash agrees with the rewrite
    signature_path(forged).write_bytes(signature_path(log).read_bytes())   # the genuine signature beside it
    proc = run_twin("verify", forged, "--key", public, check_code=1)
    assert "FAIL signature" in proc.stdout and "changed after signing" in proc.stdout
    # re-signed by the forger with a key of their own: still not the trusted key
    forger, _ = keygen(tmp_path / "forger")
    sign_log(forged, forger)
    proc = run_twin("verify", forged, "--key", public, check_code=1)
    assert "another key" in proc.stdout


def test_a_sweep_task_signs_its_tables_log(tmp_path):
    """What `twin sweep --sign-key` hands every worker: run_task signs the table's log where it lands."""
    from conftest import ROOT, SHORT_CAMPAIGN
    from twin.runner.sweep.sweep import run_task

    private, public = keygen(tmp_path / "k")
    task = {"task_id": "t-0000-test", "class": "t", "tolerance_mm": 0.01, "sample": 0,
            "deltas_mm": [0.0, -0.25, 0.01, -0.64], "payload_kg": 2500.0, "seed": 3,
            "base": str(ROOT / "scenarios" / "campaign.toml"),
            "overrides": SHORT_CAMPAIGN + ["experiment.controllers=[\"linear\", \"compensated\"]"]}
    out = run_task(task, str(tmp_path / "sweep"), sign_key=str(private))
    assert out["status"] == "ok", out
    log = next((tmp_path / "sweep" / "runs").glob("*/*.mcap"))
    ok, why = check_signature(log, public)
    assert ok, why
