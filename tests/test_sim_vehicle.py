"""Vehicle model: frames, attitude from acceleration, limits, lag, yaw, ground contact, determinism."""

import math

import numpy as np
import pytest

from evland3d.config import SimVehicleConfig
from evland3d.geometry.frames import (
    DEFAULT_MOUNT,
    GRAVITY_MPS2,
    mavlink_yaw_from_world,
    ned_from_world,
    rotation_ned_body,
    rotation_world_body,
)
from evland3d.sim.vehicle import Vehicle


def fly(v: Vehicle, seconds: float, cmd, yaw_rate=0.0, dt=0.02):
    states = []
    for _ in range(int(round(seconds / dt))):
        states.append(v.step(dt, cmd, yaw_rate))
    return states


def test_level_yaw0_mount_and_body_axes():
    v = Vehicle(SimVehicleConfig(), [1.0, 2.0, 5.0])
    T_wb = v.T_world_body()
    np.testing.assert_allclose(T_wb[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)
    T = v.T_world_cam()
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 5.0])
    R = T[:3, :3]
    np.testing.assert_allclose(R @ [0, 0, 1], [0, 0, -1], atol=1e-12)  # optical axis straight down
    np.testing.assert_allclose(R @ [0, -1, 0], [1, 0, 0], atol=1e-12)  # image top towards the nose (+x)
    np.testing.assert_allclose(R @ [1, 0, 0], [0, -1, 0], atol=1e-12)  # image right = body right = east = -y
    np.testing.assert_allclose(DEFAULT_MOUNT[:3, :3] @ [1, 0, 0], [0, 1, 0])  # x_C = +y_B


def test_rotation_conventions_agree():
    rng = np.random.default_rng(3)
    for _ in range(20):
        roll, pitch, yaw = rng.uniform(-1, 1, 3)
        R = rotation_world_body(roll, pitch, yaw)
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        # world NWU = diag(1,-1,-1) @ NED, and MAVLink yaw = -world yaw
        np.testing.assert_allclose(R, np.diag([1, -1, -1]) @ rotation_ned_body(roll, pitch, -yaw), atol=1e-12)
    # yaw +90 deg (world, CCW) puts the nose on world +y (west); MAVLink heading -90 deg
    R = rotation_world_body(0.0, 0.0, math.pi / 2)
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-12)
    assert mavlink_yaw_from_world(math.pi / 2) == pytest.approx(-math.pi / 2)
    np.testing.assert_allclose(ned_from_world([1, 2, 3]), [1, -2, -3])
    # nose up (pitch > 0) raises the forward axis; roll > 0 lowers the right side
    assert rotation_world_body(0, 0.2, 0)[2, 0] > 0
    assert rotation_world_body(0.2, 0, 0)[2, 1] < 0


def test_forward_acceleration_pitches_nose_down_and_camera_looks_back():
    v = Vehicle(SimVehicleConfig(), [0, 0, 5])
    v.step(0.02, [1.0, 0.0, 0.0])  # accelerate along the nose (+x)
    s = v.state
    assert s.pitch_rad < -0.05 and abs(s.roll_rad) < 1e-9
    optical = v.T_world_cam()[:3, :3] @ [0, 0, 1]
    assert optical[2] < -0.9 and optical[0] < -0.05  # down, tilted backwards (-x)
    # sideways: acceleration to the right (east, -y at yaw 0) rolls right side down
    v2 = Vehicle(SimVehicleConfig(), [0, 0, 5])
    v2.step(0.02, [0.0, -1.0, 0.0])
    assert v2.state.roll_rad > 0.05
    # with yaw 90 deg (nose west = +y), acceleration along +y is forward again
    v3 = Vehicle(SimVehicleConfig(), [0, 0, 5], yaw_rad=math.pi / 2)
    v3.step(0.02, [0.0, 1.0, 0.0])
    assert v3.state.pitch_rad < -0.05 and abs(v3.state.roll_rad) < 1e-9


def test_accel_and_tilt_limits_for_step_command():
    cfg = SimVehicleConfig()
    v = Vehicle(cfg, [0, 0, 10])
    prev = v.velocity_world
    for s in fly(v, 2.0, [8.0, 0.0, 0.0]):
        a = (s.velocity_world - prev) / 0.02
        prev = s.velocity_world
        assert np.linalg.norm(a) <= cfg.accel_max_mps2 + 1e-9
        tilt = math.acos(math.cos(s.roll_rad) * math.cos(s.pitch_rad))
        assert tilt <= math.radians(cfg.tilt_max_deg) + 1e-9
    first = fly(Vehicle(cfg, [0, 0, 10]), 0.02, [8.0, 0, 0])[0]
    assert first.velocity_world[0] == pytest.approx(cfg.accel_max_mps2 * 0.02)  # saturated
    # with a generous accel limit, the tilt limit binds: a_h <= g tan(25 deg)
    cfg2 = SimVehicleConfig(accel_max_mps2=30.0)
    v = Vehicle(cfg2, [0, 0, 10])
    s = v.step(0.02, [20.0, 0.0, 0.0])
    a_h = s.velocity_world[0] / 0.02
    assert a_h == pytest.approx(GRAVITY_MPS2 * math.tan(math.radians(25.0)), rel=1e-6)
    assert math.degrees(abs(s.pitch_rad)) == pytest.approx(25.0, abs=1e-6)


