"""The twin on the table's network over OPC UA: ``twin shadow --opcua`` against a controller of the tests' own
(tests/opcua_controller.py: its own node ids, namespace, sample rate and wear, in a separate process),
``twin serve`` (Commands compared with ``twin commands``), ``twin rehearse`` (the stand-in table) and the three
together. Real asyncua servers on 127.0.0.1, never mocks."""
import csv
import json
import math
import os
import signal
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from conftest import ROOT, run_twin

#: real OPC UA servers and clients paced to their sample rates: the paced tests' lane (tests/conftest.py)
pytestmark = pytest.mark.paced

CONTROLLER = ROOT / "tests" / "opcua_controller.py"
NS_URI = "urn:tests:held-out-controller"
PREFIX = "Cell7.Tilter"
NAMES = {"len_pitch_side1_mm": "PitchCylA.Len", "len_pitch_side2_mm": "PitchCylB.Len",
         "len_roll_side1_mm": "RollCylA.Len", "len_roll_side2_mm": "RollCylB.Len", "payload_kg": "Load.Mass",
         "pitch_measured_deg": "Tilt.X", "roll_measured_deg": "Tilt.Y"}
RATE_HZ = 50.0                 # the controller's sample rate (the docs' examples use 100 Hz)
WEAR_POSE = 17                 # δ52 −0.65 → −0.60 mm from this pose on: Δr5 +0.05 mm
TRUTH_DR5_AFTER = -0.60          # Δr5 = δ52 − δ51 (δ51 = 0) after the wear
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def nodes_toml(path: Path, **override) -> Path:
    lines = ["[nodes]"]
    for col, name in NAMES.items():
        lines.append(f'{col} = "{override.get(col, f"nsu={NS_URI};s={PREFIX}.{name}")}"')
    path.write_text("\n".join(lines) + f"\n\n[sampling]\nrate_hz = {RATE_HZ:g}\n", encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def worn_record(tmp_path_factory):
    """A record of the tests' own table at 50 Hz: 34 settled poses (0.6 s each, 0.2 s moves) over a 2.5°
    grid, the inclinometer with noise 0.005° and quantum 0.001°, and a wear from pose 17 on (δ52 −0.65 →
    −0.60 mm), from the model core (no FMU: the controller's table is not the twin)."""
    from twin.core.geometry import PAPER_TABLE, PlantParams
    from twin.core.kinematics import inverse_mm
    from twin.core.plant import pose_rad

    rng = np.random.default_rng(7)
    grid = [(p, r) for p in (-2.5, 0.0, 2.5) for r in (-2.5, 0.0, 2.5)]
    targets = [grid[i % 9] if (i // 9) % 2 == 0 else grid[8 - i % 9] for i in range(34)]
    rows, t = [], 0.0
    prev = None
    for i, (p_deg, r_deg) in enumerate(targets):
        plant = PlantParams(delta_pitch_side2_mm=-0.25, delta_roll_side2_mm=-0.65 if i < WEAR_POSE else -0.60)
        s4 = float(inverse_mm(math.radians(p_deg), PAPER_TABLE.pitch))
        s5 = float(inverse_mm(math.radians(r_deg), PAPER_TABLE.roll))
        hold = [(s4, s5)] * 30
        move = [] if prev is None else [(prev[0] + (s4 - prev[0]) * k / 10, prev[1] + (s5 - prev[1]) * k / 10)
                                        for k in range(1, 10)]
        for a, b in move + hold:
            pitch, roll = pose_rad(a, a, b, b, plant, 0.0, PAPER_TABLE.pitch, PAPER_TABLE.roll)
            mp = round((math.degrees(pitch) + rng.normal(0, 0.005)) / 0.001) * 0.001
            mr = round((math.degrees(roll) + rng.normal(0, 0.005)) / 0.001) * 0.001
            rows.append([round(t, 6), a, a, b, b, 0.0, mp, mr])
            t += 1.0 / RATE_HZ
        prev = (s4, s5)
    path = tmp_path_factory.mktemp("controller") / "record.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["time_s", *NAMES])
        w.writerows(rows)
    return {"csv": path, "n": len(rows)}


def start_controller(record, port, *extra, ready_dir) -> subprocess.Popen:
    ready = Path(ready_dir) / f"ready-{port}-{time.monotonic_ns()}"
    proc = subprocess.Popen([sys.executable, str(CONTROLLER), str(record), str(port), str(RATE_HZ), "--ready",
                             str(ready), *map(str, extra)], env=ENV, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 30
    while not ready.exists():
        assert proc.poll() is None, proc.stderr.read()
        assert time.monotonic() < deadline, "the controller did not start"
        time.sleep(0.05)
    return proc


def twin_popen(*args, cwd=None) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "twin.cli", *map(str, args)], env=ENV, cwd=cwd or ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def finish(proc, timeout=90):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise AssertionError(f"timed out: {err[-3000:]}")
    return proc.returncode, out, err


# -- twin shadow --opcua --------------------------------------------------------------------------------------
def test_shadow_over_opcua_prints_drift_live_and_ends_with_the_offline_results(worn_record, tmp_path):
    """Every sample published (at 6× its rate) is used; the wear's drift event is printed while streaming; the
    results equal the offline ``twin shadow`` of the run's log record.mcap (which holds every sample)."""
    port = free_port()
    ctl = start_controller(worn_record["csv"], port, "--wait-subscriber", "--speed", "6", ready_dir=tmp_path)
    out = tmp_path / "live"
    shadow = twin_popen("shadow", "--opcua", f"opc.tcp://127.0.0.1:{port}/ctl", "--nodes",
                        nodes_toml(tmp_path / "nodes.toml"), "--idle-s", "3", "--json", "--out", out)
    code, stdout, err = finish(shadow)       # ends 3 s after the last sample (the controller ended)
    ctl.wait(30)
    assert code == 0, err[-3000:]
    r = json.loads(stdout)
    s = r["stream"]
    assert s["counts"]["used"] == worn_record["n"] == r["samples"] and s["gaps"] == [] and r["gaps"] == []
    assert s["counts"]["bad_status"] == s["counts"]["not_finite"] == s["counts"]["out_of_order"] == 0
    assert s["sample_interval_s"] == pytest.approx(1 / RATE_HZ)
    (ev,) = r["drift_events"]
    assert ev["parameter"] == "delta_r5_mm" and abs(ev["to_mm"] - TRUTH_DR5_AFTER) < 3 * ev["to_se_mm"], ev
    live = [line for line in err.splitlines() if line.startswith("DRIFT")]
    assert len(live) == 1 and "delta_r5_mm" in live[0] and "[live:" in live[0], err[-2000:]
    n_at = int(live[0].split("[live: ")[1].split()[0])
    first_after = next(p for p in r["pose_list"] if p["pose"] == ev["pose"])
    assert n_at < worn_record["n"] and n_at * (1 / RATE_HZ) >= first_after["t_end_s"] - 1e-6   # live, not at the end
    offline = json.loads(run_twin("shadow", out / "record.mcap", "--json", "--no-log", check_code=0).stdout)
    for key in ("files", "out", "stream", "gaps"):
        r.pop(key, None)
        offline.pop(key, None)
    assert r == offline
    shadow_json = json.loads((out / "shadow.json").read_text())
    assert shadow_json["stream"]["counts"]["used"] == worn_record["n"]
    assert run_twin("verify", out / "shadow.mcap").returncode == 0


def test_a_server_restart_mid_stream_is_reconnected_and_every_fault_is_counted_not_used(worn_record, tmp_path):
    """The controller publishes samples 0–399 (one Bad value at 100, a NaN at 150, sample 200 written twice) and
    exits; another starts at the same port and continues at sample 405 on the same time line. The shadow
    reconnects, states the gaps (1 at 100, 1 at 150, 5 at the restart) and uses everything else once."""
    port = free_port()
    t0 = (int(time.time()) + 2) * 1_000_000
    nodes = nodes_toml(tmp_path / "nodes.toml")
    first = start_controller(worn_record["csv"], port, "--wait-subscriber", "--speed", "4", "--stop", "400",
                             "--t0-us", t0, "--bad-at", "100", "--nan-at", "150", "--repeat-at", "200",
                             "--linger-s", "0.2", ready_dir=tmp_path)
    shadow = twin_popen("shadow", "--opcua", f"opc.tcp://127.0.0.1:{port}/ctl", "--nodes", nodes, "--idle-s", "12",
                        "--reconnect-max-s", "0.5", "--json", "--no-log")
    first.wait(60)
    second = start_controller(worn_record["csv"], port, "--wait-subscriber", "--speed", "4", "--start", "405",
                              "--stop", "700", "--t0-us", t0, ready_dir=tmp_path)
    second.wait(60)
    time.sleep(0.5)
    shadow.send_signal(signal.SIGINT)          # Ctrl-C: the results of what was received
    code, stdout, err = finish(shadow)
    assert code == 0, err[-3000:]
    r = json.loads(stdout)
    s = r["stream"]
    assert s["ended"] == "interrupted" and "interrupted" in err
    # lost when the first server ended (reconnected to the second) and when the second ended (then Ctrl-C)
    assert s["reconnects"][0]["reconnected"] and not s["reconnects"][-1]["reconnected"], s["reconnects"]
    assert "reconnected" in err
    c = s["counts"]
    # sample 200 written again: its values come as repeated values (a publication holds each node's queue in
    # turn; the one that completed the sample then opens a new one, given up as incomplete) or as a repeated
    # sample; a reconnection's values current at subscription (the last sample again) are a repeated sample:
    # counted, never used twice (the counts of used samples below are exact)
    assert c["bad_status"] == 1 and c["not_finite"] == 1, c
    assert 7 * c["repeated"] + c["repeated_values"] >= 6, c
    # time_s counts from sample 0: the Bad and the NaN sample are missing, 1 each, and 5 at the restart
    gaps = [(round(g["start_s"] * RATE_HZ), round(g["end_s"] * RATE_HZ), g["missing"]) for g in r["gaps"]]
    assert gaps == [(99, 101, 1), (149, 151, 1), (399, 405, 5)], json.dumps([gaps, c])
    assert r["samples"] == c["used"] == 700 - 7 and r["samples_on_grid"] == 700
    assert r["residual"]["pitch"]["n"] == c["used"] and math.isfinite(r["residual"]["pitch"]["rmse_deg"])
    # no settled pose spans a gap
    for p in r["pose_list"]:
        for a, b, _ in gaps:
            assert not (p["t_start_s"] * RATE_HZ < b - 0.5 and p["t_end_s"] * RATE_HZ > a + 0.5), (p, a, b)


def test_the_run_log_is_readable_when_the_shadow_is_killed(worn_record, tmp_path):
    from mcap.stream_reader import StreamReader
    from mcap.exceptions import EndOfFile
    from mcap.records import Message

    port = free_port()
    ctl = start_controller(worn_record["csv"], port, "--wait-subscriber", ready_dir=tmp_path)
    out = tmp_path / "killed"
    shadow = twin_popen("shadow", "--opcua", f"opc.tcp://127.0.0.1:{port}/ctl", "--nodes",
                        nodes_toml(tmp_path / "nodes.toml"), "--out", out)
    log = out / "record.mcap"
    deadline = time.monotonic() + 60
    while not (log.exists() and log.stat().st_size > 20000):
        assert shadow.poll() is None and time.monotonic() < deadline, shadow.stderr.read()[-2000:]
        time.sleep(0.1)
    shadow.kill()
    shadow.wait(10)
    ctl.kill()
    ctl.wait(10)
    messages = []
    try:
        for rec in StreamReader(open(log, "rb")).records:
            if isinstance(rec, Message):
                messages.append(rec)
    except EndOfFile:
        pass
    assert len(messages) > 50
    assert [m.sequence for m in messages] == list(range(len(messages)))
    assert [m.log_time for m in messages][:2] == [0, round(1e9 / RATE_HZ)]


def test_a_node_that_does_not_exist_or_has_another_type_is_refused_before_streaming(worn_record, tmp_path):
    port = free_port()
    ctl = start_controller(worn_record["csv"], port, "--wait-subscriber", "--wrong-type", "payload_kg",
                           ready_dir=tmp_path)
    try:
        url = f"opc.tcp://127.0.0.1:{port}/ctl"
        missing = nodes_toml(tmp_path / "missing.toml", roll_measured_deg=f"nsu={NS_URI};s={PREFIX}.Tilt.Z")
        p = run_twin("shadow", "--opcua", url, "--nodes", missing, "--no-log")
        assert p.returncode == 2 and "nodes.roll_measured_deg" in p.stderr and f"{PREFIX}.Tilt.Z" in p.stderr, p.stderr
        assert "does not exist" in p.stderr and "Traceback" not in p.stderr
        p = run_twin("shadow", "--opcua", url, "--nodes", nodes_toml(tmp_path / "typed.toml"), "--no-log")
        assert p.returncode == 2 and "nodes.payload_kg" in p.stderr and "Int32" in p.stderr, p.stderr
        p = run_twin("shadow", "--opcua", url, "--nodes", nodes_toml(tmp_path / "ns.toml",
                                                                     payload_kg="nsu=urn:nowhere;s=X"), "--no-log")
        assert p.returncode == 2 and "urn:nowhere" in p.stderr, p.stderr
    finally:
        ctl.kill()
        ctl.wait(10)


def test_a_node_map_with_a_bad_entry_names_its_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[nodes]\nlen_pitch_side1_mm = "ns=2;x=1"\n', encoding="utf-8")
    p = run_twin("shadow", "--opcua", "opc.tcp://127.0.0.1:4840", "--nodes", bad, "--no-log")
    assert p.returncode == 2 and f"{bad}:2: nodes.len_pitch_side1_mm" in p.stderr, p.stderr
    bad.write_text('[nodes]\nlen_pitch_side1_mm = "ns=2;s=A"\n', encoding="utf-8")
    p = run_twin("shadow", "--opcua", "opc.tcp://127.0.0.1:4840", "--nodes", bad, "--no-log")
    assert p.returncode == 2 and "1 entries; a node map has [7, 8] entries" in p.stderr, p.stderr
    nodes_toml(bad)
    bad.write_text(bad.read_text().replace("rate_hz = 50", "rate_hz = 5000"), encoding="utf-8")
    p = run_twin("shadow", "--opcua", "opc.tcp://127.0.0.1:4840", "--nodes", bad, "--no-log")
    assert p.returncode == 2 and "sampling.rate_hz: must be within [10, 1000] Hz" in p.stderr, p.stderr
    p = run_twin("shadow", "--opcua", "opc.tcp://127.0.0.1:4840", "--nodes", nodes_toml(bad), "--idle-s", "0")
    assert p.returncode == 2 and "--idle-s" in p.stderr


def test_an_endpoint_that_does_not_answer_is_exit_2_within_10_s_naming_the_url(tmp_path):
    silent = socket.socket()
    silent.bind(("127.0.0.1", 0))
    silent.listen(4)                      # accepts connections, never answers OPC UA's Hello
    url = f"opc.tcp://127.0.0.1:{silent.getsockname()[1]}"
    nodes = nodes_toml(tmp_path / "nodes.toml")
    try:
        t = time.monotonic()
        p = run_twin("shadow", "--opcua", url, "--nodes", nodes, "--no-log")
        took = time.monotonic() - t
    finally:
        silent.close()
    assert p.returncode == 2 and url in p.stderr and took < 10, (took, p.stderr)
    closed = f"opc.tcp://127.0.0.1:{free_port()}"
    p = run_twin("shadow", "--opcua", closed, "--nodes", nodes, "--no-log")
    assert p.returncode == 2 and closed in p.stderr and "cannot connect" in p.stderr, p.stderr


# -- twin serve -----------------------------------------------------------------------------------------------
def _call(url, calls, cert=None, key=None):
    """Run (method, args) calls against HLTST of the server at url; returns CallMethodResults."""
    import asyncio

    from asyncua import Client, ua

    async def main():
        async with Client(url, timeout=5) as client:
            ns = await client.get_namespace_index("urn:hltst-twin")
            obj = ua.NodeId("HLTST", ns)
            out = []
            for method, args in calls:
                req = ua.CallMethodRequest()
                req.ObjectId, req.MethodId = obj, ua.NodeId(f"HLTST.{method}", ns)
                req.InputArguments = [ua.Variant(float(a), ua.VariantType.Double) for a in args]
                out.append((await client.uaclient.call([req]))[0])
            model = {name: await client.get_node(ua.NodeId(f"HLTST.Model.{name}", ns)).read_value()
                     for name in ("Table", "DeltaR4_mm", "DeltaR5_CI95_mm", "Mode", "Source")}
            refusal = await client.get_node(ua.NodeId("HLTST.LastRefusal", ns)).read_value()
            return out, model, refusal

    return asyncio.run(main())


def _serve(*args, cwd=None):
    port = free_port()
    proc = twin_popen("serve", "--opcua", port, *args, cwd=cwd)
    url = f"opc.tcp://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    line = ""
    while "serving HLTST" not in line:
        assert proc.poll() is None and time.monotonic() < deadline, proc.stderr.read()
        line = proc.stderr.readline()
    return proc, url


@pytest.mark.slow
def test_serve_commands_are_exactly_twin_commands_and_refuse_out_of_range_targets(tmp_path):
    targets = [(2.0, -1.5), (0.0, 0.0), (-4.9, 4.9), (5.0, -5.0), (1.234567, -3.21), (6.0, 0.0), (0.0, -7.5)]
    csv_path = tmp_path / "targets.csv"
    csv_path.write_text("pitch_deg,roll_deg\n" + "".join(f"{p!r},{r!r}\n" for p, r in targets))
    for mode, payload, extra in (("compensated", 0.0, ()), ("load_aware", 1800.0, ("--table", ROOT / "tables" /
                                                                                   "large_8t.toml"))):
        ref = json.loads(run_twin("commands", "--targets", csv_path, "--delta-r4", "-0.25", "--delta-r5", "-0.65",
                                  "--mode", mode, "--payload", payload, "--json", *extra, check_code=0).stdout)
        proc, url = _serve("--delta-r4", "-0.25", "--delta-r5", "-0.65", "--mode", mode, *extra)
        try:
            calls = [("Commands", (p, r, payload)) for p, r in targets]
            ok_rows = [row for row in ref["targets"] if row["status"] == "ok"]
            calls += [("Predict", (row["len_pitch_side1_mm"], row["len_pitch_side2_mm"], row["len_roll_side1_mm"],
                                   row["len_roll_side2_mm"], payload)) for row in ok_rows]
            calls += [("Predict", (100.0, 180.0, 155.0, 155.0, 0.0)), ("Commands", (math.nan, 0.0, 0.0))]
            results, model, refusal = _call(url, calls)
        finally:
            proc.send_signal(signal.SIGTERM)
            code, _, err = finish(proc, 20)
        assert code == 0 and "served" in err, err
        for row, res in zip(ref["targets"], results):
            if row["status"] == "ok":
                assert res.StatusCode.is_good(), (row, res)
                assert [v.Value for v in res.OutputArguments] == [row[c] for c in (
                    "len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm")]
            else:
                assert res.StatusCode.value == 0x803C0000, res      # BadOutOfRange
                reasons = [d.AdditionalInfo for d in res.InputArgumentDiagnosticInfos if d.AdditionalInfo]
                assert reasons and reasons[0] == row["reason"], (reasons, row["reason"])
        n = len(targets)
        for row, res in zip(ok_rows, results[n:n + len(ok_rows)]):
            assert res.StatusCode.is_good()
            assert [v.Value for v in res.OutputArguments] == [row["predicted_pitch_deg"], row["predicted_roll_deg"]]
        bad_len, bad_nan = results[-2:]
        assert bad_len.StatusCode.value == 0x803C0000 and "len_pitch_side1_mm" in \
            bad_len.InputArgumentDiagnosticInfos[0].AdditionalInfo
        assert bad_nan.StatusCode.value == 0x80AB0000           # BadInvalidArgument
        assert "finite" in refusal
        assert model["DeltaR4_mm"] == -0.25 and model["Mode"] == mode and len(model["DeltaR5_CI95_mm"]) == 2
        assert model["Table"] == ref["model"]["table"]


def _certificate(tmp_path, name="twin"):
    """A self-signed RSA certificate with an OPC UA application URI, made here with cryptography."""
    import datetime as dt

    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = dt.datetime.now(dt.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(days=1))
            .not_valid_after(now + dt.timedelta(days=30))
            .add_extension(x509.SubjectAlternativeName([x509.UniformResourceIdentifier(f"urn:{name}"),
                                                        x509.DNSName("localhost")]), critical=False)
            .add_extension(x509.KeyUsage(digital_signature=True, content_commitment=True, key_encipherment=True,
                                         data_encipherment=True, key_agreement=False, key_cert_sign=True,
                                         crl_sign=False, encipher_only=False, decipher_only=False), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .sign(key, hashes.SHA256()))
    c, k = tmp_path / f"{name}.der", tmp_path / f"{name}.pem"
    c.write_bytes(cert.public_bytes(serialization.Encoding.DER))
    k.write_bytes(key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.TraditionalOpenSSL,
                                    serialization.NoEncryption()))
    return c, k


def test_a_server_on_another_address_needs_a_certificate_and_a_password_never_comes_from_the_command_line(tmp_path):
    p = run_twin("serve", "--opcua", "opc.tcp://0.0.0.0:4840")
    assert p.returncode == 2 and "needs --opcua-cert and --opcua-key" in p.stderr and "refusing" in p.stderr
    p = run_twin("rehearse", "--opcua", "192.0.2.1:4840")
    assert p.returncode == 2 and "needs --opcua-cert" in p.stderr
    cert, key = _certificate(tmp_path)
    other, _ = _certificate(tmp_path, "other")
    p = run_twin("serve", "--opcua", "0.0.0.0:4840", "--opcua-cert", other, "--opcua-key", key)
    assert p.returncode == 2 and "is not the key of the certificate" in p.stderr
    env_free = {k: v for k, v in os.environ.items() if k != "TWIN_OPCUA_PASSWORD"}
    p = subprocess.run([sys.executable, "-m", "twin.cli", "serve", "--opcua-user", "hmi"], capture_output=True,
                       text=True, cwd=ROOT, env={**env_free, "PYTHONPATH": str(ROOT)})
    assert p.returncode == 2 and "TWIN_OPCUA_PASSWORD" in p.stderr


@pytest.mark.slow
def test_an_encrypted_rehearsal_admits_only_a_trusted_client_certificate_and_the_password(tmp_path):
    """rehearse with a certificate (Basic256Sha256 SignAndEncrypt only), a user and a trust folder holding the
    shadow's certificate; shadow without security is refused, with a certificate not in the folder too (and the
    rehearsal says so), with the wrong password too; a shadow whose own trust folder lacks the table's
    certificate refuses the server; with certificate, key, user, the password from the environment and the
    table's certificate trusted it streams."""
    cert, key = _certificate(tmp_path, "table")
    ccert, ckey = _certificate(tmp_path, "shadow")
    scert, skey = _certificate(tmp_path, "stranger")
    folders = {}
    for name, member in (("clients", ccert), ("servers", cert), ("others", scert)):
        folders[name] = tmp_path / name
        folders[name].mkdir()
        shutil.copy(member, folders[name])
    port = free_port()
    env = {**ENV, "TWIN_OPCUA_PASSWORD": "s3cret"}
    reh = subprocess.Popen([sys.executable, "-m", "twin.cli", "rehearse", "--opcua", str(port), "--opcua-cert", cert,
                            "--opcua-key", key, "--opcua-user", "shadow", "--opcua-trust", folders["clients"],
                            "--duration-s", "120"], env=env, cwd=ROOT,
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = ""
        while "rehearsing" not in line:
            assert reh.poll() is None, reh.stderr.read()
            line = reh.stderr.readline()
        from twin.runner.opcua.rehearse import NODES

        nodes = tmp_path / "rehearsal.toml"
        nodes.write_text("[nodes]\n" + "".join(f'{c} = "{n}"\n' for c, n in NODES.items()))
        url = f"opc.tcp://127.0.0.1:{port}"
        plain = run_twin("shadow", "--opcua", url, "--nodes", nodes, "--no-log", "--idle-s", "1")
        assert plain.returncode == 2 and url in plain.stderr and "SecurityPolicy#None" in plain.stderr, plain.stderr
        wrong = subprocess.run([sys.executable, "-m", "twin.cli", "shadow", "--opcua", url, "--nodes", nodes,
                                "--no-log", "--idle-s", "1", "--opcua-cert", ccert, "--opcua-key", ckey,
                                "--opcua-user", "shadow"], capture_output=True, text=True, cwd=ROOT,
                               env={**ENV, "TWIN_OPCUA_PASSWORD": "wrong"}, timeout=60)
        assert wrong.returncode == 2 and "BadUserAccessDenied" in wrong.stderr, wrong.stderr
        shadow = [sys.executable, "-m", "twin.cli", "shadow", "--opcua", url, "--nodes", nodes, "--no-log", "--idle-s",
                  "1", "--opcua-user", "shadow"]
        stranger = subprocess.run([*shadow, "--opcua-cert", scert, "--opcua-key", skey], capture_output=True,
                                  text=True, cwd=ROOT, env=env, timeout=60)
        assert stranger.returncode == 2 and "BadCertificateUntrusted" in stranger.stderr, stranger.stderr
        _wait_line(reh, "twin: refused a client certificate not in --opcua-trust: CN=stranger", 30)   # said there
        distrust = subprocess.run([*shadow, "--opcua-cert", ccert, "--opcua-key", ckey, "--opcua-trust",
                                   folders["others"]], capture_output=True, text=True, cwd=ROOT, env=env, timeout=60)
        assert distrust.returncode == 2 and "BadCertificateUntrusted" in distrust.stderr, distrust.stderr
        assert "refused a server certificate not in --opcua-trust: CN=table" in distrust.stderr
        sh = subprocess.Popen([*shadow, "--json", "--opcua-cert", ccert, "--opcua-key", ckey, "--opcua-trust",
                               folders["servers"]], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
        line = ""
        while "nodes subscribed" not in line:
            assert sh.poll() is None, sh.stderr.read()
            line = sh.stderr.readline()
        time.sleep(2)
        sh.send_signal(signal.SIGTERM)
        code, out, err = finish(sh)
    finally:
        reh.send_signal(signal.SIGTERM)
        reh.wait(30)
    assert code == 0, err[-2000:]
    assert json.loads(out)["stream"]["counts"]["used"] > 20


# -- rehearse + shadow --opcua + serve, together --------------------------------------------------------------
def _wait_line(proc, text, timeout_s=90):
    deadline = time.monotonic() + timeout_s
    lines = []
    while not lines or text not in lines[-1]:
        assert proc.poll() is None and time.monotonic() < deadline, "".join(lines) + proc.stderr.read()
        lines.append(proc.stderr.readline())
    return lines


@pytest.mark.slow
def test_rehearse_shadow_and_serve_together_find_the_wear(tmp_path):
    """Real time, about 35 s (19 s of the table's clock; the wear at 13 s leaves a dozen settled poses before it,
    as the recorded wear of ``worn_record`` leaves 17): the stand-in table (a wear of δ52 −0.65 → −0.60 mm
    at t = 13 s), the twin's server giving the set points (Commands), the shadow following the table and serving
    its residuals; a driver of the tests' own moves the table pose by pose. The shadow finds the wear (Δr5, live
    and in its results) and serves residuals and the event while it runs."""
    import asyncio

    from asyncua import Client, ua

    from twin.runner.opcua.rehearse import NODES

    wear_s, hold_s = 13.0, 0.8
    table_port, serve_port, shadow_port = free_port(), free_port(), free_port()
    reh = twin_popen("rehearse", "--opcua", table_port, "--set", f"wear.time_s={wear_s}", "--set",
                     "wear.delta_roll_side2_mm=-0.60", "--duration-s", "60", "--json")
    srv = twin_popen("serve", "--opcua", serve_port, "--delta-r4", "-0.25", "--delta-r5", "-0.65")
    _wait_line(reh, "rehearsing")
    _wait_line(srv, "serving HLTST")
    nodes = tmp_path / "rehearsal.toml"
    nodes.write_text("[nodes]\n" + "".join(f'{c} = "{n}"\n' for c, n in NODES.items()))
    sh = twin_popen("shadow", "--opcua", f"opc.tcp://127.0.0.1:{table_port}", "--nodes", nodes, "--window", "4",
                    "--idle-s", "2", "--json", "--out", tmp_path / "shadow", "--serve-opcua", shadow_port)
    served = {}

    async def drive():
        async with Client(f"opc.tcp://127.0.0.1:{table_port}", timeout=5) as table, \
                Client(f"opc.tcp://127.0.0.1:{serve_port}", timeout=5) as twin:
            ns_t = await table.get_namespace_index("urn:hltst-twin")
            ns_s = await twin.get_namespace_index("urn:hltst-twin")
            clock = table.get_node(ua.NodeId("Table.time_s", ns_t))
            setpoints = [table.get_node(ua.NodeId(f"Table.Setpoints.{c}", ns_t)) for c in
                         ("len_pitch_side1_mm", "len_pitch_side2_mm", "len_roll_side1_mm", "len_roll_side2_mm")]
            hltst = twin.get_node(ua.NodeId("HLTST", ns_s))
            commands = twin.get_node(ua.NodeId("HLTST.Commands", ns_s))
            targets = [(p, r) for p in (-2.5, 0.0, 2.5) for r in (-2.5, 0.0, 2.5)]
            i = 0
            while await clock.read_value() < wear_s + 8 * hold_s:
                p, r = targets[i % len(targets)] if (i // 9) % 2 == 0 else targets[8 - i % 9]
                lengths = await hltst.call_method(commands, p, r, 0.0)
                for node, v in zip(setpoints, lengths):
                    await node.write_value(ua.Variant(float(v), ua.VariantType.Double))
                t_set = await clock.read_value()
                while await clock.read_value() < t_set + hold_s:
                    await asyncio.sleep(0.05)
                i += 1
        async with Client(f"opc.tcp://127.0.0.1:{shadow_port}", timeout=5) as shadow:
            ns = await shadow.get_namespace_index("urn:hltst-twin")
            for name in ("Samples", "PitchResidual_deg", "RollResidual_deg", "DriftEvents", "LastDriftParameter",
                         "DeltaR5_mm"):
                served[name] = await shadow.get_node(ua.NodeId(f"HLTST.Shadow.{name}", ns)).read_value()

    try:
        _wait_line(sh, "nodes subscribed")
        asyncio.run(drive())
        reh.send_signal(signal.SIGTERM)
        code, out, err = finish(sh)
        rcode, rout, rerr = finish(reh)
    finally:
        for p in (reh, srv, sh):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        srv.wait(30)
    assert code == 0 and rcode == 0, (err[-3000:], rerr[-2000:])
    r = json.loads(out)
    events = r["drift_events"]
    assert [ev["parameter"] for ev in events] == ["delta_r5_mm"], json.dumps([r["poses"], r["estimates"][-6:]])[:3000]
    ev = events[0]
    # time_s is the table's own clock (its time_s node is mapped): the change is located at the wear
    assert wear_s - hold_s - 1e-9 <= ev["change_time_s"] <= wear_s + 2 * hold_s and abs(ev["to_mm"] + 0.60) < 0.01, ev
    assert any("DRIFT" in line and "delta_r5_mm" in line for line in err.splitlines())
    # every sample the stand-in published reaches the shadow, or its loss is stated, never bridged: on a loaded
    # machine (CI's two busy cores) one sample in ~3000 was once missing (a gap of 1 at 25.28 s); what is asserted
    # is that such a loss is rare, stated as a gap and not counted as used
    stream = r["stream"]
    c = stream["counts"]
    assert c["used"] == r["samples"] > 1000, stream
    assert r["gaps"] == stream["gaps"] and stream["missing_samples"] == sum(g["missing"] for g in stream["gaps"])
    if stream["gaps"]:
        assert r["samples_on_grid"] == c["used"] + stream["missing_samples"], (r["samples_on_grid"], stream)
    assert stream["missing_samples"] <= max(2, c["used"] // 500), stream
    assert served["Samples"] > 1000 and served["DriftEvents"] == 1 and served["LastDriftParameter"] == "delta_r5_mm"
    # the served residuals are the twin's (a model with Δr = 0 here: a bias of about −0.13°), as in the results
    for axis in ("pitch", "roll"):
        res = r["residual"][axis]
        assert abs(served[f"{axis.title()}Residual_deg"] - res["bias_deg"]) < 3 * res["std_deg"] + 0.005, (served, res)
    assert json.loads(rout)["worn"] and json.loads(rout)["samples"] >= r["samples"]


# -- the pieces, without a server -----------------------------------------------------------------------------
def test_samples_are_assembled_by_timestamp_and_every_unusable_value_or_sample_is_counted():
    from twin.runner.opcua.samples import Counts, SampleAssembler, TimeGrid

    c = Counts()
    a = SampleAssembler(3, c)
    good, uncertain, bad = 0, 0x408F0000, 0x80320000
    out = []
    for col, ts, status, v in [(0, 10, good, 1.0), (1, 10, good, 2.0), (2, 10, good, 3.0),      # complete
                               (0, 20, uncertain, 1.0), (1, 20, good, 2.0), (2, 20, good, 3.0),  # Uncertain
                               (0, 30, good, float("inf")), (1, 30, good, 2.0),                  # inf
                               (0, 40, good, 1.0), (0, 40, good, 9.0), (1, 40, good, 2.0),      # a value twice
                               (2, 30, bad, 0.0), (2, 40, good, 3.0)]:
        out += a.add(col, ts, status, v)
    assert [t for t, _ in out] == [10, 40] and out[1][1] == [1.0, 2.0, 3.0]   # the first value of a column kept
    assert (c.uncertain_status, c.not_finite, c.bad_status, c.repeated_values, c.incomplete) == (1, 1, 1, 1, 2)
    g = TimeGrid(0.01, c)
    placed = [g.place(ts, t) for ts, t in ((100, 0.0),)]
    g.used(100, 0.0, placed[0])
    for ts, t, want in ((110, 0.01, 1), (110, 0.01, None), (105, 0.005, None), (140, 0.04, 3), (143, 0.0431, None)):
        k = g.place(ts, t)
        assert k == want, (ts, t, k)
        if k is not None:
            g.used(ts, t, k)
    assert (c.repeated, c.out_of_order, c.off_grid, c.used) == (1, 1, 1, 3)
    assert [x.as_dict() for x in g.gaps] == [{"start_s": 0.01, "end_s": 0.04, "missing": 2}]
    from twin.runner.inputs.data import DataError

    g = TimeGrid(0.02, Counts(), derived=True)       # a rate taken from a first interval that held a gap
    g.used(0, 0.0, 0)
    g.used(20, 0.02, 1)
    with pytest.raises(DataError, match="rate_hz"):
        g.place(30, 0.03)


def test_a_trust_folder_is_checked_before_any_connection(tmp_path):
    """--opcua-trust: needs a certificate and key; a folder of PEM/DER certificates (a PEM bundle too), each file
    named when it is not one, bounded in files and bytes (LIMITS)."""
    from twin.runner.inputs.data import DataError
    from twin.runner.inputs.scenario import LIMITS
    from twin.runner.opcua.endpoint import security_from, trusted_certificates

    cert, key = _certificate(tmp_path, "table")
    other, _ = _certificate(tmp_path, "other")
    p = run_twin("serve", "--opcua-trust", tmp_path)
    assert p.returncode == 2 and "--opcua-trust needs --opcua-cert and --opcua-key" in p.stderr, p.stderr
    trust = tmp_path / "trust"
    with pytest.raises(DataError, match="not a folder"):
        security_from(cert, key, None, trust=trust)
    trust.mkdir()
    with pytest.raises(DataError, match="no certificate in it"):
        trusted_certificates(trust)
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding

    pems = [x509.load_der_x509_certificate(c.read_bytes()).public_bytes(Encoding.PEM) for c in (cert, other)]
    (trust / "bundle.pem").write_bytes(b"".join(pems))
    (trust / ".hidden").write_text("not read")
    got = security_from(cert, key, None, trust=trust).trusted
    assert got == {cert.read_bytes(), other.read_bytes()}          # the DER bytes of both, from one PEM bundle
    (trust / "notes.txt").write_text("hello")
    with pytest.raises(DataError, match=r"notes\.txt: not an X\.509 certificate"):
        trusted_certificates(trust)
    (trust / "notes.txt").write_bytes(b"0" * (int(LIMITS["opcua --opcua-trust: file"].hi) + 1))
    with pytest.raises(DataError, match=r"notes\.txt: \d+ bytes, at most"):
        trusted_certificates(trust)
    (trust / "notes.txt").unlink()
    for i in range(int(LIMITS["opcua --opcua-trust: files"].hi)):
        shutil.copy(cert, trust / f"c{i}.der")
    with pytest.raises(DataError, match="files, at most"):
        trusted_certificates(trust)


def test_addresses_and_security_files_are_checked_before_any_connection(tmp_path):
    from twin.runner.inputs.data import DataError
    from twin.runner.opcua.endpoint import parse_endpoint, security_from

    assert parse_endpoint("", "--opcua", server=True).url == "opc.tcp://127.0.0.1:4840"
    assert parse_endpoint("4841", "--opcua", server=True).url == "opc.tcp://127.0.0.1:4841"
    ep = parse_endpoint("0.0.0.0:4842", "--opcua", server=True)
    assert ep.url == "opc.tcp://0.0.0.0:4842" and not ep.loopback
    for text, msg in (("http://plc:4840", "not an opc.tcp://"), ("opc.tcp://plc:99999", "port"),
                      ("opc.tcp://user:pw@plc:4840", "no user or password"), ("opc.tcp://:4840", "names no host")):
        with pytest.raises(ValueError, match=msg):
            parse_endpoint(text, "--opcua")
    cert, key = _certificate(tmp_path)
    with pytest.raises(DataError, match="go together"):
        security_from(cert, None, None)
    with pytest.raises(DataError, match="not an X.509 certificate"):
        security_from(key, key, None)
    assert security_from(cert, key, "op", {"TWIN_OPCUA_PASSWORD": "pw"}).password == "pw"


def test_rehearse_refuses_bad_settings_before_starting():
    for args, msg in ((["--set", "wear.time_s=5"], "a wear needs wear.time_s and at least one"),
                      (["--rate", "333"], "whole number of the master's 1 ms steps"),
                      (["--rate", "5000"], "--rate: must be within [10, 1000] Hz"),
                      (["--set", "plant.bogus=1"], "--set plant.bogus: unknown"),
                      (["--set", "wear.delta_roll_side2_mm=9", "--set", "wear.time_s=1"],
                       "--set wear.delta_roll_side2_mm: must be within [-5, 5] mm"),
                      (["--duration-s", "-1"], "--duration-s: must be within")):
        p = run_twin("rehearse", "--opcua", "4840", *args)
        assert p.returncode == 2 and msg in p.stderr and "Traceback" not in p.stderr, (args, p.stderr)
