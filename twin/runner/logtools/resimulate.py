"""Re-execution of a logged run (``twin audit LOG --resimulate``, part of every full audit by default).

The FMUs attached to the log (inside its attached ``HLTST.ssp``, each checked byte for byte against the
attached ``<Model>.fmu``) run again on the co-simulation master, session by session:
- each session is a fresh master with the parameters of its ``/params`` records (every numeric parameter of
  every instance; Integers logged as doubles are set as Integers), the step size of the ``run`` metadata and
  the Gauss–Seidel order of the log's ``/fmu/*`` channels;
- before each step, every *external* input (an input no connection feeds: the compensator's targets, the
  table's payload, the fault-injection inputs) is set to the value the log holds for it at that step — the
  value the FMU was given for that step. Nothing else is taken from the log;
- after each step every recorded variable (inputs, outputs, locals of every instance) is compared bit for bit
  (IEEE-754 bytes, so NaN = NaN only with the same bits) with the logged ``/fmu/*`` message of that step; the
  first session's initial state (step 0) is compared too.
The first difference ends the re-execution and is reported: channel, field, step, log time, both values. A
log that a different plant, a changed parameter, a changed input or a changed output produced differs at
the first step where that change has an effect. Knows the master and the log layout, nothing of the table.
"""
from __future__ import annotations

import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np

from ...cosim.master import FMIError, Master
from ...cosim.ssp import SspError, read_ssp
from ...errors import InputError


class ResimulationError(InputError, ValueError):
    """The log cannot be re-executed (no SSP attached, channels that do not match the FMUs, …)."""


def _attachments(path: Path) -> dict[str, bytes]:
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        return {a.name: a.data for a in make_reader(fh).iter_attachments()}


def _sessions(log, step_ns: int) -> list[dict]:
    """Per session: the step of its /params records and every instance's parameters."""
    params = log.topic("/params")
    if not params:
        raise ResimulationError("no /params channel: the parameters the FMUs ran with are not in the log")
    out: list[dict] = []
    for t, msg in zip(params[0].times_ns, params[0].messages):
        if not out or out[-1]["t_ns"] != t:
            out.append({"t_ns": int(t), "step": int(round(t / step_ns)), "params": {}})
        if msg.instance in out[-1]["params"]:
            raise ResimulationError(f"/params at {t / 1e9:.6f} s: two records for {msg.instance}")
        if len(msg.names) != len(msg.values):
            raise ResimulationError(f"/params at {t / 1e9:.6f} s: {msg.instance} has {len(msg.names)} names and "
                                    f"{len(msg.values)} values")
        out[-1]["params"][msg.instance] = dict(zip(msg.names, msg.values))
    return out


def _show(v: float) -> str:
    return f"{v!r} (0x{np.float64(v).view(np.uint64):016x})"


