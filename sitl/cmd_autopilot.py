"""Run the PX4-like mock autopilot (MAVLink 2 over UDP) until Ctrl-C, SIGTERM or --duration.

It sends to the companion's ``udpin`` address (``--host``/``--port``, PX4 SITL's 14540 by default),
flies a simple test pattern (``hover`` or ``circle``; the full inspection flight is ``sitl fly``),
prints a line per second with what it received, and a summary at the end.
Example: ``sitl autopilot --port 14540 --pattern circle --fusion`` next to
``companion run --config deploy/sitl.toml``.
"""

from __future__ import annotations

import argparse
import math
import signal
import threading
import time

from companion.core.frames import GeodeticPoint
from companion.errors import ConfigError


def _home(text: str) -> GeodeticPoint:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--home must be LAT,LON,ALT in degrees and metres, got {text!r}") from exc
    return GeodeticPoint(lat, lon, alt)


def _move(text: str) -> tuple[float, float, float]:
    try:
        at_s, north_m, east_m = (float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--origin-move must be AT_S,NORTH_M,EAST_M, got {text!r}") from exc
    return at_s, north_m, east_m


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="companion address to send to (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=14540, help="companion UDP port (default 14540)")
    parser.add_argument("--home", type=_home, default=None, help="home LAT,LON,ALT (deg, deg, m AMSL)")
    parser.add_argument("--pattern", choices=("hover", "circle"), default="hover", help="test flight pattern")
    parser.add_argument("--altitude", type=float, default=20.0, help="flight altitude above home, m")
    parser.add_argument("--radius", type=float, default=10.0, help="circle radius, m")
    parser.add_argument("--period", type=float, default=60.0, help="circle period, s")
    parser.add_argument("--duration", type=float, default=0.0, help="stop after this many seconds (0: run on)")
    parser.add_argument("--fusion", action="store_true", help="fuse received vision estimates (emulated EKF2)")
    parser.add_argument("--px4-rates", action="store_true", help="PX4's onboard-mode stream rates (heavier)")
    parser.add_argument("--wrong-params", action="store_true",
                        help="mis-configured EKF2 parameters (EKF2_EV_POS_X 0.12 m, EKF2_EV_DELAY 250 ms): "
                             "what companion check must refuse")
    parser.add_argument("--origin-delay-s", type=float, default=0.0,
                        help="set the EKF origin this long after start (PX4: the first GNSS fix); inf: never")
    parser.add_argument("--origin-move", type=_move, action="append", default=[], metavar="AT_S,NORTH_M,EAST_M",
                        help="move the EKF origin AT_S s after start by NORTH_M, EAST_M from home (repeatable)")


def run(args: argparse.Namespace) -> int:
    from companion.core.frames import ned_to_geodetic
    from sitl.ekf_fusion import FusionConfig, VisionFusion
    from sitl.mock_autopilot import (
        DEFAULT_PARAMS,
        WRONG_PARAMS,
        MockAutopilot,
        MockAutopilotConfig,
        OriginMove,
        StreamRates,
        VehicleState,
        circle_state,
        constant_state,
    )

    if not args.altitude > 0 or not math.isfinite(args.altitude):
        raise ConfigError(f"--altitude must be > 0, got {args.altitude}")
    kw = {"home": args.home} if args.home is not None else {}
    home = args.home or MockAutopilotConfig().home
    moves = tuple(OriginMove(at, ned_to_geodetic((n, e, 0.0), home)) for at, n, e in args.origin_move)
    delay = args.origin_delay_s if math.isfinite(args.origin_delay_s) else 1e9
    config = MockAutopilotConfig(host=args.host, port=args.port,
                                 rates=StreamRates.px4_onboard() if args.px4_rates else StreamRates(),
                                 params=dict(WRONG_PARAMS if args.wrong_params else DEFAULT_PARAMS),
                                 origin_delay_s=max(0.0, delay), origin_moves=moves, **kw)
    if args.pattern == "circle":
        if not (args.radius > 0 and args.period > 0):
            raise ConfigError("--radius and --period must be > 0")
        state_fn = circle_state((0.0, 0.0, -args.altitude), args.radius, args.period)
    else:
        state_fn = constant_state(VehicleState.hover((0.0, 0.0, -args.altitude)))
    fusion = VisionFusion(FusionConfig.from_px4_params(config.params)) if args.fusion else None

    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    ap = MockAutopilot(state_fn, config, fusion=fusion)
    t0 = time.monotonic()
    last_n = 0
    try:
        with ap:
            print(f"mock autopilot -> udp {args.host}:{args.port} (home {config.home.lat_deg:.7f}, "
                  f"{config.home.lon_deg:.7f}, {config.home.alt_m:.1f} m), pattern {args.pattern}; Ctrl-C stops")
            while not stop.wait(1.0):
                if ap.error is not None:
                    break
                est = ap.estimates()
                peers = ", ".join(f"{s}/{c}" for s, c in sorted(ap.companions())) or "none"
                line = (f"t={time.monotonic() - t0:6.1f} s  companions: {peers}  "
                        f"estimates: {len(est)} (+{len(est) - last_n})")
                if est:
                    p = est[-1].pos_m
                    line += f"  last {est[-1].message.value} ({p[0]:.2f}, {p[1]:.2f}, {p[2]:.2f}) m"
                if fusion is not None:
                    d = fusion.correction_ned_m
                    line += f"  fusion correction ({d[0]:.2f}, {d[1]:.2f}, {d[2]:.2f}) m"
                print(line, flush=True)
                last_n = len(est)
                if args.duration and time.monotonic() - t0 >= args.duration:
                    break
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
    elapsed = time.monotonic() - t0
    est = ap.estimates()
    texts = ap.status_texts()
    print(f"ran {elapsed:.1f} s: {len(est)} vision estimates ({len(est) / max(elapsed, 1e-9):.1f} Hz), "
          f"{len(texts)} status texts, received {ap.received_counts()}")
    for t in texts[-5:]:
        print(f"  STATUSTEXT severity {t.severity}: {t.text}")
    if ap.error is not None:
        print(f"sitl autopilot: error: {ap.error}")
        return 1
    return 0
