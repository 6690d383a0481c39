"""IBVS law, frames and saturation (docs/design.md step 7, paper Sec. II-E)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evland3d.config import IbvsConfig
from evland3d.execution.ibvs import (
    ServoCommand,
    VisualServo,
    camera_to_body,
    ibvs_velocity,
    interaction_matrix,
    normalise,
    saturate,
)
from evland3d.geometry.camera import project
from evland3d.geometry.frames import DEFAULT_MOUNT, rotation_world_body
from evland3d.sim.depth_camera import D435_848

K = D435_848
R_BC = DEFAULT_MOUNT[:3, :3]


def pixel_of(P_cam) -> np.ndarray:
    return np.array([K.fx * P_cam[0] / P_cam[2] + K.cx, K.fy * P_cam[1] / P_cam[2] + K.cy])


# ---------------------------------------------------------------------------
# interaction matrix and law


def test_interaction_matrix_matches_finite_difference_of_projection():
    rng = np.random.default_rng(0)
    for _ in range(50):
        P = np.array([rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(0.5, 8.0)])  # camera frame
        v = rng.normal(size=3)
        s = P[:2] / P[2]
        L = interaction_matrix(s, P[2])
        h = 1e-6
        # the camera translates by v*h: the (static) point moves by -v*h in the camera frame
        Pp, Pm = P - v * h, P + v * h
        s_dot = (Pp[:2] / Pp[2] - Pm[:2] / Pm[2]) / (2 * h)
        np.testing.assert_allclose(L @ v, s_dot, rtol=1e-6, atol=1e-8)
    np.testing.assert_array_equal(interaction_matrix((0.1, -0.2), 2.0), [[-0.5, 0.0, 0.05], [0.0, -0.5, -0.1]])


@pytest.mark.parametrize("bad", [((0.0, 0.0), 0.0), ((0.0, 0.0), -1.0), ((np.nan, 0.0), 1.0), ((0.0, 0.0), np.inf)])
def test_interaction_matrix_rejects_bad_input(bad):
    with pytest.raises(ValueError):
        interaction_matrix(*bad)


def test_law_equals_minus_gain_pinv_L_e():
    rng = np.random.default_rng(1)
    for _ in range(100):
        c = rng.uniform([-200, -200], [K.width + 200, K.height + 200])
        Z = rng.uniform(0.2, 20.0)
        s_star = rng.uniform(-0.2, 0.2, size=2) if rng.random() < 0.5 else np.zeros(2)
        s = normalise(c, K)
        expect = -0.8 * np.linalg.pinv(interaction_matrix(s, Z)) @ (s - s_star)
        np.testing.assert_allclose(ibvs_velocity(c, K, Z, 0.8, s_star), expect, rtol=1e-9, atol=1e-12)
    # centred feature: no motion at all
    np.testing.assert_array_equal(ibvs_velocity((K.cx, K.cy), K, 3.0, 0.8), np.zeros(3))
    with pytest.raises(ValueError):
        ibvs_velocity((np.nan, 1.0), K, 3.0, 0.8)
    with pytest.raises(ValueError):
        ibvs_velocity((1.0, 1.0), K, 0.0, 0.8)
    with pytest.raises(ValueError):
        ibvs_velocity((1.0, 1.0), K, 1.0, 0.0)


def _simulate_point(velocity_cam, P0, dt, n_steps, stop_z=None):
    """Errors |s| of a static point under camera velocities ``velocity_cam(pixel, P) -> v_cam``."""
    P = np.array(P0, float)
    errs = [np.linalg.norm(P[:2] / P[2])]
    for _ in range(n_steps):
        v = velocity_cam(pixel_of(P), P)
        P = P - v * dt
        errs.append(np.linalg.norm(P[:2] / P[2]))
        if stop_z is not None and P[2] < stop_z:
            break
    return np.array(errs), P


def test_pure_law_converges_exponentially():
    P0 = (0.9, -0.6, 3.0)  # about 127 px right, 85 px up at 848x480
    errs, _ = _simulate_point(lambda px, P: ibvs_velocity(px, K, P[2], 0.8), P0, dt=0.01, n_steps=800)
    assert np.all(np.diff(errs) < 0)
    assert errs[-1] < 0.01 * errs[0]
    # e_dot = -lambda e: after t = 1 s the error is exp(-0.8) of the start (first-order in dt)
    assert errs[100] / errs[0] == pytest.approx(math.exp(-0.8), rel=0.01)


@pytest.mark.parametrize("feedforward", [True, False])
def test_servo_aligns_then_descends_with_monotone_error(feedforward):
    servo = VisualServo(K, descent_feedforward=feedforward)
    ground_z = 4.0
    P0 = (1.2, 0.8, ground_z)  # the site, in the camera frame: 1.2 m right, 0.8 m behind

    def vel(px, P):
        cmd = servo.step(px, P[2], P[2])  # camera at the body origin: height = depth
        return R_BC.T @ cmd.v_body_frd  # back to the camera frame

    errs, P = _simulate_point(vel, P0, dt=0.01, n_steps=6000, stop_z=0.3)
    assert P[2] < 0.3  # it got down
    assert np.all(np.diff(errs) <= 1e-12)  # monotone
    assert errs[-1] < 0.01 * errs[0]
    v = servo.velocity_history
    assert np.all(np.hypot(v[:, 0], v[:, 1]) <= 0.25 + 1e-12) and np.all(np.abs(v[:, 2]) <= 0.30 + 1e-12)
    hist = servo.history
    # no descent before the first aligned step, and every descending step is aligned
    first_aligned = next(i for i, c in enumerate(hist) if c.aligned)
    assert first_aligned > 0 and not any(c.descend for c in hist[:first_aligned])
    assert all(c.aligned for c in hist if c.descend)
    assert servo.error_history.shape == (len(hist),)


def test_descent_gating_and_slow_down_near_ground():
    servo = VisualServo(K, align_tol=0.05, slow_height_m=1.5, slow_fraction=0.5)
    centred = servo.step((K.cx, K.cy), 3.0, 3.0)
    assert centred.aligned and centred.descend and centred.v_body_frd[2] == pytest.approx(0.30)
    low = servo.step((K.cx, K.cy), 1.0, 1.0)
    assert low.descend and low.v_body_frd[2] == pytest.approx(0.15)
    off = servo.step((K.cx + 0.1 * K.fx, K.cy), 3.0, 3.0)  # |e| = 0.1 > tol: hold altitude
    assert not off.aligned and not off.descend and off.v_body_frd[2] == 0.0
    assert off.v_body_frd[1] > 0
    unknown = servo.step((K.cx, K.cy), 3.0, float("nan"))  # unknown height: cautious speed
    assert unknown.v_body_frd[2] == pytest.approx(0.15)
    # the raw law's z (a climb) is never flown
    assert ibvs_velocity((K.cx + 0.1 * K.fx, K.cy), K, 3.0, 0.8)[2] < 0


# ---------------------------------------------------------------------------
# frames and signs


def test_default_mount_mapping():
    np.testing.assert_array_equal(camera_to_body((1, 0, 0)), (0, 1, 0))  # image right = body right
    np.testing.assert_array_equal(camera_to_body((0, 1, 0)), (-1, 0, 0))  # image down = body backwards
    np.testing.assert_array_equal(camera_to_body((0, 0, 1)), (0, 0, 1))  # optical axis = body down
    np.testing.assert_array_equal(camera_to_body((0, 0, 1), np.eye(3)), (0, 0, 1))
    with pytest.raises(ValueError):
        camera_to_body((1, 0, 0), np.eye(2))


def test_target_right_moves_right_target_up_moves_forward():
    servo = VisualServo(K)
    right = servo.step((K.cx + 100, K.cy), 3.0, 3.0).v_body_frd
    assert right[1] > 0 and abs(right[0]) < 1e-12
    up = servo.step((K.cx, K.cy - 100), 3.0, 3.0).v_body_frd
    assert up[0] > 0 and abs(up[1]) < 1e-12
    left_down = servo.step((K.cx - 50, K.cy + 50), 3.0, 3.0).v_body_frd
    assert left_down[1] < 0 and left_down[0] < 0


def test_signs_agree_with_the_simulated_vehicle_and_camera():
    """A ground point to the right of / ahead of the vehicle: image position and command, via the sim's frames."""
    pos = np.array([1.0, 2.0, 3.0])  # world NWU
    for yaw in (0.0, 0.7, -2.0):
        R_wb = rotation_world_body(0.0, 0.0, yaw)
        T_wb = np.eye(4)
        T_wb[:3, :3], T_wb[:3, 3] = R_wb, pos
        T_wc = T_wb @ DEFAULT_MOUNT
        servo = VisualServo(K)
        for offset_body, axis in (((0.0, 0.8, 3.0), 1), ((0.8, 0.0, 3.0), 0)):  # right, ahead (FRD)
            target = pos + R_wb @ np.array(offset_body)
            px = project(target, T_wc, K)
            cmd = servo.step(px, 3.0, 3.0).v_body_frd
            assert cmd[axis] > 0 and abs(cmd[1 - axis]) < 1e-9
        ahead_px = project(pos + R_wb @ np.array([0.8, 0.0, 3.0]), T_wc, K)
        assert ahead_px[1] < K.cy  # ahead = towards the image top