def resimulate(path: Path, log=None) -> dict:
    """Re-execute the run of the log at ``path`` (``log``: its ``read_log``, if already read). Returns
    ``ok`` (every logged /fmu/* value reproduced bit for bit), ``steps`` compared, ``sessions``, ``values``
    compared, ``first_difference`` (None, or channel, field, step, time_s, logged, resimulated), ``fmus``
    (attached FMU = the SSP's), ``lost_from_step`` (a recovered log: the first step it lacks; the re-execution
    stops there and is not ok), ``wall_clock_s``; raises ``ResimulationError`` when the log cannot be run."""
    from ...log.reader import read_log

    path = Path(path)
    t0 = time.monotonic()
    log = log if log is not None else read_log(path)
    try:
        step_s = float(log.metadata["run"]["step_size_s"])
    except (KeyError, TypeError, ValueError):
        raise ResimulationError("the run metadata has no step_size_s") from None
    if not (step_s > 0 and np.isfinite(step_s)):
        raise ResimulationError(f"step_size_s {step_s!r} is not a step size")
    step_ns = step_s * 1e9
    atts = _attachments(path)
    if "HLTST.ssp" not in atts:
        raise ResimulationError("no HLTST.ssp attached: the system that ran is not in the log")
    fmu_channels = sorted((cid, ch) for cid, ch in log.channels.items() if ch.topic.startswith("/fmu/"))
    order = [ch.topic[len("/fmu/"):] for _, ch in fmu_channels]
    if not order:
        raise ResimulationError("no /fmu/* channels")
    # the steps every /fmu/* channel holds: a recovered log may lack some; the run is re-executed up to the
    # first missing one (the FMUs' state after it is unknown)
    ks = []
    for _, ch in fmu_channels:
        t = np.asarray(ch.times_ns, dtype=np.int64)
        k = np.rint(t / step_ns).astype(np.int64)
        bad = np.flatnonzero(np.abs(t - np.rint(k * step_ns).astype(np.int64)) > 1)
        if len(bad):
            raise ResimulationError(f"{ch.topic}: message {int(bad[0])} is not at a step's time")
        ks.append(k)
    # steps 0 … n − 1 are in every channel
    n = min(int(np.argmax(k != np.arange(len(k)))) if np.any(k != np.arange(len(k))) else len(k) for k in ks)
    try:
        total = int(log.metadata.get("run_end", {}).get("steps", n))
    except (TypeError, ValueError):
        total = n
    total = max(total, max(len(k) for k in ks))
    lost_from = n if total > n else None
    want_t = np.rint(np.arange(n) * step_ns).astype(np.int64)
    sessions = _sessions(log, step_ns)
    if sessions[0]["step"] != 0:
        raise ResimulationError("the first /params records are not at step 0")
    result = {"ok": False, "steps": 0, "sessions": len(sessions), "values": 0, "first_difference": None,
              "fmus": {}, "external_inputs": [], "lost_from_step": lost_from, "wall_clock_s": 0.0}
    if n == 0:
        raise ResimulationError("no step of the run is in the log")
    with tempfile.TemporaryDirectory(prefix="twin-resim-") as tmp:
        ssp = Path(tmp) / "HLTST.ssp"
        ssp.write_bytes(atts["HLTST.ssp"])
        try:
            system = read_ssp(ssp, Path(tmp) / "ssp")
        except (SspError, zipfile.BadZipFile, OSError) as exc:
            raise ResimulationError(f"the attached HLTST.ssp does not read: {exc}") from None
        for comp in system.components.values():
            name = comp.fmu_path.name
            result["fmus"][name] = name in atts and atts[name] == comp.fmu_path.read_bytes()
        if not all(result["fmus"].values()):
            bad = [k for k, v in result["fmus"].items() if not v]
            raise ResimulationError(f"the SSP's {', '.join(bad)} differ from the attached FMU files")
        unknown = set(order) - set(system.components)
        if unknown:
            raise ResimulationError(f"/fmu/{sorted(unknown)[0]} is no component of the attached SSP")
        logged = None
        for si, s in enumerate(sessions):
            first = s["step"] + (0 if si == 0 else 1)
            last = sessions[si + 1]["step"] if si + 1 < len(sessions) else n - 1
            if last < first - 1:
                raise ResimulationError(f"session {si}: /params steps out of order")
            if first > n - 1:        # the log lost the steps from here on
                break
            last = min(last, n - 1)
            try:
                master = Master(system, step_s=step_s, order=order, parameters=s["params"])
            except (ValueError, OSError) as exc:
                raise ResimulationError(f"session {si}: {exc}") from None
            try:
                if logged is None:
                    logged, cols = _logged_matrix(master, fmu_channels, n)
                    result["external_inputs"] = [f"{i}.{v}" for i, v in master.external]
                try:
                    master.initialize()
                except (FMIError, ValueError, OverflowError, TypeError) as exc:
                    raise ResimulationError(f"session {si}: the FMUs do not initialise with the logged "
                                            f"parameters: {exc}") from None
                try:
                    diff = _run_session(master, logged, first, last, si == 0)
                except FMIError as exc:
                    raise ResimulationError(f"session {si}: an FMU fails where the log goes on: {exc}") from None
                result["steps"] += max(0, last - first + 1)
                if diff is not None:
                    k, j, got = diff
                    result["values"] += (k - first) * logged.shape[1] + j
                    inst, field = cols[j]
                    result["first_difference"] = {
                        "channel": f"/fmu/{inst}", "field": field, "step": int(k), "session": si,
                        "time_s": float(want_t[k] / 1e9), "logged": float(logged[k, j]),
                        "resimulated": float(got), "logged_bits": _show(logged[k, j]), "resimulated_bits": _show(got)}
                    break
                result["values"] += max(0, last - first + 1) * logged.shape[1]
            finally:
                master.terminate()
        else:
            result["ok"] = lost_from is None
    result["wall_clock_s"] = round(time.monotonic() - t0, 3)
    return result


def _logged_matrix(master: Master, fmu_channels, n: int) -> tuple[np.ndarray, list]:
    """The log's /fmu/* values of steps 0 … n − 1 laid out as ``master.values`` (row = step); the field names
    must be the FMUs' recorded variables."""
    blocks, cols = [], []
    for _, ch in fmu_channels:
        inst = ch.topic[len("/fmu/"):]
        names = master.instances[inst].recorded
        if list(ch.columns) != names:
            extra = [f for f in ch.columns if f not in names] or [f for f in names if f not in ch.columns]
            raise ResimulationError(f"{ch.topic}: the logged fields are not the FMU's recorded variables "
                                    f"(e.g. {extra[:1] or 'their order'})")
        blocks.append(np.column_stack([np.asarray(ch.columns[f][:n], dtype=np.float64) for f in names]))
        cols += [(inst, f) for f in names]
    return np.ascontiguousarray(np.hstack(blocks)), cols


def _run_session(master: Master, logged: np.ndarray, first: int, last: int, compare_start: bool):
    """Step ``master`` through steps ``first`` … ``last`` with the logged external inputs; the first difference
    as (step, column, resimulated value), or None."""
    bits = logged.view(np.uint64)
    values = master.values
    vbits = values.view(np.uint64)
    if compare_start:
        if not np.array_equal(vbits, bits[first]):
            j = int(np.flatnonzero(vbits != bits[first])[0])
            return first, j, float(values[j])
        first += 1
    ext = list(master.external.items())                       # ((instance, input), index in _sources)
    if not ext or last < first:
        ext_changes = {}
    else:
        col = np.array([master.index(i, v) for (i, v), _ in ext], dtype=np.intp)
        x = bits[first:last + 1][:, col]
        prev = np.vstack([vbits[col][None, :], x[:-1]])   # after initialisation: the start values
        rows, which = np.nonzero(x != prev)
        ext_changes = {}
        for r, w in zip(rows.tolist(), which.tolist()):
            ext_changes.setdefault(first + r, []).append((ext[w][0], int(col[w])))
    step = master.step
    for k in range(first, last + 1):
        changes = ext_changes.get(k)
        if changes:
            for (inst, var), c in changes:
                master.set_input(inst, var, float(logged[k, c]))
        step()
        if not np.array_equal(vbits, bits[k]):
            j = int(np.flatnonzero(vbits != bits[k])[0])
            return k, j, float(values[j])
    return None
