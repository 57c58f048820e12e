"""Evaluate skeleton CNNs (with / without priors): MSE, landmark errors, PCK, line errors, Fig. 5/6-like PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""
#: the figures need matplotlib, which only the [report] extra installs (the onboard install leaves it out)
NEEDS_EXTRA = ("report", ("matplotlib",))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", type=Path, required=True, help="with-prior checkpoint")
    parser.add_argument("--no-prior-model", type=Path, help="RGB-only checkpoint for the ablation")
    parser.add_argument(
        "--data",
        type=Path,
        action="append",
        default=[],
        metavar="DIR",
        help="synthetic test set folder (annotations.json), repeatable",
    )
    parser.add_argument("--coco", type=Path, help="labelled photos: COCO-keypoints file")
    parser.add_argument("--images", type=Path, help="folder the --coco file_name entries are relative to")
    parser.add_argument("--split", type=Path, help="evaluate only the 'val' photos of this split file")
    parser.add_argument("--out", type=Path, required=True, help="output folder (metrics.json, figures)")
    parser.add_argument("--seed", type=int, help="seed of the prior perturbations")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar (none either off a terminal)")


def run(args: argparse.Namespace) -> int:
    from companion.perception.evaluate import EvalConfig, evaluate_to_dir

    cfg = EvalConfig() if args.seed is None else EvalConfig(seed=args.seed)
    res = evaluate_to_dir(
        args.model,
        args.out,
        args.no_prior_model,
        tuple(args.data),
        args.coco,
        args.images,
        args.split,
        cfg,
        show_progress=not args.no_progress,
    )
    for name, s in res["sets"].items():
        print(f"{name}:")
        for key in ("with_prior", "no_prior"):
            if key not in s:
                continue
            m = s[key]
            lm = m["landmarks"]["all"]
            med = "n/a" if lm["median_px"] is None else f"{lm['median_px']:.2f}"
            print(
                f"  {key:10s} MSE {m['mse']:.6f}  landmark median {med} px  PCK@3 {lm['pck@3']}  "
                f"PCK@10 {lm['pck@10']}  "
                + "  ".join(f"{k} found {v['found']}" for k, v in m["lines"].items() if v["found"] is not None)
            )
        if s.get("prior_mse_improvement") is not None:
            print(f"  prior improves MSE by {100 * s['prior_mse_improvement']:.1f} %")
    print(f"wrote {args.out / 'metrics.json'}")
    return 0
