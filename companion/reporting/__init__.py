"""Reading a session log for people: run comparison (``companion compare``) and the inspection report
(``companion report``).

* :func:`load_run` -> :class:`RunData`: the small topics of a session (poses, keyframes, health, estimates
  sent, turbine skeleton), no images.
* :func:`compare_runs` -> :class:`Comparison` of two sessions: keyframes matched by frame time, the
  position / rotation difference of their optimised poses, each run's error against ground truth (when the
  log has ``/pose/groundtruth``), correspondences found and timing; :func:`write_comparison` writes
  ``compare.json`` and ``compare.png``.
* :func:`write_report` -> :class:`ReportResult`: ``report.html`` (self-contained: figures embedded as PNG
  data, also written alongside), ``summary.json`` and the figures: path in 3D around the turbine, error
  (ground truth) or published covariance over time, health timeline, keyframe latency histogram,
  detections per keyframe, and a few keyframes with their correspondences drawn on the camera frame.

Errors against ground truth: the ground truth (logged at frame times) is interpolated to each pose's own
time (lerp / slerp); no alignment (every track is ``T_world_body`` in the same local NED frame). Times in
figures are seconds since the session's first record. Plots use matplotlib's Agg backend.

Modules: :mod:`.runs` (loading, errors, metrics), :mod:`.compare`, :mod:`.report`; everything public is here.
"""

from companion.reporting.compare import Comparison, KeyframePair, compare_runs, match_times, write_comparison
from companion.reporting.report import ReportResult, summarise, write_report
from companion.reporting.runs import (
    BASELINE_DEFINITIONS,
    ErrorSeries,
    RunData,
    RunMetrics,
    Track,
    error_series,
    load_run,
    publish_rate_hz,
    run_metrics,
)

__all__ = [
    "BASELINE_DEFINITIONS", "Comparison", "ErrorSeries", "KeyframePair", "ReportResult", "RunData", "RunMetrics",
    "Track", "compare_runs", "error_series", "load_run", "match_times", "publish_rate_hz", "run_metrics", "summarise",
    "write_comparison", "write_report",
]
