"""`companion`: the onboard app and its tools (run, train, evaluate, replay, export, benchmarks)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from companion.cli._dispatch import dispatch

#: sub-command -> module implementing it (see companion.cli._dispatch for the module protocol)
COMMANDS: dict[str, str] = {
    "run": "companion.cli.cmd_run",
    "train": "companion.cli.cmd_train",
    "evaluate-cnn": "companion.cli.cmd_evaluate_cnn",
    "export-onnx": "companion.cli.cmd_export_onnx",
    "bench-cnn": "companion.cli.cmd_bench_cnn",
    "bench-graph": "companion.cli.cmd_bench_graph",
    "bench-search": "companion.cli.cmd_bench_search",
    "bench-heatmaps": "companion.cli.cmd_bench_heatmaps",
    "replay": "companion.cli.cmd_replay",
    "compare": "companion.cli.cmd_compare",
    "export": "companion.cli.cmd_export",
    "report": "companion.cli.cmd_report",
    "log-recover": "companion.cli.cmd_log_recover",
    "calibrate": "companion.cli.cmd_calibrate",
    "check": "companion.cli.cmd_check",
}


def main(argv: Sequence[str] | None = None) -> int:
    return dispatch("companion", __doc__ or "", {k: v for k, v in COMMANDS.items() if _exists(v)}, argv)


def _exists(module_name: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(module_name) is not None


if __name__ == "__main__":
    sys.exit(main())