# ---------------------------------------------------------------------------
# saturation and robustness


def test_saturate():
    v, ok = saturate((0.3, 0.4, 1.0), 0.25, 0.30)
    assert ok
    np.testing.assert_allclose(v, (0.15, 0.2, 0.3))  # direction kept, |v_xy| = 0.25
    v, ok = saturate((0.1, -0.1, -5.0), 0.25, 0.30)
    np.testing.assert_allclose(v, (0.1, -0.1, -0.3))
    for bad in ((np.nan, 0, 0), (0, np.inf, 0), (0, 0, -np.inf)):
        v, ok = saturate(bad, 0.25, 0.3)
        assert not ok and np.array_equal(v, np.zeros(3))
    v, ok = saturate((0.1, 0.0, 0.0), np.nan, 0.3)
    assert not ok and np.array_equal(v, np.zeros(3))


def test_outputs_always_finite_and_within_limits():
    rng = np.random.default_rng(7)
    servo = VisualServo(K)
    specials = [None, (np.nan, 10.0), (np.inf, 0.0), (1e300, -1e300), (K.cx, K.cy), (-1e9, 1e9), (1e-300, 0.0)]
    depths = [0.0, -1.0, np.nan, np.inf, 1e-12, 1e-6, 1e6, 1e300, 3.0]
    heights = [np.nan, -1.0, 0.0, 0.1, 1e9, np.inf, None]
    cases = [(c, z, h) for c in specials for z in depths for h in heights]
    for _ in range(3000):
        c = rng.uniform(-1e6, 1e6, size=2) if rng.random() < 0.3 else rng.uniform(0, [K.width, K.height])
        cases.append((c, 10 ** rng.uniform(-8, 8), rng.uniform(-1, 20)))
    for c, z, h in cases:
        cmd = servo.step(c, z, h)
        v = cmd.v_body_frd
        assert isinstance(cmd, ServoCommand) and v.shape == (3,)
        assert np.all(np.isfinite(v)), (c, z, h)
        assert math.hypot(v[0], v[1]) <= 0.25 + 1e-12 and abs(v[2]) <= 0.30 + 1e-12
        assert v[2] >= 0.0  # it never climbs
        if not cmd.valid:
            assert np.array_equal(v, np.zeros(3)) and not cmd.descend
    for c, z in ((None, 3.0), ((np.nan, 1.0), 3.0), ((1.0, 1.0), 0.0), ((1.0, 1.0), np.nan), ((1.0, 1.0), -2.0)):
        cmd = servo.step(c, z, 3.0)
        assert not cmd.valid and np.array_equal(cmd.v_body_frd, np.zeros(3))


