"""Session metrics from a log: what `inspect` prints and the comparison experiment tabulates.

Truth comes from the emulator's /truth topic only (METHOD.md 7), never from the runtime's own
estimates. /cycle and /truth are joined by session time: equal stamps in lock-step, nearest
earlier truth sample for a separate emulator process.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from mrm_hil.errors import LogError
from mrm_hil.log import topics
from mrm_hil.log.reader import open_log
from mrm_hil.log.writer import END_METADATA, SESSION_METADATA

RUNNING_STATES = ("running",)


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else float("nan")


def _max_abs(x: np.ndarray) -> float:
    return float(np.max(np.abs(x))) if x.size else float("nan")


def _finite_or_none(value):
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, list):
        return [_finite_or_none(v) for v in value]
    if isinstance(value, dict):
        return {k: _finite_or_none(v) for k, v in value.items()}
    return value


def sample_times_ns(cyc: dict) -> np.ndarray:
    """When each /cycle record's measurements were sampled (the time to join /truth on); logs
    written before the field existed sampled at t_ns."""
    return np.asarray(cyc["sample_t_ns"] if "sample_t_ns" in cyc else cyc["t_ns"], dtype=np.int64)


def _join(cycle_t: np.ndarray, truth_t: np.ndarray) -> np.ndarray:
    """Index into truth for every cycle time: the latest truth sample at or before it."""
    idx = np.searchsorted(truth_t, cycle_t, side="right") - 1
    return np.clip(idx, 0, len(truth_t) - 1)


def cycle_gaps(period_index: np.ndarray) -> list[tuple[int, int]]:
    """(first missing index, how many) for every gap in the period sequence."""
    if period_index.size < 2:
        return []
    d = np.diff(period_index)
    where = np.nonzero(d != 1)[0]
    return [(int(period_index[w] + 1), int(d[w] - 1)) for w in where]


def session_metrics(cyc: dict, truth: dict | None, profile: dict, ramp_in_s: float | None = None) -> dict:
    """METHOD.md section 7 metrics over the running part of a session, after the ramp-in."""
    out: dict = {}
    states = np.asarray(cyc["state"])
    running = np.isin(states, RUNNING_STATES)
    if not running.any():
        return out
    t = np.asarray(cyc["t_ns"], dtype=np.int64)
    t_run0 = t[running][0]
    ramp = profile.get("human", {}).get("ramp_in_s", 1.0) if ramp_in_s is None else ramp_in_s
    window = running & (t >= t_run0 + int(ramp * 1e9))
    if not window.any():
        window = running
    out["window_s"] = float(window.sum() * _period_s(t))
    force_safe = profile.get("safety", {}).get("force_safe_n", 7.5)

    u = np.asarray(cyc["tau_cmd_nm"])[window]
    out["control_torque_rms_nm"] = [_rms(u[:, i]) for i in range(u.shape[1])]
    out["control_torque_peak_nm"] = [_max_abs(u[:, i]) for i in range(u.shape[1])]
    du = np.abs(np.diff(u, axis=0)) if len(u) > 1 else np.zeros((0, u.shape[1]))
    out["chattering_index_nm"] = [float(np.mean(du[:, i])) if len(du) else float("nan") for i in range(u.shape[1])]

    if "q_hat_rad" in cyc:
        e = (np.asarray(cyc["q_rad"]) - np.asarray(cyc["q_hat_rad"]))[window]
        out["tracking_rms_rad"] = [_rms(e[:, i]) for i in range(e.shape[1])]
        out["tracking_max_rad"] = [_max_abs(e[:, i]) for i in range(e.shape[1])]
    if "f_ext_hat_n" in cyc:
        f_hat = np.linalg.norm(np.asarray(cyc["f_ext_hat_n"])[window][:, :2], axis=1)
        out["estimated_force_rms_n"] = _rms(f_hat)
        out["estimated_force_peak_n"] = _max_abs(f_hat)

    if truth and len(truth.get("t_ns", [])):
        tt = np.asarray(truth["t_ns"], dtype=np.int64)
        j = _join(sample_times_ns(cyc)[window], tt)
        f_h = np.asarray(truth["f_h_n"])[j][:, :2]
        f_norm = np.linalg.norm(f_h, axis=1)
        out["force_rms_n"] = _rms(f_norm)
        out["force_peak_n"] = _max_abs(f_norm)
        out["force_above_safe_share"] = float(np.mean(f_norm > force_safe))
        out["force_safe_n"] = force_safe
        if "tau_f_hat_nm" in cyc:
            err = np.asarray(cyc["tau_f_hat_nm"])[window] - np.asarray(truth["tau_f_nm"])[j]
            peak = np.max(np.abs(np.asarray(truth["tau_f_nm"])[j]), axis=0)
            out["torque_est_rms_nm"] = [_rms(err[:, i]) for i in range(err.shape[1])]
            out["torque_est_max_nm"] = [_max_abs(err[:, i]) for i in range(err.shape[1])]
            out["torque_est_rms_rel_peak"] = [_rms(err[:, i]) / peak[i] if peak[i] > 0 else float("nan") for i in range(err.shape[1])]
        if "z_hd_hat_m" in cyc:
            zh = np.asarray(cyc["z_hd_hat_m"])[window][:, :2]
            zt = np.asarray(truth["z_hd_m"])[j][:, :2]
            d = np.linalg.norm(zh - zt, axis=1) * 1e3
            out["intention_rms_mm"] = _rms(d)
            out["intention_max_mm"] = _max_abs(d)
        q_true = np.asarray(truth["q_rad"])[j]
        out["truth_q_span_rad"] = [float(np.ptp(q_true[:, i])) for i in range(q_true.shape[1])]
    return out


def _period_s(t: np.ndarray) -> float:
    if t.size < 2:
        return 0.001
    return float(np.median(np.diff(t))) * 1e-9


def _histogram(values_us: np.ndarray) -> dict:
    edges = [0, 5, 10, 20, 50, 100, 200, 500, 1000, 5000, 10000, 50000, float("inf")]
    counts, _ = np.histogram(values_us, bins=edges)
    return {f"<{edges[i + 1]:g}" if math.isfinite(edges[i + 1]) else f">={edges[i]:g}": int(c) for i, c in enumerate(counts)}


def measured_busload(log, duration_s: float, bitrate_bps: float) -> dict:
    """Bus load the log's /can frames imply (worst-case stuffing), babblers included."""
    from mrm_hil.protocol.schedule import worst_case_bits

    n = sum(1 for _ in log.raw_messages(topics.TOPIC_CAN))
    # counted as classic 8-byte frames with 11-bit ids (the reference protocol's, the emulated babbler's)
    bits = n * worst_case_bits(8)
    return {"frames": n, "load_worst_case": bits / duration_s / bitrate_bps if duration_s > 0 else None}


