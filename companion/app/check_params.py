"""What ``companion check`` says about the autopilot's external-vision parameters (pure: values in, verdicts out).

The rules are deploy/PX4.md's table and profiles (PX4 v1.14+) and deploy/ArduPilot.md's (Copter 4.1+); a value
the app's estimates would be mis-fused with is a **fail**, a legitimate but unusual choice (or one the docs call
unverified) a **warn**. A parameter that could not be read is a warn (old firmware, or a link that cannot read
parameters): the pilot checks it by hand.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass


class Level(enum.Enum):
    OK = "ok"
    WARN = "warn"
    FAIL = "fail"


@dataclass(frozen=True)
class CheckItem:
    """One line of the readiness table."""

    name: str
    level: Level
    detail: str


#: PX4 parameters read (deploy/PX4.md, "2. EKF2 parameters")
PX4_PARAMS = ("EKF2_EV_CTRL", "EKF2_GPS_CTRL", "EKF2_HGT_REF", "EKF2_EV_DELAY", "EKF2_DELAY_MAX", "EKF2_EV_NOISE_MD",
              "EKF2_EVP_NOISE", "EKF2_EVA_NOISE", "EKF2_EV_POS_X", "EKF2_EV_POS_Y", "EKF2_EV_POS_Z", "MAV_ODOM_LP")
#: ArduPilot parameters read (deploy/ArduPilot.md, "Parameters")
ARDUPILOT_PARAMS = ("VISO_TYPE", "VISO_POS_X", "VISO_POS_Y", "VISO_POS_Z", "VISO_ORIENT", "VISO_SCALE",
                    "VISO_DELAY_MS", "VISO_POS_M_NSE", "VISO_YAW_M_NSE")

Params = Mapping[str, float | None]


def _get(p: Params, name: str) -> float | None:
    v = p.get(name)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def _unread(name: str) -> CheckItem:
    return CheckItem(f"param {name}", Level.WARN, "not read: check it by hand (deploy/PX4.md, deploy/ArduPilot.md)")


def px4_items(p: Params) -> list[CheckItem]:
    """Verdicts on PX4's EKF2_EV_* and related parameters (values as read; bitmasks as integers)."""
    out: list[CheckItem] = []
    ev, gps, hgt = _get(p, "EKF2_EV_CTRL"), _get(p, "EKF2_GPS_CTRL"), _get(p, "EKF2_HGT_REF")
    if ev is None:
        out.append(_unread("EKF2_EV_CTRL"))
    else:
        e = int(ev)
        if e & ~0xF:
            out.append(CheckItem("param EKF2_EV_CTRL", Level.FAIL, f"{e}: bits above 3 are not EV controls"))
        elif e == 0:
            out.append(CheckItem("param EKF2_EV_CTRL", Level.WARN, "0: profile A (monitor), PX4 ignores the estimates"))
        elif not e & 1:
            out.append(CheckItem("param EKF2_EV_CTRL", Level.WARN, f"{e}: no horizontal position fused (bit 0)"))
        elif not e & 8:
            out.append(CheckItem("param EKF2_EV_CTRL", Level.WARN, f"{e}: EV yaw (bit 3) off: the compass, "
                                                                   "disturbed near the tower, keeps the heading"))
        else:
            out.append(CheckItem("param EKF2_EV_CTRL", Level.OK, f"{e}: position and yaw fused"))
    if gps is None:
        out.append(_unread("EKF2_GPS_CTRL"))
    else:
        g = int(gps)
        if not g & 1 and (ev is None or not int(ev) & 1):
            out.append(CheckItem("param EKF2_GPS_CTRL", Level.FAIL, f"{g}: neither GNSS (bit 0) nor EV (EKF2_EV_CTRL "
                                                                    "bit 0) gives a horizontal position"))
        elif not g & 1:
            out.append(CheckItem("param EKF2_GPS_CTRL", Level.WARN, f"{g}: profile C (turbine-anchored), unverified"))
        else:
            out.append(CheckItem("param EKF2_GPS_CTRL", Level.OK, f"{g}: GNSS lon/lat fused"))
    if hgt is None:
        out.append(_unread("EKF2_HGT_REF"))
    elif int(hgt) == 3:
        out.append(CheckItem("param EKF2_HGT_REF", Level.WARN, "3 (vision): unverified, keep 1 (GNSS) or 0 (baro)"))
    else:
        out.append(CheckItem("param EKF2_HGT_REF", Level.OK, f"{int(hgt)}"))
    delay, dmax = _get(p, "EKF2_EV_DELAY"), _get(p, "EKF2_DELAY_MAX")
    if delay is None:
        out.append(_unread("EKF2_EV_DELAY"))
    elif delay < 0 or (dmax is not None and delay > dmax):
        out.append(CheckItem("param EKF2_EV_DELAY", Level.FAIL, f"{delay:g} ms: outside 0..EKF2_DELAY_MAX "
                                                                f"({dmax:g} ms): PX4 would drop every estimate"
                             if dmax is not None else f"{delay:g} ms: negative"))
    else:
        out.append(CheckItem("param EKF2_EV_DELAY", Level.OK, f"{delay:g} ms"))
    md = _get(p, "EKF2_EV_NOISE_MD")
    if md is None:
        out.append(_unread("EKF2_EV_NOISE_MD"))
    elif int(md) != 0:
        out.append(CheckItem("param EKF2_EV_NOISE_MD", Level.WARN, f"{int(md)}: PX4 ignores the estimates' "
                                                                   "covariance (0 uses it)"))
    else:
        out.append(CheckItem("param EKF2_EV_NOISE_MD", Level.OK, "0: the estimates' covariance is used"))
    eva = _get(p, "EKF2_EVA_NOISE")
    if eva is not None and eva > 0.1 + 1e-6:
        out.append(CheckItem("param EKF2_EVA_NOISE", Level.WARN, f"{eva:g} rad: floors the heading's noise far "
                                                                 "above the app's accuracy (0.05 recommended)"))
    for axis in "XYZ":
        name = f"EKF2_EV_POS_{axis}"
        v = _get(p, name)
        if v is None:
            out.append(_unread(name))
        elif abs(v) > 1e-6:
            out.append(CheckItem(f"param {name}", Level.FAIL, f"{v:g} m: must be 0, the app refers its pose to the "
                                                              "body already ([camera.mount])"))
    odom = _get(p, "MAV_ODOM_LP")
    if odom is not None and int(odom) != 0:
        out.append(CheckItem("param MAV_ODOM_LP", Level.WARN, f"{int(odom)}: PX4 loops ODOMETRY back (bench only; "
                                                              "0 before fused flights)"))
    return out


