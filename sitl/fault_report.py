"""The table of a fault flight: for each fault window, what the companion sent and how wrong it was.

Input: the estimates the mock autopilot received (arrival time on the host clock, pose, covariance), the
flight's ground truth and the fault plan. For each fault, over its window ``[start, end]`` and the
``after_s`` (10 s, cut at the next fault's start) that follow it (the telemetry smoother's ~5 s memory
carries a fault's effect past its end):

- ``sent_during`` / ``sent_after``: estimates received;
- ``bad_during`` / ``bad_after``: estimates more than 3 m from the truth, or more than 3 sigma along the
  direction of their own error (``|e| / sqrt(e^T C e / |e|^2)``, C the position covariance sent), or whose
  attitude is more than 3 sigma off (the rotation angle over the largest sigma of the attitude covariance sent:
  a lenient test). The truth is taken where the autopilot places the estimate: at its ``usec`` mapped through
  the autopilot's TIMESYNC (``synced_time_usec``; PX4's ``sync_stamp``, and the emulated EKF2 of
  :mod:`sitl.ekf_fusion` fuses it there), so a wrong stamp counts, and so does a stamp the autopilot maps wrong
  (its own TIMESYNC fooled), but the latency between a right stamp and the arrival does not: it is the ``age``
  column. (Scored at the arrival, as before, a CPU-starved publish loop's estimate 182 ms old at 7.8 m/s was
  2.2 sigma off, 1.38 m, while 0.11 m from the truth at its stamp; at load 20 the CI fault flight counted one
  "beyond 3 sigma" at 21.3 s, in the 13 deg/s yaw after its link loss, after a 190 ms gap in the stream.)
- ``max_error_m`` / ``max_rotation_error_deg`` over both; ``age_min_ms`` / ``age_max_ms``: the estimates' ages as
  the autopilot sees them (arrival minus their ``usec`` mapped through TIMESYNC): negative or large when a
  fault shifted the time stamps;
- ``longest_gap_s``: the longest time without an estimate within the window and the ``after_s``;
- ``recovery_s``: from the window's end to the first estimate that starts a ``steady_s`` (1 s) stretch with
  no gap over 200 ms (the project's no-dropout goal; PX4's EKF2 EV timeout is 400 ms) and no bad estimate
  (0 when the stream never stopped); None when it did not recover within the ``after_s`` (before the next
  fault or the flight's end: ``recovery_window_s``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np

from companion.core.frames import Pose
from sitl.faults import FaultPlan

#: an estimate is bad beyond these
BAD_ERROR_M = 3.0
BAD_SIGMAS = 3.0
#: recovery: a stretch this long, with no gap longer than MAX_GAP_S, of good estimates
STEADY_S = 1.0
MAX_GAP_S = 0.2


@dataclass(frozen=True)
class ScoredEstimate:
    """One received estimate on the flight's clock: ``t_s`` (arrival), its errors, and whether it is bad."""

    t_s: float
    error_m: float
    rotation_error_deg: float
    sigmas: float  # position error over the sent sigma along the error's direction (NaN: no covariance)
    rotation_sigmas: float = math.nan  # rotation angle over the largest attitude sigma sent (NaN: no covariance)
    #: arrival - the estimate's time as the autopilot maps it (TIMESYNC), ms: < 0 or large = stamped wrong
    age_ms: float = math.nan
    #: position error against the truth at the arrival instead of the stamp: it adds the motion over ``age_ms``
    #: (the publish loop's and the link's latency, which the autopilot undoes by placing the estimate at its stamp)
    arrival_error_m: float = math.nan

    @property
    def bad(self) -> bool:
        return (self.error_m > BAD_ERROR_M or not math.isfinite(self.error_m)
                or (math.isfinite(self.sigmas) and self.sigmas > BAD_SIGMAS)
                or (math.isfinite(self.rotation_sigmas) and self.rotation_sigmas > BAD_SIGMAS))


def score_estimate(t_s: float, T_est: Pose, cov_6x6: np.ndarray | None, T_true: Pose) -> ScoredEstimate:
    e = np.asarray(T_est.t, dtype=np.float64) - np.asarray(T_true.t, dtype=np.float64)
    err = float(np.linalg.norm(e))
    try:
        _, rot = T_est.distance_to(T_true)
        rot_deg = math.degrees(rot)
    except Exception:  # a non-finite pose
        rot_deg = math.nan
    sig = rsig = math.nan
    if cov_6x6 is not None and err > 0 and np.all(np.isfinite(cov_6x6[:3, :3])):
        u = e / err
        var = float(u @ cov_6x6[:3, :3] @ u)
        sig = err / math.sqrt(var) if var > 0 else math.inf
    if cov_6x6 is not None and math.isfinite(rot_deg) and np.all(np.isfinite(cov_6x6[3:, 3:])):
        lam = float(np.max(np.linalg.eigvalsh(0.5 * (cov_6x6[3:, 3:] + cov_6x6[3:, 3:].T))))
        rsig = math.radians(rot_deg) / math.sqrt(lam) if lam > 0 else math.inf
    return ScoredEstimate(t_s, err, rot_deg, sig, rsig)


