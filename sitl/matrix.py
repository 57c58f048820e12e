"""``sitl matrix``: fly scenarios x error profiles x seeds offline, in parallel, and summarise them.

Each flight is ``sitl fly --offline`` (:func:`sitl.fly.fly_offline`, the companion's own pipeline on simulated
time) in a worker process of its own; the workers are sized to the machine (``os.cpu_count()``) and each
keeps its torch/BLAS threads to its share of the cores. Writes ``OUT/matrix.json`` (every flight's summary
and report path, and the geometric means per profile and overall), ``OUT/matrix.png`` (one summary plot)
and each flight's usual outputs under ``OUT/SCENARIO/PROFILE/seedN/``.

The geometric mean suits ratios and errors that span decades (one bad flight does not hide nine good ones,
nor the reverse); flights without a value (no estimate sent) are left out of a mean and counted.
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from multiprocessing import get_context
from pathlib import Path
from typing import Any

from companion.errors import TurbineLocError
from companion.perception import SHIPPED_MODEL
from companion.progress import progress
from sitl.gps_imu_error import PROFILES
from sitl.scenario import load_scenario, scenario_names

log = logging.getLogger(__name__)

#: The columns of the table: (key in a flight's summary, header, format). Summarised by their geometric mean,
#: except :data:`ARITHMETIC` (fractions that may be 0) and :data:`WORST` (the longest refusal of any flight).
COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("telemetry_m", "tel m", ".3f"),
    ("estimate_m", "est m", ".3f"),
    ("telemetry_deg", "tel deg", ".2f"),
    ("estimate_deg", "est deg", ".2f"),
    ("improvement", "x", ".2f"),
    ("sent_fraction", "sent", ".2f"),
    ("position_nees", "NEES p", ".2f"),
    ("yaw_nees", "NEES y", ".2f"),
    ("position_beyond_95", ">95%", ".2f"),
    ("beyond_3sigma", ">3sig", "d"),  # estimates sent beyond 3 sigma of the truth (issue 25: 0)
    ("refused_max_s", "refused s", ".1f"),
    ("autopilot_m", "AP m", ".3f"),  # closed loop: the autopilot's fused pose, APE RMSE (against tel m)
    ("autopilot_h_max_m", "AP h max", ".2f"),  # closed loop: the autopilot's largest horizontal error after 10 s
)

ARITHMETIC = frozenset({"sent_fraction", "position_beyond_95"})
WORST = frozenset({"refused_max_s", "autopilot_h_max_m", "beyond_3sigma"})


@dataclass(frozen=True)
class MatrixOptions:
    """What to fly: every combination of ``scenarios`` x ``profiles`` x ``seeds`` (``None``: all shipped
    scenarios, all profiles, the scenario's own seed)."""

    scenarios: tuple[str, ...] | None = None
    profiles: tuple[str, ...] | None = None
    seeds: tuple[int, ...] | None = None
    duration_s: float | None = None
    out_dir: Path = Path("runs/matrix")
    workers: int | None = None
    perception: str = "cnn"
    model: Path = SHIPPED_MODEL
    #: closed loop: each flight also with the autopilot fusing the estimates (``sitl fly --fusion``: "A", "B",
    #: "C"; None: open loop); the row's profile is then ``<error profile>+<fusion>``
    fusions: tuple[str | None, ...] = (None,)
    #: companion config overrides for every flight (``sitl fly --companion-set``; recorded in matrix.json)
    companion_set: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        from sitl.companion_config import parse_companion_set

        parse_companion_set(self.companion_set)
        for f in self.fusions:
            if f not in (None, "A", "B", "C"):
                raise TurbineLocError(f"--fusion: unknown PX4 profile {f!r} (A, B, C or none)")
        for p in self.profiles or ():
            if p not in PROFILES:
                raise TurbineLocError(f"--profiles: unknown error profile {p!r} (one of {', '.join(PROFILES)})")
        for s in self.seeds or ():
            if not 0 <= s < 2**32:
                raise TurbineLocError(f"--seeds must be within [0, 2^32), got {s}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise TurbineLocError(f"--duration must be a positive number of seconds, got {self.duration_s}")
        if self.workers is not None and self.workers < 1:
            raise TurbineLocError(f"--workers must be at least 1, got {self.workers}")


@dataclass(frozen=True)
class FlightJob:
    scenario: str
    profile: str
    seed: int | None
    out_dir: Path
    duration_s: float | None
    perception: str
    model: Path
    threads: int
    fusion: str | None = None
    companion_set: tuple[str, ...] = ()

    @property
    def row_profile(self) -> str:
        return self.profile if self.fusion is None else f"{self.profile}+{self.fusion}"

    @property
    def label(self) -> str:
        return f"{self.scenario}/{self.row_profile}/seed{'-' if self.seed is None else self.seed}"


@dataclass
class MatrixResult:
    flights: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, dict[str, Any]] = field(default_factory=dict)
    wall_s: float = 0.0


def default_workers() -> int:
    """One flight per core (``os.cpu_count()``; a flight's CNN and graph keep about one core busy)."""
    return max(1, os.cpu_count() or 1)


def plan_jobs(opts: MatrixOptions) -> list[FlightJob]:
    """The flights of the matrix, validated up front (an unknown scenario fails before anything flies)."""
    scenarios = list(opts.scenarios or scenario_names())
    profiles = list(opts.profiles or PROFILES)
    for s in scenarios:
        load_scenario(s)  # one-line ConfigError for a bad name or file
    workers = opts.workers or default_workers()
    threads = max(1, (os.cpu_count() or 1) // workers)
    jobs = []
    for s in scenarios:
        for p in profiles:
            for fu in opts.fusions:
                for seed in opts.seeds or (None,):
                    tag = Path(s).stem
                    leaf = f"seed{'-' if seed is None else seed}"
                    sub = opts.out_dir / tag / (p if fu is None else f"{p}+{fu}") / leaf
                    jobs.append(FlightJob(s, p, seed, sub, opts.duration_s, opts.perception, opts.model, threads, fu,
                                          opts.companion_set))
    return jobs


def summarise_report(report: dict[str, Any]) -> dict[str, Any]:
    """The matrix's columns from one ``report.json`` (None where the report has no value)."""
    t, r = report["ape_translation_rmse_m"], report["ape_rotation_rmse_deg"]
    cc = report.get("covariance_consistency") or {}
    return {
        "telemetry_m": t["telemetry"],
        "estimate_m": t["estimate"],
        "telemetry_deg": r["telemetry"],
        "estimate_deg": r["estimate"],
        "improvement": report.get("translation_improvement"),
        "sent_fraction": report.get("sending_fraction"),
        "position_nees": cc.get("position_nees_mean"),
        "yaw_nees": cc.get("yaw_nees_mean"),
        "position_beyond_95": cc.get("position_beyond_95"),
        "refused_max_s": report.get("refused_good_corrections_max_s"),
        "autopilot_h_max_m": (report.get("autopilot_fused") or {}).get("horizontal_max_after_10s_m"),
        "autopilot_m": (report.get("autopilot_fused") or {}).get("ape_translation_rmse_m"),
        "beyond_3sigma": cc.get("beyond_3sigma"),
        "goals_met": report.get("goals_met"),
    }


def run_job(job: FlightJob) -> dict[str, Any]:
    """Fly one job (in a worker process); never raises: a failed flight is a row with its error."""
    row: dict[str, Any] = {"scenario": Path(job.scenario).stem, "profile": job.row_profile, "seed": job.seed}
    t0 = time.perf_counter()
    try:
        _limit_threads(job.threads)
        from sitl.fly import FlyOptions, fly_offline

        sc = load_scenario(job.scenario, errors=job.profile)
        if job.seed is not None:
            sc = replace(sc, seed=job.seed)
        row["seed"] = sc.seed
        opts = FlyOptions(
            scenario=job.scenario,
            out_dir=job.out_dir,
            offline=True,
            perception=job.perception,
            model=job.model,
            duration_s=job.duration_s,
            record=False,
            fusion=job.fusion,
            companion_set=job.companion_set,
        )
        report = fly_offline(sc, opts)
        row.update(summarise_report(report))
        row["report"] = str(job.out_dir / "report.json")
    except TurbineLocError as exc:
        row["error"] = str(exc)
    except Exception as exc:  # noqa: BLE001 - one flight's crash must not end the matrix; it is reported
        log.exception("flight %s crashed", job.label)
        row["error"] = f"{type(exc).__name__}: {exc}"
    row["wall_s"] = time.perf_counter() - t0
    return row


def _worker_init(parent_pid: int) -> None:
    """In each worker: end the process when the matrix's own process is gone (killed), so that no orphaned
    flight keeps a core busy."""
    import threading

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="matrix-parent-watch", daemon=True).start()


def _limit_threads(n: int) -> None:
    try:
        import torch

        torch.set_num_threads(n)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass


def geometric_mean(values: Sequence[float | None]) -> float | None:
    """Geometric mean of the positive values (None when there are none)."""
    xs = [float(v) for v in values if v is not None and math.isfinite(v) and v > 0]
    return math.exp(sum(math.log(x) for x in xs) / len(xs)) if xs else None


def _summary_of(key: str, values: list[Any]) -> float | None:
    xs = [float(v) for v in values if v is not None and math.isfinite(v)]
    if key in WORST:
        return max(xs) if xs else None
    if key in ARITHMETIC:
        return sum(xs) / len(xs) if xs else None
    return geometric_mean(xs)


def summarise(flights: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Every column summarised per profile and over all flights (``"all"``): geometric means, except the
    fractions (arithmetic means) and the refusal time, the 3-sigma count and AP h max (the worst flight's)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for f in flights:
        groups.setdefault(f["profile"], []).append(f)
    groups["all"] = list(flights)
    out: dict[str, dict[str, Any]] = {}
    for name, rows in groups.items():
        ok = [r for r in rows if "error" not in r]
        s: dict[str, Any] = {k: _summary_of(k, [r.get(k) for r in ok]) for k, _, _ in COLUMNS}
        s["flights"] = len(rows)
        s["failed"] = len(rows) - len(ok)
        s["goals_met"] = sum(1 for r in ok if r.get("goals_met"))
        out[name] = s
    return out


def run_matrix(opts: MatrixOptions, show_progress: bool = False) -> MatrixResult:
    """Fly the matrix and write ``matrix.json`` and ``matrix.png`` under ``opts.out_dir``; ``show_progress``: a
    bar of the flights done, on a terminal (:func:`companion.progress.progress`)."""
    jobs = plan_jobs(opts)
    workers = min(opts.workers or default_workers(), len(jobs))
    t0 = time.perf_counter()
    res = MatrixResult()
    log.info("matrix: %d flights on %d worker processes", len(jobs), workers)
    rows: list[dict[str, Any] | None] = [None] * len(jobs)
    if workers == 1:
        for i, j in progress(enumerate(jobs), len(jobs), "matrix", show_progress):
            rows[i] = run_job(j)
            log.info("done %s", j.label)
    else:
        # spawn, not fork: each worker starts clean (no copied torch/GTSAM threads or locks)
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=_worker_init, initargs=(os.getpid(),)
        ) as pool:
            futures = {pool.submit(run_job, j): i for i, j in enumerate(jobs)}
            for fut in progress(as_completed(futures), len(futures), "matrix", show_progress):
                rows[futures[fut]] = fut.result()
                log.info("done %s", jobs[futures[fut]].label)
    res.flights = [r for r in rows if r is not None]
    res.summary = summarise(res.flights)
    res.wall_s = time.perf_counter() - t0
    opts.out_dir.mkdir(parents=True, exist_ok=True)
    doc = {
        "options": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(opts).items()},
        "workers": workers,
        "wall_s": res.wall_s,
        "columns": {k: h for k, h, _ in COLUMNS},
        "flights": res.flights,
        "geometric_means": res.summary,
    }
    (opts.out_dir / "matrix.json").write_text(json.dumps(doc, indent=2))
    plot_matrix(opts.out_dir / "matrix.png", res.flights)
    return res


def load_matrix(path: Path) -> dict[str, Any]:
    """A ``matrix.json`` read back (one-line error for a missing or broken file)."""
    try:
        doc: dict[str, Any] = json.loads(Path(path).read_text())
    except OSError as exc:
        raise TurbineLocError(f"{path}: cannot read: {exc.strerror}") from None
    except json.JSONDecodeError as exc:
        raise TurbineLocError(f"{path}: not a matrix JSON file: {exc.msg} at line {exc.lineno}") from None
    if not isinstance(doc, dict) or "flights" not in doc or "geometric_means" not in doc:
        raise TurbineLocError(f"{path}: not a matrix JSON file (no flights / geometric_means)")
    return doc


def format_matrix(flights: list[dict[str, Any]], summary: dict[str, dict[str, Any]]) -> str:
    """The table: one row per flight, then the geometric means per profile and overall."""

    def cell(v: Any, spec: str) -> str:
        return "n/a" if v is None else format(int(v) if spec == "d" else v, spec)

    ws = 2 + max([len("scenario"), len("mean"), *(len(str(r["scenario"])) for r in flights)])
    wp = 2 + max([len("profile"), *(len(str(r["profile"])) for r in flights), *(len(k) for k in summary)])
    head = f"{'scenario':{ws}s}{'profile':{wp}s}{'seed':>5s}" + "".join(f"{h:>10s}" for _, h, _ in COLUMNS)
    lines = [head, "-" * len(head)]
    for r in flights:
        lead = f"{r['scenario']:{ws}s}{r['profile']:{wp}s}{cell(r['seed'], 'd'):>5s}"
        if "error" in r:
            lines.append(f"{lead}  FAILED: {r['error']}")
        else:
            lines.append(lead + "".join(f"{cell(r.get(k), f):>10s}" for k, _, f in COLUMNS))
    lines.append("-" * len(head))
    for name, s in summary.items():
        lead = f"{'mean':{ws}s}{name:{wp}s}{s['flights']:>5d}"
        lines.append(lead + "".join(f"{cell(s.get(k), f):>10s}" for k, _, f in COLUMNS))
    lines.append(
        "tel/est: APE RMSE of telemetry and estimate; x: improvement; sent: fraction of the flight with estimates; "
        "NEES p (3 if honest), y (1); >95%: estimates beyond their 95 % bound; >3sig: estimates beyond 3 sigma; "
        "refused s: longest time good corrections were refused after the first lock; closed loop (profile +B, +C): "
        "AP m the autopilot's fused pose (APE RMSE), AP h max its largest horizontal error after 10 s. mean: "
        "geometric, except sent and >95% (arithmetic) and >3sig, refused s, AP h max (the worst flight)"
    )
    return "\n".join(lines)


def plot_matrix(path: Path, flights: list[dict[str, Any]]) -> None:
    """One summary figure: telemetry and estimate APE (translation, rotation) of every flight, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    ok = [f for f in flights if "error" not in f]
    labels = [f"{f['scenario']}\n{f['profile']} s{f['seed']}" for f in ok]
    x = np.arange(len(ok))
    fig, axes = plt.subplots(2, 1, figsize=(max(6.0, 0.9 * len(ok) + 2.0), 7.0), sharex=True)
    for ax, (tel, est, unit) in zip(
        axes, (("telemetry_m", "estimate_m", "m"), ("telemetry_deg", "estimate_deg", "deg")), strict=True
    ):
        tv = [f.get(tel) or np.nan for f in ok]
        ev = [f.get(est) or np.nan for f in ok]
        ax.bar(x - 0.2, tv, 0.4, label="telemetry", color="#bbbbbb")
        ax.bar(x + 0.2, ev, 0.4, label="estimate", color="#1f77b4")
        if ok and np.isfinite(np.array(tv + ev, dtype=float)).any():
            ax.set_yscale("log")
        ax.set_ylabel(f"APE RMSE [{unit}]")
        ax.grid(True, axis="y", alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    axes[0].set_title("sitl matrix: telemetry vs estimate per flight")
    axes[1].set_xticks(x)
    axes[1].set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