def test_velocity_converges_with_time_constant():
    cfg = SimVehicleConfig()  # tau 0.4 s; 0.5 m/s needs 1.25 m/s^2 < accel_max: no saturation
    v = Vehicle(cfg, [0, 0, 10])
    states = fly(v, 0.4, [0.5, 0.0, 0.0])
    assert states[-1].velocity_world[0] == pytest.approx(0.5 * (1 - math.exp(-1)), rel=1e-6)
    states = fly(v, 2.0, [0.5, 0.0, 0.0])
    assert states[-1].velocity_world[0] == pytest.approx(0.5 * (1 - math.exp(-2.4 / 0.4)), rel=1e-6)
    # same response with a coarser step (exact discretisation)
    v2 = Vehicle(cfg, [0, 0, 10])
    s = fly(v2, 0.4, [0.5, 0, 0], dt=0.1)[-1]
    assert s.velocity_world[0] == pytest.approx(0.5 * (1 - math.exp(-1)), rel=1e-6)


def test_yaw_rate_integrates():
    v = Vehicle(SimVehicleConfig(), [0, 0, 5])
    r = 0.5
    fly(v, 2.0, [0, 0, 0], yaw_rate=r)
    tau = 0.1
    expected = r * (2.0 - tau * (1 - math.exp(-2.0 / tau)))
    assert v.yaw_rad == pytest.approx(expected, abs=1e-6)
    assert v.state.yaw_rate_rps == pytest.approx(r, rel=1e-6)
    # MAVLink heading turns the other way (clockwise positive)
    assert mavlink_yaw_from_world(v.yaw_rad) == pytest.approx(-expected, abs=1e-6)
    assert v.body_rates_rps[2] == pytest.approx(-r, rel=1e-3)


def test_landing_on_ground_and_climb_away():
    ground = lambda x, y: 0.5 if x > 1.0 else 0.0
    v = Vehicle(SimVehicleConfig(), [0, 0, 2.0], ground_height_fn=ground)
    assert not v.landed
    for _ in range(1000):
        s = v.step(0.02, [0.0, 0.0, -0.5])
        assert s.position_world[2] >= 0.0
        if s.landed:
            break
    assert v.landed and v.position_world[2] == 0.0
    np.testing.assert_array_equal(v.velocity_world, 0.0)
    fly(v, 1.0, [0.3, 0.0, -0.5])  # stays put while not climbing
    assert v.landed and v.position_world[0] == 0.0
    fly(v, 1.0, [0.0, 0.0, 0.5])  # climb command lifts it
    assert not v.landed and v.position_world[2] > 0.2
    # flying over the step never goes below the raised ground
    v2 = Vehicle(SimVehicleConfig(), [0.0, 0, 0.2], ground_height_fn=ground)
    for s in fly(v2, 3.0, [1.0, 0.0, 0.0]):
        assert s.position_world[2] >= ground(*s.position_world[:2]) - 1e-12
    assert v2.landed and v2.position_world[2] == 0.5
    # a start on (or under) the ground starts landed on it
    v3 = Vehicle(SimVehicleConfig(), [2.0, 0, 0.0], ground_height_fn=ground)
    assert v3.landed and v3.position_world[2] == 0.5


def test_wind_drift_rejection_and_determinism():
    cfg = SimVehicleConfig(wind_mps=3.0, gust_mps=1.0)
    a = Vehicle(cfg, [0, 0, 5], seed=7)
    b = Vehicle(cfg, [0, 0, 5], seed=7)
    c = Vehicle(cfg, [0, 0, 5], seed=8)
    sa = fly(a, 5.0, [0, 0, 0])
    sb = fly(b, 5.0, [0, 0, 0])
    sc = fly(c, 5.0, [0, 0, 0])
    np.testing.assert_array_equal(sa[-1].position_world, sb[-1].position_world)
    assert sa[-1].pitch_rad == sb[-1].pitch_rad
    assert not np.allclose(sa[-1].position_world, sc[-1].position_world)
    drift = max(np.linalg.norm(s.velocity_world[:2]) for s in sa)
    assert 0.01 < drift < 1.0  # gusts push it, the controller pulls back
    # steady wind along +x (no gusts): no drift once settled, nose-up lean into the wind
    v = Vehicle(SimVehicleConfig(wind_mps=4.0), [0, 0, 5])
    fly(v, 5.0, [0, 0, 0])
    assert np.linalg.norm(v.velocity_world) < 1e-6
    assert v.state.pitch_rad > math.radians(3)
    # wind that starts while hovering makes it drift, then converge
    v = Vehicle(SimVehicleConfig(), [0, 0, 5])
    v.params = SimVehicleConfig(wind_mps=4.0)
    states = fly(v, 5.0, [0, 0, 0])
    assert max(s.velocity_world[0] for s in states) > 0.1
    assert abs(states[-1].velocity_world[0]) < 0.01


def test_rejects_bad_input():
    v = Vehicle(SimVehicleConfig(), [0, 0, 5])
    with pytest.raises(ValueError):
        v.step(0.02, [math.nan, 0, 0])
    with pytest.raises(ValueError):
        v.step(0.0, [0, 0, 0])
    with pytest.raises(ValueError):
        Vehicle(SimVehicleConfig(), [0, 0])
