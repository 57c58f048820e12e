"""First lock and re-lock: the real pipeline (renderer frames, active search, iSAM2) with the publisher's
correction filter and health, from a large GPS/IMU offset and after a step of it.

Oracle heatmaps (the renderer's exact skeleton) keep each test to seconds; the CNN's own errors are the offline
flights' business (``sitl fly --offline``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.app.perception import OraclePerception, PerceptionConfig
from companion.app.pipeline import KeyframeOutput, LocalisationPipeline
from companion.app.publisher import EstimatePublisher
from companion.core.frames import Pose, so3_exp
from companion.core.health import HealthInputs
from companion.io.config import load_config
from companion.io.frame_source import Frame
from sitl.companion_config import write_companion_config
from sitl.scenario import load_scenario
from sitl.sim_camera import SimCamera

#: A standard GNSS and a compass near the tower at first fix: 4 m (north-east-down) and 3 deg of heading.
OFFSET = Pose(so3_exp([0.0, 0.0, np.radians(3.0)]), [2.5, -2.5, 2.0])
#: The default flight's stretch from the tower's top over the hub (hub and blades in view).
T0_US, FPS = 26_000_000, 10
#: ``[graph]`` without its three defaults for real GNSS/INS errors (``telemetry_gauss_markov``,
#: ``relock_from_images``, ``odom_cauchy_k``; results/matrix/README.md): a Gaussian chain of inflated priors.
GAUSSIAN: dict[str, object] = {"telemetry_gauss_markov": False, "relock_from_images": False, "odom_cauchy_k": "none"}


def _setup(tmp_path: Path, **graph: object) -> tuple[LocalisationPipeline, EstimatePublisher, SimCamera]:
    sc = load_scenario("onshore_default")
    cfg = load_config(
        write_companion_config(
            tmp_path / "c.toml",
            sc,
            mavlink_url="udpin://127.0.0.1:14540",
            camera_url="tcp://127.0.0.1:5600",
            extra={"graph": dict(graph)} if graph else None,
        )
    )
    sk = cfg.turbine.skeleton(cfg.search.s_tower, cfg.search.s_hub, cfg.search.s_blade)
    pipe = LocalisationPipeline.from_config(cfg, OraclePerception(PerceptionConfig(), cfg.camera, sk))
    return pipe, EstimatePublisher(cfg.filter, cfg.health), SimCamera(sc)


def _fly(pipe: LocalisationPipeline, pub: EstimatePublisher, cam: SimCamera, offset_at, seconds: float):
    """Frames from T0_US at FPS with telemetry = truth moved by ``offset_at(t)``; per frame (t, error m, error
    deg, sent sigma m or None)."""
    rows = []
    for k in range(int(seconds * FPS)):
        t = T0_US + k * 1_000_000 // FPS
        truth = cam.trajectory.pose_at(t)
        C = offset_at(t)
        tel = Pose(C.R.T @ truth.R, truth.t - C.t)
        f = cam.frame_at(t)
        out = pipe.process(Frame(t, k, f.rgb, None, {"T_world_cam": f.T_world_cam.as_matrix().tolist()}), tel)
        if isinstance(out, KeyframeOutput):
            verdict = pub.on_keyframe(out, HealthInputs(t, 0.0, 0.0, pipe.prior_visible_fraction(out.T_world_body)))
            if verdict.health.reinitialise:
                pipe.reinitialise(pub.reinit_seed(t, tel))
        est = pub.estimate(t, tel)
        if est is None:
            rows.append((t, None, None, None))
            continue
        d_pos, d_rot = est.T_world_body.distance_to(truth)
        rows.append((t, d_pos, np.degrees(d_rot), float(np.sqrt(np.max(np.diag(est.covariance_6x6)[:3])))))
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("graph", [{}, GAUSSIAN], ids=["defaults", "gaussian"])
def test_first_lock_from_4_m_and_3_deg(tmp_path: Path, graph: dict[str, object]):
    pipe, pub, cam = _setup(tmp_path, **graph)
    rows = _fly(pipe, pub, cam, lambda t: OFFSET, 8.0)
    sent = [r for r in rows if r[1] is not None]
    assert sent, "never locked"
    # locked within the first seconds, onto the turbine (not a blade or the other side of the tower) ...
    assert sent[0][0] - T0_US < 3_000_000
    last = sent[-10:]
    assert all(r[1] < 0.4 and r[2] < 0.3 for r in last), last
    # ... and nothing sent claimed more than it knew: every estimate within 3 sigma per axis (3D: sqrt(3) * 3)
    assert all(r[1] < 3.0 * np.sqrt(3.0) * r[3] for r in sent), [r for r in sent if r[1] >= 3 * np.sqrt(3) * r[3]]


@pytest.mark.slow
@pytest.mark.parametrize(
    "graph",
    [GAUSSIAN, {**GAUSSIAN, "relock_from_images": True}, {}],
    ids=["gaussian", "gaussian-from-images", "defaults"],
)
def test_relock_after_a_2_m_step(tmp_path: Path, graph: dict[str, object]):
    """A 2 m vertical step of the GPS/IMU position (satellites lost or gained) while tracking. With a Gaussian
    chain it carries the step, the graph's gate then refuses the images that disagree with it, the pipeline
    restarts the graph (``relock_after_refusals``: at the bare GPS/IMU pose, or at the refused images'
    correction) and the images place it again; with the defaults' Cauchy loss the images may break the chain
    at the step instead (no re-lock needed). Either way within 0.3 m 3 s after the step, and nothing sent
    meanwhile claims more than it knows (the sending may stop while the new graph's covariance is wider
    than a GNSS fix's)."""
    small = Pose(so3_exp([0.0, 0.0, np.radians(0.5)]), [0.5, -0.3, 0.2])
    stepped = Pose(small.R, small.t + np.array([0.0, 0.0, 2.0]))
    t_step = T0_US + 4_000_000
    pipe, pub, cam = _setup(tmp_path, **graph)
    rows = _fly(pipe, pub, cam, lambda t: small if t < t_step else stepped, 7.5)
    before = [r for r in rows if r[0] < t_step and r[1] is not None]
    assert before and before[-1][1] < 0.3
    if pipe.graph_config.odom_cauchy_k is None:
        assert pipe.relocks == 1
    else:
        assert pipe.relocks <= 1
    after = [r for r in rows if r[0] >= t_step + 3_000_000]
    assert after and all(r[1] is not None and r[1] < 0.3 for r in after), after
    sent = [r for r in rows if r[1] is not None]
    assert all(r[1] < 3.0 * np.sqrt(3.0) * r[3] for r in sent), [r for r in sent if r[1] >= 3 * np.sqrt(3) * r[3]]


@pytest.mark.slow
def test_a_step_the_gate_accepts_breaks_the_chain_with_the_cauchy_loss(tmp_path: Path):
    """A 2 m horizontal step (an EKF position reset) on a 2 m vertical first-fix offset: the gate accepts the
    images (the correction is within the prediction's covariance), so there is no re-lock; with a Gaussian
    relative motion the chain carried the step and the estimate stayed 1.3-2.5 m and ~1 deg off for 3 s
    with a 0.2-0.4 m sigma (confidently wrong); with the Cauchy loss on the relative motion alone but a
    Gaussian Gauss-Markov factor, 1.0-1.1 m; with one loss on the relative motion's 6-D residual, the step's
    keyframe took 1.7 deg of yaw. With the defaults (``odom_cauchy_k`` on the relative motion's translation
    and rotation and on the Gauss-Markov transition) the images break the chain at the step: within 0.4 m
    3 s after it, and never beyond 3 sigma per axis."""
    base = Pose(so3_exp([0.0, 0.0, np.radians(0.5)]), [0.5, -0.3, 2.0])
    stepped = Pose(base.R, base.t + np.array([1.4, 1.4, 0.0]))
    t_step = T0_US + 4_000_000
    pipe, pub, cam = _setup(tmp_path)
    g = pipe.graph_config
    assert g.odom_cauchy_k is not None and g.telemetry_gauss_markov and g.telemetry_sigma_translation_m
    rows = _fly(pipe, pub, cam, lambda t: base if t < t_step else stepped, 7.5)
    after = [r for r in rows if r[0] >= t_step + 3_000_000]
    assert after and all(r[1] is not None and r[1] < 0.4 for r in after), after
    sent = [r for r in rows if r[1] is not None]
    assert all(r[1] < 3.0 * np.sqrt(3.0) * r[3] for r in sent), [r for r in sent if r[1] >= 3 * np.sqrt(3) * r[3]]
