"""OriginWatch: when the app may send, and when its frame is new (no I/O: samples and times in)."""

from __future__ import annotations

from companion.app.origin_watch import OriginState, OriginWatch
from companion.core.frames import GeodeticPoint, ned_to_geodetic
from companion.core.origin import EkfOrigin, OriginConfig, TurbineSite

HOME = GeodeticPoint(53.5506, 8.5867, 5.0)
SITE = TurbineSite(base_geodetic=ned_to_geodetic((60.0, 20.0, 0.0), HOME))


def twice(w: OriginWatch, p: GeodeticPoint, t: int) -> list[str]:
    return [e.kind for e in w.on_origin(EkfOrigin(p, t)) + w.on_origin(EkfOrigin(p, t + 1))]


def test_nothing_may_be_sent_before_an_origin_then_a_first_frame() -> None:
    w = OriginWatch(OriginConfig(), SITE)
    assert not w.send_allowed and w.turbine_base_ned_m() is None and "no EKF origin" in w.reason
    assert [e.kind for e in w.on_origin(EkfOrigin(HOME, 1))] == ["candidate"]
    assert not w.send_allowed and w.request_due(1)  # reported once: asked again at once
    ev = w.on_origin(EkfOrigin(HOME, 2))
    assert [e.kind for e in ev] == ["set"] and ev[0].new_epoch
    assert w.send_allowed and w.epoch == 1


def test_one_stray_origin_moves_nothing() -> None:
    w = OriginWatch(OriginConfig(), SITE)
    twice(w, HOME, 1)
    stray = ned_to_geodetic((500.0, 0.0, 0.0), HOME)
    assert [e.kind for e in w.on_origin(EkfOrigin(stray, 3))] == ["candidate"]
    assert not w.send_allowed  # paused for the round trip
    assert [e.kind for e in w.on_origin(EkfOrigin(HOME, 4))] == ["confirmed"]  # the autopilot's answer
    assert w.send_allowed and w.epoch == 1 and w.origin == HOME


def test_a_link_loss_pauses_until_confirmed_and_a_moved_origin_starts_a_new_frame() -> None:
    w = OriginWatch(OriginConfig(), SITE)
    twice(w, HOME, 1)
    assert [e.kind for e in w.on_link(2, False)] == ["doubted"]
    assert w.state is OriginState.CONFIRMING and not w.send_allowed and w.request_due(2)
    assert [e.kind for e in w.on_origin(EkfOrigin(HOME, 3))] == ["confirmed"]
    assert w.send_allowed and w.epoch == 1  # the same frame: nothing to re-initialise
    moved = ned_to_geodetic((25.0, -18.0, 0.0), HOME)
    assert [e.kind for e in w.on_origin(EkfOrigin(moved, 4))] == ["candidate"]
    ev = w.on_origin(EkfOrigin(moved, 5))
    assert [e.kind for e in ev] == ["changed"] and "moved 30.8 m" in ev[0].text
    assert w.epoch == 2 and w.changes == 1
    assert abs(w.turbine_base_ned_m()[0] - 35.0) < 1e-3  # type: ignore[index]


def test_an_ekf_reset_pauses_unless_configured_off() -> None:
    w = OriginWatch(OriginConfig(), SITE)
    twice(w, HOME, 1)
    ev = w.on_reset(2)
    assert [e.kind for e in ev] == ["doubted"] and not ev[0].statustext and not w.send_allowed  # log only
    ev = w.on_origin(EkfOrigin(HOME, 3))
    assert [e.kind for e in ev] == ["confirmed"] and not ev[0].statustext and w.send_allowed
    off = OriginWatch(OriginConfig(confirm_after_reset=False), SITE)
    twice(off, HOME, 1)
    assert off.on_reset(2) == [] and off.send_allowed


def test_a_home_far_from_the_origin_warns() -> None:
    far = OriginWatch(OriginConfig(home_mismatch_warn_m=5.0), SITE, home=ned_to_geodetic((6.0, 0.0, 0.0), HOME))
    assert twice(far, HOME, 1) == ["candidate", "set", "home_mismatch"]
    near = OriginWatch(OriginConfig(home_mismatch_warn_m=5.0), SITE, home=ned_to_geodetic((4.0, 0.0, 0.0), HOME))
    assert twice(near, HOME, 1) == ["candidate", "set"]


def test_requests_are_paced() -> None:
    w = OriginWatch(OriginConfig(request_interval_s=10.0, retry_interval_s=1.0), SITE)
    assert w.request_due(0)
    w.requested(0)
    assert not w.request_due(500_000) and w.request_due(1_000_000)  # unknown: every second
    twice(w, HOME, 1)
    w.requested(1_000_000)
    assert not w.request_due(5_000_000) and w.request_due(11_000_000)  # known: every 10 s
