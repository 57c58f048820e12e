"""`sitl`: the simulated world: synthetic camera, datasets, mock autopilot flights, paper evaluation."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from companion.cli._dispatch import dispatch

#: sub-command -> module implementing it (see companion.cli._dispatch for the module protocol)
COMMANDS: dict[str, str] = {
    "gallery": "sitl.cmd_gallery",
    "bench-render": "sitl.cmd_bench_render",
    "synth-data": "sitl.cmd_synth_data",
    "paper-eval": "sitl.cmd_paper_eval",
    "fly": "sitl.cmd_fly",
    "matrix": "sitl.cmd_matrix",
    "autopilot": "sitl.cmd_autopilot",
    "soak": "sitl.cmd_soak",
}


def main(argv: Sequence[str] | None = None) -> int:
    import importlib.util

    available = {k: v for k, v in COMMANDS.items() if importlib.util.find_spec(v) is not None}
    return dispatch("sitl", __doc__ or "", available, argv)


if __name__ == "__main__":
    sys.exit(main())