def _meta_value(log, record: str, key: str, parse, default, kind: type):
    """A metadata value parsed (json.loads, int); LogError (one line, exit 5) naming the record
    and key if it does not parse or is not of the kind expected: a damaged or hand-edited log
    is reported, not a traceback."""
    raw = log.metadata.get(record, {}).get(key)
    if raw is None or raw == "":
        return default
    try:
        value = parse(raw)
    except (ValueError, TypeError) as e:
        raise LogError(f"{log.path}: metadata {record!r} key {key!r} does not parse ({type(e).__name__}: {e})") from None
    if not isinstance(value, kind):
        raise LogError(f"{log.path}: metadata {record!r} key {key!r} is a {type(value).__name__}, not a {kind.__name__}")
    return value


def inspect_log(path: Path, truth_path: Path | None = None) -> dict:
    log = open_log(Path(path))
    meta = log.metadata.get(SESSION_METADATA, {})
    end = log.metadata.get(END_METADATA, {})
    profile = _meta_value(log, SESSION_METADATA, "profile", json.loads, {}, dict)
    counts = dict(log.topic_counts)
    report: dict = {
        "log": str(path),
        "finished": bool(log.finished),
        "truncated": bool(log.truncated),
        "readable_bytes": log.valid_bytes,
        "file_bytes": log.size_bytes,
        "skipped_chunks": log.skipped_chunks,
        "skipped_records": log.skipped_records,
        "profile": meta.get("profile_name"),
        "profile_hash": meta.get("profile_hash"),
        "controller": meta.get("controller"),
        "seed": _meta_value(log, SESSION_METADATA, "seed", int, None, int),
        "lockstep": meta.get("lockstep") == "true",
        "software_version": meta.get("software_version"),
        "plant_hash": meta.get("plant_hash"),
        "bus": meta.get("bus"),
        "injected_faults": _meta_value(log, SESSION_METADATA, "faults", json.loads, [], list),
        "period_ns": _meta_value(log, SESSION_METADATA, "period_ns", int, None, int),
        "calibration_attached": "calibration.npz" in log.attachments,
        "dropped_records": _meta_value(log, END_METADATA, "log.dropped_records", int, 0, int),
        "bad_records": _meta_value(log, END_METADATA, "log.bad_records", int, 0, int),
        "topics": counts,
        "topic_time_span_s": {},
        "cycles": counts.get(topics.TOPIC_CYCLE, 0),
        "duration_s": 0.0,
        "overruns": 0,
        "gaps": [],
        "faults": [],
        "producer_lost": bool(getattr(log, "producer_lost", False)),
        "damage": getattr(log, "damage", None),
        "final_state": end.get("final_state") or (
            "unknown: the runtime died; the log writer finished the file" if getattr(log, "producer_lost", False)
            else "unknown: the log was not finished (read as a stream up to its last complete record)"
        ),
        "reason": end.get("reason", ""),
        "exit_code": _meta_value(log, END_METADATA, "exit_code", int, None, int),
    }
    for topic in counts:
        ts = [t for _cid, t, _body in log.raw_messages(topic)]  # times without decoding
        if ts:
            report["topic_time_span_s"][topic] = [min(ts) * 1e-9, max(ts) * 1e-9]
    for ev in log.messages(topics.TOPIC_EVENTS):
        if ev["kind"] in ("fault", "warning", "log_drop", "log_bad_record", "log_producer_lost"):
            report["faults"].append({"t_s": ev["timestamp_ns"] * 1e-9, "kind": ev["kind"], "source": ev["source"], "message": ev["message"]})
    if report["cycles"]:
        cyc = log.columns(topics.TOPIC_CYCLE)
        t = np.asarray(cyc["t_ns"], dtype=np.int64)
        k = np.asarray(cyc["period_index"], dtype=np.int64)
        report["duration_s"] = float((t[-1] - t[0]) * 1e-9 + _period_s(t))
        report["time_span_s"] = [float(t[0] * 1e-9), float(t[-1] * 1e-9)]
        report["overruns"] = int(np.asarray(cyc["overruns"])[-1])
        gaps = cycle_gaps(k)
        report["gaps"] = [{"first_missing_period": g, "missing": m} for g, m in gaps[:50]]
        report["gap_count"] = len(gaps)
        lat = np.asarray(cyc["wake_lateness_ns"], dtype=np.float64)
        comp = np.asarray(cyc["compute_ns"], dtype=np.float64)
        if report["lockstep"]:
            report["wake_lateness_us"] = "not applicable (lock-step)"
        else:
            report["wake_lateness_us"] = {"median": float(np.median(lat) / 1e3), "p90": float(np.percentile(lat, 90) / 1e3), "p99": float(np.percentile(lat, 99) / 1e3), "max": float(lat.max() / 1e3)}
            report["lateness_histogram_us"] = _histogram(lat / 1e3)
        report["compute_us"] = {"median": float(np.median(comp) / 1e3), "p99": float(np.percentile(comp, 99) / 1e3)}
        truth = None
        if truth_path is not None:
            truth = open_log(Path(truth_path)).columns(topics.TOPIC_TRUTH)
        elif counts.get(topics.TOPIC_TRUTH):
            truth = log.columns(topics.TOPIC_TRUTH)
        report["metrics"] = session_metrics(cyc, truth, profile)
        bitrate = profile.get("bus", {}).get("bitrate_bps", 1_000_000)
        report["measured_busload"] = measured_busload(log, report["duration_s"], bitrate)
    return _finite_or_none(report)
