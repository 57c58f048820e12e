"""Inspection report of a session log: HTML page with path, errors, health, latency, detections."""

from __future__ import annotations

import argparse
from pathlib import Path

HELP = __doc__.splitlines()[0] if __doc__ else ""
#: the figures need matplotlib, which only the [report] extra installs (the onboard install leaves it out)
NEEDS_EXTRA = ("report", ("matplotlib",))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", type=Path, nargs="+",
                        help="session log (.mcap); a live sitl fly's truth.mcap may follow its session.mcap")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR",
                        help="write report.html, summary.json and the figures into DIR")


def run(args: argparse.Namespace) -> int:
    from companion.reporting import write_report

    r = write_report(args.log[0], args.out, args.log[1:])
    s = r.summary
    print(f"{r.html} ({len(r.figures)} figures), {r.summary_json}")
    err = s.get("error_vs_groundtruth")
    if err:
        print(f"{'error vs ground truth, RMSE':42s}{'position [m]':>14s}{'rotation [deg]':>16s}{'poses':>8s}")
        for name, label in (("telemetry", "GPS/IMU telemetry (raw)"),
                            ("telemetry_smoothed", "GPS/IMU telemetry smoothed by the app"),
                            ("published", "estimate (published)")):
            st = err.get(name) or {}
            if st.get("position_rmse_m") is not None:
                print(f"{label:42s}{st['position_rmse_m']:14.3f}{st['rotation_rmse_deg']:16.3f}{st['n']:8d}")
        print(f"(telemetry from {err['definitions']['telemetry_source']}; definitions in {r.summary_json.name})")
    print(f"{s['keyframes']} keyframes, {s['published_estimates']} estimates, duration {s['duration_s']:.1f} s")
    return 0
