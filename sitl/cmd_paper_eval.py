"""Run the paper's simulated evaluation (IV-B): noise sweep, pre/post errors, JSON + Fig. 7/8 plots."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(s) for s in text.split(",") if s.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--quick", action="store_true", help="a 2x2 grid, one seed, the first 60 keyframes: the tower climb (seconds)"
    )
    parser.add_argument("--out", type=Path, default=Path("paper_eval_out"), help="output folder")
    parser.add_argument("--seeds", type=int, help="seeds per cell (default 3; quick 1)")
    parser.add_argument("--translation-noise", type=_floats, help="per-node translation noise grid, m")
    parser.add_argument("--rotation-noise", type=_floats, help="per-node rotation noise grid, deg")
    parser.add_argument("--max-keyframes", type=int, help="keep only the first N inspection keyframes")
    parser.add_argument(
        "--line-residual",
        choices=["point_to_point", "point_to_line"],
        help="line residual of the main sweeps",
    )
    parser.add_argument("--no-compare", action="store_true", help="skip the other-line-residual sweep")
    parser.add_argument("--batch-keyframes", type=int, help="length of the iSAM2-vs-batch flight (0: skip)")
    parser.add_argument("--jobs", type=int, default=1, help="flights run in this many processes (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from companion.core.factors import LineResidual
    from sitl.paper_eval import PaperEvalConfig, quick_config, run_paper_eval

    cfg = quick_config() if args.quick else PaperEvalConfig()
    changes: dict[str, object] = {}
    if args.seeds is not None:
        changes["seeds"] = args.seeds
    if args.translation_noise:
        changes["translation_noise_m"] = args.translation_noise
    if args.rotation_noise:
        changes["rotation_noise_deg"] = args.rotation_noise
    if args.max_keyframes is not None:
        changes["max_keyframes"] = args.max_keyframes
    if args.no_compare:
        changes["compare_line_residuals"] = False
    if args.batch_keyframes is not None:
        changes["batch_keyframes"] = args.batch_keyframes
    if args.line_residual:
        changes["graph"] = replace(cfg.graph, line_residual=LineResidual(args.line_residual))
    cfg = replace(cfg, **changes)  # type: ignore[arg-type]
    from companion.progress import write

    jobs = max(1, args.jobs)
    res = run_paper_eval(cfg, args.out, progress=write, jobs=jobs, show_progress=not args.no_progress)
    print(f"\n{res.n_keyframes} keyframes ({res.path_length_m:.0f} m) per flight, {res.wall_s:.0f} s")
    for sw in res.sweeps:
        print(f"\n{sw.name} ({sw.line_residual}): mean error per cell, input -> online / final")
        print(
            f"  {'noise/node':>14s} {'input m':>9s} {'deg':>7s} {'online m':>9s} {'deg':>7s} "
            f"{'final m':>9s} {'deg':>7s} {'x':>6s}"
        )
        for c in sw.cells:
            print(
                f"  {c.translation_noise_m:5.3f} m {c.rotation_noise_deg:4.1f}d {c.input_translation_m:9.3f} "
                f"{c.input_rotation_deg:7.2f} {c.online_translation_m:9.4f} {c.online_rotation_deg:7.3f} "
                f"{c.final_translation_m:9.4f} {c.final_rotation_deg:7.3f} {c.online_improvement:6.0f}"
            )
    if res.agreement is not None:
        a = res.agreement
        print(
            f"\niSAM2 vs batch GN ({a.n_keyframes} keyframes): max online difference "
            f"{a.max_online_translation_diff_m:.2e} m {a.max_online_rotation_diff_deg:.2e} deg; "
            f"solve p50 {a.isam2_solve_ms_p50:.1f} vs {a.batch_solve_ms_p50:.1f} ms"
        )
    for name, g in res.goals.items():
        if name != "targets":
            print(f"goal {name}: online {g['online_cells_met']} cells, final {g['final_cells_met']} cells")
    print(f"wrote {args.out}/paper_eval.json and {len(res.figures)} figures")
    return 0
