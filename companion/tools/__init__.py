"""Offline tools: programs run on a workstation, not in flight (the pose-graph benchmark,
:mod:`companion.tools.bench_graph`). Layer: beside ``companion/app``, below ``companion/cli``."""