def ardupilot_items(p: Params) -> list[CheckItem]:
    """Verdicts on ArduPilot's VISO_* parameters (deploy/ArduPilot.md)."""
    out: list[CheckItem] = []
    t = _get(p, "VISO_TYPE")
    if t is None:
        out.append(_unread("VISO_TYPE"))
    elif int(t) == 1:
        out.append(CheckItem("param VISO_TYPE", Level.OK, "1 (MAVLink)"))
    elif int(t) == 0:
        out.append(CheckItem("param VISO_TYPE", Level.FAIL, "0: visual odometry off, ArduPilot ignores the estimates"))
    else:
        out.append(CheckItem("param VISO_TYPE", Level.FAIL, f"{int(t)}: this back end re-aligns yaw and position "
                                                            "and would erase the correction; use 1 (MAVLink)"))
    for axis in "XYZ":
        name = f"VISO_POS_{axis}"
        v = _get(p, name)
        if v is not None and abs(v) > 1e-6:
            out.append(CheckItem(f"param {name}", Level.FAIL, f"{v:g} m: must be 0 (the app applied [camera.mount])"))
    o, s = _get(p, "VISO_ORIENT"), _get(p, "VISO_SCALE")
    if o is not None and int(o) != 0:
        out.append(CheckItem("param VISO_ORIENT", Level.FAIL, f"{int(o)}: must be 0, the estimate is the body's pose"))
    if s is not None and abs(s - 1.0) > 1e-6:
        out.append(CheckItem("param VISO_SCALE", Level.FAIL, f"{s:g}: must be 1"))
    d = _get(p, "VISO_DELAY_MS")
    if d is not None:
        out.append(CheckItem("param VISO_DELAY_MS", Level.OK, f"{d:g} ms (measure it: deploy/ArduPilot.md)"))
    yaw = _get(p, "VISO_YAW_M_NSE")
    if yaw is not None and yaw > 0.1 + 1e-6:
        out.append(CheckItem("param VISO_YAW_M_NSE", Level.WARN, f"{yaw:g} rad: floors the heading's noise far above "
                                                                 "the app's accuracy (0.05 recommended)"))
    return out