@dataclass(frozen=True)
class FaultRow:
    fault: str
    kind: str
    start_s: float
    end_s: float
    sent_during: int
    bad_during: int
    sent_after: int
    bad_after: int
    max_error_m: float | None
    max_rotation_error_deg: float | None
    #: the estimates' ages as the autopilot sees them (arrival - usec mapped by TIMESYNC), ms
    age_min_ms: float | None
    age_max_ms: float | None
    longest_gap_s: float
    recovery_s: float | None
    recovery_window_s: float
    statustexts: int


def _longest_gap(times: Sequence[float], t0: float, t1: float) -> float:
    """The longest interval without an estimate that overlaps ``[t0, t1]`` (from the last one before it)."""
    before = [t for t in times if t < t0]
    inside = [t for t in times if t0 <= t <= t1]
    edges = [before[-1] if before else t0, *inside, t1]
    return float(max(b - a for a, b in zip(edges, edges[1:], strict=False))) if t1 > t0 else 0.0


def _recovery(est: Sequence[ScoredEstimate], end_s: float, until_s: float) -> float | None:
    """Seconds from ``end_s`` to the start of the first steady stretch that ends by ``until_s``, else None."""
    after = [e for e in est if e.t_s >= end_s]
    for i, first in enumerate(after):
        if first.t_s + STEADY_S > until_s:
            return None
        prev, ok, j = first.t_s, True, i
        while j < len(after) and after[j].t_s <= first.t_s + STEADY_S:
            e = after[j]
            if e.bad or e.t_s - prev > MAX_GAP_S:
                ok = False
                break
            prev, j = e.t_s, j + 1
        if ok and first.t_s + STEADY_S - prev <= MAX_GAP_S:
            return max(0.0, first.t_s - end_s)
    return None


def fault_table(
    plan: FaultPlan,
    estimates: Sequence[ScoredEstimate],
    flight_end_s: float,
    statustext_times_s: Sequence[float] = (),
    after_s: float = 10.0,
) -> list[FaultRow]:
    est = sorted(estimates, key=lambda e: e.t_s)
    times = [e.t_s for e in est]
    rows = []
    starts = sorted(f.start_s for f in plan.faults)
    for f in plan.faults:
        end = f.end_s
        nxt = [s for s in starts if s > end]
        post = min(flight_end_s, end + after_s, nxt[0] if nxt else math.inf)
        during = [e for e in est if f.start_s <= e.t_s <= end]
        after = [e for e in est if end < e.t_s <= post]
        both = during + after
        errs = [e.error_m for e in both if math.isfinite(e.error_m)]
        rots = [e.rotation_error_deg for e in both if math.isfinite(e.rotation_error_deg)]
        ages = [e.age_ms for e in both if math.isfinite(e.age_ms)]
        rows.append(FaultRow(
            fault=f.label, kind=f.kind.value, start_s=f.start_s, end_s=end,
            sent_during=len(during), bad_during=sum(e.bad for e in during),
            sent_after=len(after), bad_after=sum(e.bad for e in after),
            max_error_m=max(errs) if errs else None, max_rotation_error_deg=max(rots) if rots else None,
            age_min_ms=min(ages) if ages else None, age_max_ms=max(ages) if ages else None,
            longest_gap_s=_longest_gap(times, f.start_s, post),
            recovery_s=_recovery(est, end, post),
            recovery_window_s=post - end,
            statustexts=sum(1 for t in statustext_times_s if f.start_s <= t <= post),
        ))
    return rows


def score_received(
    estimates: Sequence[Any], start_usec: int, pose_at: Callable[[int], Pose]
) -> list[ScoredEstimate]:
    """Score the mock's :class:`~sitl.mock_autopilot.ReceivedEstimate` list against ``pose_at(flight_usec)`` at
    each estimate's stamp as the autopilot maps it (module docstring); ``t_s`` is the arrival (the fault windows,
    gaps and recovery are in arrival time), ``arrival_error_m`` the position error at the arrival."""
    out = []
    for e in estimates:
        t = e.arrival_time_usec - start_usec
        if t < 0:
            continue
        try:
            T = Pose.from_quat_wxyz(e.q_wxyz, e.pos_m)
        except Exception:  # NaN or a zero quaternion: as bad as it gets
            out.append(ScoredEstimate(t / 1e6, math.inf, math.nan, math.inf))
            continue
        placed = max(0, e.synced_time_usec - start_usec)  # where the autopilot puts it: its stamp, via TIMESYNC
        sc = score_estimate(t / 1e6, T, e.covariance_6x6(), pose_at(placed))
        arrival_error_m = float(np.linalg.norm(np.asarray(T.t) - np.asarray(pose_at(t).t)))
        out.append(replace(sc, age_ms=(e.arrival_time_usec - e.synced_time_usec) / 1e3,
                           arrival_error_m=arrival_error_m))
    return out