def test_from_config_history_and_run():
    cfg = IbvsConfig(gain=0.5, v_xy_max_mps=0.1, v_z_max_mps=0.2)
    servo = VisualServo.from_config(cfg, K, align_tol=0.02)
    assert (servo.gain, servo.v_xy_max_mps, servo.v_z_max_mps, servo.align_tol) == (0.5, 0.1, 0.2, 0.02)
    P = np.array([0.5, 0.3, 2.0])
    state = {"P": P.copy()}

    def observe():
        Q = state["P"]
        return (pixel_of(Q), Q[2], Q[2]) if Q[2] > 0.5 else None

    def actuate(cmd):
        state["P"] = state["P"] - (R_BC.T @ cmd.v_body_frd) * 0.05

    out = servo.run(observe, actuate, max_steps=5000)
    assert len(out) == len(servo.history) and state["P"][2] <= 0.5
    assert servo.velocity_history.shape == (len(out), 3)
    assert np.max(np.hypot(*servo.velocity_history[:, :2].T)) <= 0.1 + 1e-12
    servo.reset()
    assert servo.history == [] and servo.velocity_history.shape == (0, 3)
    stopped = servo.run(lambda: ((K.cx, K.cy), 2.0, 2.0), lambda c: None, 10, stop=lambda c: c.descend)
    assert len(stopped) == 1
    with pytest.raises(ValueError):
        VisualServo(K, gain=0.0)
    with pytest.raises(ValueError):
        VisualServo(K, slow_fraction=0.0)


def test_custom_desired_pixel():
    servo = VisualServo(K, s_star_px=(K.cx + 40, K.cy))
    cmd = servo.step((K.cx + 40, K.cy), 3.0, 3.0)
    assert cmd.aligned and np.allclose(cmd.e_norm, 0.0)
