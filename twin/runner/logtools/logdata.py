"""Identification rows straight from a run's MCAP log (``twin identify LOG.mcap``).

Each identification move is announced by an "identification row: layer …" event and ends with a "settled"
event; the row is read back the way the runner measured it: measured angles averaged over the read window
before the settle, targets from the compensator, measured strokes (retracted length + sensor reading, mean of
the layer's two cylinders).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ...core.identify import IdentificationData
from ...log.fastreader import DamagedLog, read_summary, readable
from ...log.reader import ForeignEncoding, check_encodings, read_log
from ..inputs.data import DataError
from ..session.twin_system import CYLINDERS

ROW_EVENT = "identification row: layer "
#: The twin's own topics and their schemas (what ``twin identify`` and ``--export-record`` read).
TWIN_SCHEMAS = {"/fmu/table": "hltst.fmu.SwingTable", "/fmu/compensator": "hltst.fmu.Compensator",
                **{f"/fmu/{c}": "hltst.fmu.HydraulicCylinder" for c in CYLINDERS},
                "/events": "foxglove.Log", "/params": "hltst.Parameters"}


def load_log(path: Path, what: str = "the log", expect: dict | None = None, per_topic: dict | None = None):
    """Every message of a readable MCAP file (``twin.log.reader.read_log``), or a DataError that says why not.

    Bounds (LIMITS "identify / shadow: MCAP file" and "… messages"; ``per_topic``: topic → (most messages,
    LIMITS key)) are checked before any message is read, from the file size and its statistics. ``expect``
    maps a topic to the schema it must have: those channels must be protobuf with that schema
    (``check_encodings``). A damaged chunk is refused with what it loses (``DamagedLog``), never read."""
    from ..inputs.scenario import LIMITS

    path = Path(path)
    max_bytes = LIMITS["identify / shadow: MCAP file"].hi
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise DataError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    if size > max_bytes:
        raise DataError(f"{path}: {size} bytes; {what} may be at most {max_bytes} bytes ({max_bytes >> 20} MiB)")
    problem = readable(path)
    if problem:
        raise DataError(f"{path}: cannot read {what} ({problem}); twin verify says why, --recover repairs it")
    try:
        summary = read_summary(path)
        max_n = LIMITS["identify / shadow: MCAP messages"].hi
        n = summary.statistics.message_count if summary.statistics is not None else 0
        if n > max_n:
            raise DataError(f"{path}: {n} messages; {what} may hold at most {max_n}")
        counts = dict(summary.statistics.channel_message_counts) if summary.statistics is not None else {}
        for cid, ch in summary.channels.items():
            most, key = (per_topic or {}).get(ch.topic, (None, None))
            if most is not None and counts.get(cid, 0) > most:
                raise DataError(f"{path}: {ch.topic} holds {counts[cid]} messages; {what} may hold at most "
                                f"{most} ({key})")
        if expect:
            check_encodings(summary.channels, summary.schemas, lambda t: t in expect, expect)
        return read_log(path)
    except (DamagedLog, ForeignEncoding) as exc:
        text = str(exc)
        raise DataError(text if text.startswith(str(path)) else f"{path}: {what}: {text}") from None
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{path}: cannot decode {what}: {type(exc).__name__}: {exc}") from None


def identification_from_mcap(path: Path) -> IdentificationData:
    path = Path(path)
    log = load_log(path, expect=TWIN_SCHEMAS)
    table, comp = log.fmu("table"), log.fmu("compensator")
    events = log.topic("/events")
    params = log.topic("/params")
    if table is None or comp is None or not events or not params:
        raise DataError(f"{path}: not a hltst-twin log (needs /fmu/table, /fmu/compensator, /events, /params)")
    window_s = float(log.metadata.get("parameters", {}).get("run.read_window_s", "0.1"))
    lmin = {}
    for m in params[0].messages:
        if m.instance in CYLINDERS:
            lmin[m.instance] = dict(zip(m.names, m.values))["length_min_mm"]
    t = table.times_s
    dt = float(t[1] - t[0]) if len(t) > 1 else 1e-3
    n_win = max(1, int(round(window_s / dt)))
    cyl = {c: log.fmu(c).columns["extension_measured_mm"] for c in CYLINDERS}
    rows, layers, pending = [], [], None
    for te, msg in zip(events[0].times_s, events[0].messages):
        if msg.message.startswith(ROW_EVENT):
            pending = msg.message[len(ROW_EVENT):].strip()
        elif msg.message.startswith("settled") and pending:
            k = min(int(np.searchsorted(t, te - 1e-12)), len(t) - 1)
            sl = slice(max(0, k - n_win + 1), k + 1)
            s4 = np.mean([lmin[c] + cyl[c][k] for c in ("cyl_pitch_1", "cyl_pitch_2")])
            s5 = np.mean([lmin[c] + cyl[c][k] for c in ("cyl_roll_1", "cyl_roll_2")])
            rows.append([comp.columns["target_pitch_rad"][k], comp.columns["target_roll_rad"][k],
                         table.columns["pitch_measured_rad"][sl].mean(), table.columns["roll_measured_rad"][sl].mean(),
                         s4 if pending == "pitch" else s5, table.columns["payload_kg"][k]])
            layers.append(pending)
            pending = None
    if len(rows) < 3:
        raise DataError(f"{path}: only {len(rows)} identification rows in the log")
    a = np.array(rows)
    return IdentificationData(np.array(layers), a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4], a[:, 5])


def load_identification(path: Path, table=None):
    """(rows, table) of an identification's data for ``twin identify``: a CSV's rows
    (``inputs.data.load_identification_csv``) checked against ``table`` (default: the default table), or a run's
    MCAP log's rows (``.mcap``) with the log's own table (``table``, when given, must be the same). Every refusal
    is a ``DataError`` (an ``InputError``: exit 2) naming the file."""
    from ..inputs.data import load_identification_csv
    from ..inputs.table_file import default_table, same_table_or_error, table_of_log

    path = Path(path)
    try:
        exists = path.exists()
    except OSError as exc:  # e.g. a file name too long
        raise DataError(f"{str(path)[:200]}: cannot read: {exc.strerror or exc}") from None
    if not exists:
        raise DataError(f"{path}: no such file")
    if path.suffix == ".mcap":
        try:
            data = identification_from_mcap(path)   # says why when the file is not a readable twin log
            logged = table_of_log(path)
            if table is not None:
                same_table_or_error(table, logged, f"the run in {path}")
            return data, logged
        except DataError:
            raise
        except ValueError as exc:
            raise DataError(str(exc)) from None
    table = table or default_table()
    try:
        return load_identification_csv(path, table), table
    except DataError:
        raise
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