def rows_to_json(rows: Sequence[FaultRow]) -> list[dict[str, Any]]:
    return [asdict(r) for r in rows]


def format_fault_table(rows: Sequence[dict[str, Any]]) -> str:
    """The printed table (rows as in ``report.json["faults"]["table"]``)."""

    def f(v: Any, spec: str = ".2f") -> str:
        return "-" if v is None else format(v, spec)

    def age(r: dict[str, Any]) -> str:
        lo, hi = r.get("age_min_ms"), r.get("age_max_ms")
        return "-" if lo is None or hi is None else f"{lo:.0f}..{hi:.0f}"

    def recov(r: dict[str, Any]) -> str:
        return f(r["recovery_s"]) if r["recovery_s"] is not None else f">{r['recovery_window_s']:.1f}"

    head = (f"{'fault':28s}{'window [s]':>14s}{'sent':>7s}{'bad':>5s}{'sent+10s':>9s}{'bad':>5s}"
            f"{'max err m':>10s}{'max deg':>9s}{'age ms':>13s}{'gap s':>7s}{'recov s':>8s}{'texts':>6s}")
    lines = [f"faults (bad: > {BAD_ERROR_M:g} m or > {BAD_SIGMAS:g} sigma from the truth; +10s: the 10 s after the "
             "window, to the next fault at most; recov: to 1 s of good estimates without a gap over 0.2 s)", head]
    for r in rows:
        lines.append(
            f"{r['fault'][:27]:28s}{r['start_s']:>6.1f}-{r['end_s']:<7.1f}{r['sent_during']:>7d}"
            f"{r['bad_during']:>5d}{r['sent_after']:>9d}{r['bad_after']:>5d}{f(r['max_error_m'], '.1f'):>10s}"
            f"{f(r['max_rotation_error_deg'], '.1f'):>9s}{age(r):>13s}{r['longest_gap_s']:>7.2f}{recov(r):>8s}"
            f"{r['statustexts']:>6d}")
    return "\n".join(lines)


def _num(x: float, digits: int) -> float | None:
    return round(x, digits) if math.isfinite(x) else None


def fault_summary(relay: Any, autopilot: Any, start_usec: int, pose_at: Callable[[int], Pose],
                  duration_usec: int, out_dir: Any) -> dict[str, Any]:
    """Score a live fault flight (the :class:`~sitl.faults.FaultRelay` and the mock autopilot after it), write
    ``OUT/faults.json`` and return it: the table, what the relay did and what strangers received, and whether
    the companion's log holds a traceback."""
    import json
    from pathlib import Path

    scored = score_received(autopilot.estimates(), start_usec, pose_at)
    texts = [(s.arrival_time_usec - start_usec) / 1e6 for s in autopilot.status_texts()]
    rows = fault_table(relay.plan, scored, duration_usec / 1e6, texts)
    stats = relay.snapshot()
    log_path = Path(out_dir) / "companion.log"
    log_text = log_path.read_text(errors="replace") if log_path.is_file() else ""
    clean = [e for e in scored if not any(f.start_s <= e.t_s <= f.end_s + 10.0 for f in relay.plan.faults)]
    summary = {
        "file": relay.plan.source,
        "table": rows_to_json(rows),
        "bad_total": sum(e.bad for e in scored),
        "bad_outside_faults": sum(e.bad for e in clean),
        "companion_traceback": "Traceback (most recent call last)" in log_text,
        #: every received estimate: arrival (flight time s), position error m, rotation error deg, both in sigmas
        #: (at the estimate's stamp), its age ms and the position error at its arrival m (None where not finite)
        "scored": [[_num(e.t_s, 4), _num(e.error_m, 4), _num(e.rotation_error_deg, 3), _num(e.sigmas, 2),
                    _num(e.rotation_sigmas, 2), _num(e.age_ms, 1), _num(e.arrival_error_m, 3)] for e in scored],
        "relay": asdict(stats),
    }
    (Path(out_dir) / "faults.json").write_text(json.dumps(summary, indent=2))
    return summary
