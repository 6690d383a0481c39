"""The simulated vehicle as a flight controller and a camera: what ``simulate`` and ``evland3d sitl`` serve.

:class:`SimulatedVehicle` is the simulator's side of a flight: the scene and
its ground truth, the vehicle, the simulated ArduCopter
(:class:`~evland3d.sim.autopilot.SimAutopilot`) behind a MAVLink 2 UDP port
(:class:`~evland3d.sim.autopilot.UdpAutopilotServer`), the ray-cast camera,
and the judge (crash, touchdown, time-out), which never looks at the
companion's code. The companion only ever sees MAVLink bytes and camera
frames.

- ``evland3d simulate`` (:func:`evland3d.sim.runner.simulate_flight`): this
  plus the onboard companion (:class:`~evland3d.execution.companion.CompanionStep`
  with a :class:`~evland3d.execution.mavlink_link.MavlinkLink` on
  ``udpout:127.0.0.1:PORT``) in one process, lockstep.
- ``evland3d sitl`` (:class:`Sitl`): this as its own process: MAVLink 2 on
  UDP for a ground station and for the companion, camera frames on a
  loopback TCP socket (:mod:`evland3d.io.sitl`), read by ``evland3d onboard
  --source sitl://127.0.0.1:PORT``.

Camera socket protocol (loopback TCP, one client at a time; all integers
little-endian): the server sends ``HELLO`` once, a JSON object (intrinsics,
``lockstep``, frame rate) as ``u32 length + UTF-8``; then frames, each
``u32 header length + JSON header`` (index, timestamp s, T_world_cam 4x4
row-major, width, height, has_color) followed by the depth image (float32
metres, H*W*4 bytes) and, when ``has_color``, the colour image (uint8 RGB,
H*W*3 bytes). In lockstep the client sends one byte ``b"n"`` after it has
handled a frame (its MAVLink answer already sent); the simulator then reads
the pending MAVLink, advances one frame period and serves the next frame.
A frame's pose is the camera's (the simulator's reported pose, as a VIO or
motion-capture source would give it; the rendered image carries the
attitude jitter the pose does not).
"""

from __future__ import annotations

import ipaddress
import logging
import math
import os
import select
import socket
import time
from pathlib import Path

import numpy as np

from evland3d.config import Config
from evland3d.errors import EvlandError, OutputError
from evland3d.geometry.camera import backproject
from evland3d.geometry.frames import DEFAULT_MOUNT
from evland3d.io.sitl import PROTOCOL, SPEEDUP_RANGE, busy_message, pack_frame, pack_message
from evland3d.outputs import RECORDING_NAMES, SITL_NAMES, RunFolder, keep_marked_failed, write_json_atomic
from evland3d.signals import interrupted_outcome, stop_name
from evland3d.sim.autopilot import LAND as LAND_MODE
from evland3d.sim.autopilot import MODE_NAMES
from evland3d.sim.depth_camera import DepthCamera, NoiseModel, motion_blur
from evland3d.sim.recording import GRAVITY_MPS2, ground_truth_path, recorder_for
from evland3d.sim.scenes import with_obstacle
from evland3d.sim.trajectory import TrajectoryCsv
from evland3d.sim.vehicle import Vehicle
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

#: footprint overlap with terrain higher than this above the touchdown point is a crash
STEP_TOLERANCE_M = 0.05
CAMERA_HEIGHT_M = 0.15  # camera above the landing-gear contact point (the body origin)


def camera_mount() -> np.ndarray:
    """T_body_cam: the contract's downward mount, CAMERA_HEIGHT_M above the skids (FRD: -z is up)."""
    T = DEFAULT_MOUNT.copy()
    T[2, 3] = -CAMERA_HEIGHT_M
    return T


def camera_intrinsics(cfg: Config) -> CameraIntrinsics:
    c = cfg.sim.camera
    return CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy)


def noise_model(cfg: Config) -> NoiseModel:
    c = cfg.sim.camera
    return NoiseModel(
        range_sigma_per_m2=c.range_sigma_per_m2,
        dropout_prob=c.dropout_prob,
        edge_dropout_prob=c.edge_dropout_prob,
        flying_pixel_prob=c.flying_pixel_prob,
        min_range_m=c.min_range_m,
        max_range_m=c.max_range_m,
        attitude_jitter_deg=c.attitude_jitter_deg,
    )


def image_motion_px(
    vehicle, T_world_cam: np.ndarray, T_body_cam: np.ndarray, depth_m: np.ndarray, intr: CameraIntrinsics
) -> np.ndarray:
    """(2,) pixels/s at the image centre: camera translation over the mean depth, plus rotation.

    For a point at depth Z, du/dt = -fx (v_x / Z) - fx w_y (optical frame, small angles).
    """
    v_cam = T_world_cam[:3, :3].T @ vehicle.velocity_world
    w_cam = T_body_cam[:3, :3].T @ vehicle.body_rates_rps
    valid = depth_m > 0
    Z = float(depth_m[valid].mean()) if np.any(valid) else 1.0
    du = -intr.fx * (v_cam[0] / Z + w_cam[1])
    dv = -intr.fy * (v_cam[1] / Z - w_cam[0])
    return np.array([du, dv])


def ground_height(heights, x: float, y: float) -> float:
    """Surface height under (x, y); off the mesh (or a hole) the ground is far below."""
    z = float(heights.at(x, y))
    return z if math.isfinite(z) else -1e3


def start_clearance_m(cfg: Config) -> float:
    """How far above the highest surface under its footprint the vehicle must start (metres).

    Enough for the first frame to see the ground (the camera, ``CAMERA_HEIGHT_M`` above the
    skids, at least ``sim.camera.min_range_m`` from the surface) and never less than
    ``STEP_TOLERANCE_M``, the judge's tolerance for a footprint touching terrain: a start
    closer than that is on the ground, where the flight would wait for ``sim.duration_limit_s``.
    """
    return max(cfg.sim.camera.min_range_m - CAMERA_HEIGHT_M, STEP_TOLERANCE_M)


def check_start(heights, cfg: Config, start_world) -> None:
    """Refuse (``EvlandError`` naming ``--start``) a start outside the scene's ground, less
    than :func:`start_clearance_m` above the highest surface under the vehicle's footprint, or higher
    above it than the simulated camera's ``max_range_m`` (a camera that sees no ground).

    ``heights``: the scene's :class:`~evland3d.sim.ground_truth.HeightMap`; ``start_world`` (3,)
    world x, y, z of the skids, metres. Over a pit (no surface under the whole footprint, as in
    ``floor_with_pit``) any height is a start. The one check of ``simulate`` and ``sitl``.
    """
    x, y, z = (float(v) for v in np.asarray(start_world, float).reshape(3))
    where = f"--start {x:g},{y:g},{z:g}"
    x0, y0, x1, y1 = heights.extent
    if not (x0 <= x < x1 and y0 <= y < y1):
        raise EvlandError(f"{where}: outside the scene's ground (x {x0:.2f}..{x1:.2f}, y {y0:.2f}..{y1:.2f} m)")
    radius_m = cfg.sim.vehicle.footprint_diameter_m / 2.0
    terrain = heights.max_within(x, y, radius_m)
    margin = start_clearance_m(cfg)
    if math.isfinite(terrain) and z < terrain + margin:
        raise EvlandError(
            f"{where}: must be at least {margin:.2f} m above the scene's surface at ({x:.2f}, {y:.2f}): "
            f"height {terrain:.2f} m under the vehicle's {2 * radius_m:.2f} m footprint"
        )
    range_m = cfg.sim.camera.max_range_m
    if math.isfinite(terrain) and z - terrain > range_m:  # as sim.search.altitude_m beyond it is refused
        raise EvlandError(
            f"{where}: {z - terrain:.2f} m above the scene's surface at ({x:.2f}, {y:.2f}), beyond the simulated "
            f"camera's range (sim.camera.max_range_m = {range_m:g} m): it would see no ground, and the search "
            "would find nothing"
        )


class CommandedVehicle(Vehicle):
    """A :class:`~evland3d.sim.vehicle.Vehicle` that keeps the last velocity command it was given.

    ``last_command_world`` (3,) m/s, world NWU: what the autopilot commanded at the last
    physics step (GUIDED: the companion's setpoint; LAND: its own descent), for trajectory.csv.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.last_command_world = np.zeros(3)

    def step(self, dt: float, v_cmd_world, yaw_rate_cmd: float = 0.0):
        state = super().step(dt, v_cmd_world, yaw_rate_cmd)
        self.last_command_world = np.array(v_cmd_world, dtype=np.float64)
        return state


def sitl_host(option: str, host: str, *, bind: bool) -> str:
    """The IPv4 address ``host`` names for the sitl address option ``option`` ("--address ::1", "--gcs-out H:P"),
    else ``EvlandError`` naming the option (the one check of every address option of ``sitl``).

    A host name is resolved (IPv4; a name with a loopback address, "localhost", is loopback: that address is
    taken). Refused: IPv6 (pymavlink's UDP links are IPv4: no companion could reach the port, nor a GCS the
    stream), a name that does not resolve, the wildcard 0.0.0.0 (every interface, or no destination), and with
    ``bind`` an address that is none of this machine's.
    """
    text = str(host).strip()
    if not text:
        raise EvlandError(f"{option}: no host given")
    v6 = "IPv6 is not supported (pymavlink's MAVLink UDP links are IPv4): give an IPv4 address or a host name"
    if ":" in text or text.startswith("["):
        raise EvlandError(f"{option}: {v6}")
    try:
        infos = socket.getaddrinfo(text, None, socket.AF_INET, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as exc:
        try:
            any_family = socket.getaddrinfo(text, None, socket.AF_UNSPEC, socket.SOCK_DGRAM)
        except (OSError, UnicodeError):
            any_family = []
        if any_family:  # a name with IPv6 addresses only
            raise EvlandError(f"{option}: the name has IPv6 addresses only; {v6}") from None
        why = getattr(exc, "strerror", None) or str(exc)
        raise EvlandError(f"{option}: cannot resolve the host name ({why})") from None
    addresses = [str(info[4][0]) for info in infos]
    loopback = [a for a in addresses if ipaddress.ip_address(a).is_loopback]
    address = (loopback or addresses)[0]
    if ipaddress.ip_address(address).is_unspecified:
        raise EvlandError(
            f"{option}: the wildcard address (every interface): give one interface's address, e.g. 127.0.0.1"
            if bind
            else f"{option}: the wildcard address is no destination: give the ground station's address"
        )
    if bind:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            try:
                probe.bind((address, 0))
            except OSError as exc:
                resolved = "" if text == address else f" (the name resolves to {address})"
                raise EvlandError(
                    f"{option}: not an address of this machine{resolved}: cannot bind ({exc.strerror or exc})"
                ) from None
    return address


class PortBindError(EvlandError):
    """A MAVLink port of the simulated autopilot cannot be bound; ``port`` (None: the address was refused)
    and ``why`` (the system's reason) let the caller name the option that gave the port."""

    def __init__(self, message: str, port: int | None, why: str):
        super().__init__(message)
        self.port, self.why = port, why


class SimulatedVehicle:
    """Scene + vehicle + simulated ArduCopter on a loopback MAVLink port + camera + judge (one thread).

    Time advances only through :meth:`advance_frame` (``steps_per_frame`` physics steps of
    ``1 / sim.step_hz``); the autopilot's UDP port (``mavlink_port``) is polled after every
    physics step, so commands reach it at the step they arrive in.
    """

    def __init__(
        self,
        scene,
        cfg: Config,
        start_world,
        seed: int,
        record_dir: str | Path | None = None,
        mavlink_port: int = 0,
        extra_ports: tuple[int, ...] = (),
        address: str = "127.0.0.1",
        record_format: str = "tum",
        px4_initial_mode: str = "OFFBOARD",
    ):
        from evland3d.sim.autopilot import UdpAutopilotServer, make_sim_autopilot
        from evland3d.sim.ground_truth import scene_ground_truth

        self.cfg, self.scene, self.seed = cfg, scene, seed
        self.mount = camera_mount()
        self.heights, self.clearance = scene_ground_truth(scene)
        check_start(self.heights, cfg, start_world)
        self.radius_m = cfg.sim.vehicle.footprint_diameter_m / 2.0
        start = np.asarray(start_world, float)
        self.vehicle = CommandedVehicle(
            cfg.sim.vehicle,
            start,
            yaw_rad=0.0,
            seed=seed,
            ground_height_fn=lambda x, y: ground_height(self.heights, x, y),
        )
        # in the air with the companion in control: ArduCopter in GUIDED; PX4 in ``px4_initial_mode``: OFFBOARD
        # (lockstep: time stands until the companion's first message, which starts the COM_OF_LOSS_T timer, and
        # its link starts the setpoint stream when the HEARTBEAT says OFFBOARD) or AUTO.LOITER (free-running
        # sitl: Hold, until the operator switches to OFFBOARD once the companion's stream runs, Sitl)
        extra = {"initial_mode": px4_initial_mode} if cfg.execution.autopilot == "px4" else {}
        self.autopilot = make_sim_autopilot(
            cfg.execution.autopilot,
            self.vehicle,
            range_fn=lambda p: float(p[2] - ground_height(self.heights, p[0], p[1])),
            land_speed_mps=cfg.ibvs.v_z_max_mps,
            **extra,
        )
        try:
            self.server = UdpAutopilotServer(
                self.autopilot, bind=address, port=mavlink_port, extra_ports=extra_ports, allow_non_loopback=True
            )
        except (OSError, ValueError) as exc:
            port = getattr(exc, "port", None)
            raise PortBindError(
                f"MAVLink port {address}:{port}: cannot bind ({getattr(exc, 'strerror', None) or exc})"
                if port is not None
                else f"MAVLink port on {address}: cannot bind ({exc})",
                port,
                getattr(exc, "strerror", None) or str(exc),
            ) from None
        self.camera = DepthCamera(camera_intrinsics(cfg), noise_model(cfg), renderer=cfg.sim.camera.renderer)
        self.rng = np.random.default_rng(seed)
        #: (time s, height above the ground m) of a disarm in the air (the vehicle falls), for the judge
        self.disarmed_in_air: tuple[float, float] | None = None
        #: (time, x, y) of the first moment the vehicle was outside the scene's ground, None while over it
        self.left_scene: tuple[float, float, float] | None = None
        # last, once the ports are bound: a TUM recording folder as a run folder, locked, an earlier recording's
        # files removed (never two mixed); a start that fails before this leaves the earlier recording whole.
        # A ROS bag (record_format "mcap", "sqlite3", "ros1") is a new path its writer creates (recorder_for)
        self._record_folder = None
        self.recorder = None
        self._ended_recorder = None  # the recorder once the landing took the camera below its range (render)
        self.record_format = record_format
        if record_dir is not None:
            try:
                if record_format == "tum":
                    self._record_folder = RunFolder(record_dir, names=RECORDING_NAMES, option="--record")
                self.recorder = recorder_for(record_dir, self.camera.intrinsics, record_format)
            except BaseException:
                if self._record_folder is not None:
                    self._record_folder.close()
                self.server.close()
                raise
        self.record_dir = record_dir
        self.dt = 1.0 / cfg.sim.step_hz
        frame_period = 1.0 / cfg.rate_hz if cfg.rate_hz > 0 else self.dt
        self.steps_per_frame = max(1, int(round(frame_period / self.dt)))
        self.now = 0.0
        self.frames = 0
        self._last_color: np.ndarray | None = None  # the colour stream's last image (sim.camera.color_every_frames)
        self._prev_v = self.vehicle.state.velocity_world.copy()
        self.server.poll(self.now)

    @property
    def frame_period_s(self) -> float:
        return self.dt * self.steps_per_frame

    def render(self, with_color: bool) -> Frame:
        """The camera frame at ``now`` (depth always; colour when asked, recording, or from a colour stream slower
        than the depth one: ``sim.camera.color_every_frames``), with its pose."""
        v = self.vehicle
        T_cam = v.T_world_cam(self.mount)
        every = self.cfg.sim.camera.color_every_frames
        fresh_color = self.frames % every == 0  # the colour stream delivers a new image at this frame
        want_color = with_color or self.recorder is not None or every > 1
        r = self.camera.render(self.scene, T_cam, self.rng, with_color=want_color and fresh_color)
        if r.color is not None and self.cfg.sim.camera.motion_blur:
            r.color = motion_blur(
                r.color,
                image_motion_px(v, T_cam, self.mount, r.depth_m, self.camera.intrinsics)
                * self.cfg.sim.camera.exposure_s,
            )
        if fresh_color:
            self._last_color = r.color
        elif want_color:  # between two colour images a camera's driver hands over the last one again
            r.color = self._last_color
        if self.recorder is not None and self._landing_below_min_range(T_cam, r.depth_m):
            # the camera came nearer the ground than its minimum range: nothing in range from here to
            # touchdown (frame 296 of every warehouse landing: 0.17 m over the site, 0.2 m range), a frame that a
            # replay skips as "no valid depth in range" and counts as a bad frame. The recording ends at the
            # last frame that saw the ground; the flight and its log go on to touchdown.
            log.info("t=%.1f s: the camera is below its minimum range over the ground: recording ended", self.now)
            recorder, self.recorder = self.recorder, None
            self._ended_recorder = recorder  # closed (and its ground truth written) by close()
        if self.recorder is not None:
            s = v.state
            accel_world = (s.velocity_world - self._prev_v) / self.frame_period_s + [0.0, 0.0, GRAVITY_MPS2]
            self.recorder.add(1000.0 + self.now, r.depth_m, r.color, T_cam, T_cam[:3, :3].T @ accel_world)
        self._prev_v = v.state.velocity_world.copy()
        frame = Frame(
            index=self.frames,
            timestamp=self.now,
            source=f"sim:{self.scene.name}",
            depth_m=r.depth_m,
            intrinsics=self.camera.intrinsics,
            T_world_cam=T_cam,
            # a colour stream slower than the depth one is handed over at every frame, as a camera's is: what
            # repeats is then told from what is new by the companion (io.freshness), as in flight
            color=r.color if with_color or every > 1 else None,
        )
        self.frames += 1
        return frame

    def _landing_below_min_range(self, T_cam: np.ndarray, depth_m: np.ndarray) -> bool:
        """Whether the camera is nearer the ground beneath it than ``cloud.min_range_m`` and its frame holds no
        depth the pipeline would use (``backproject`` over the same range: "no valid depth in range"). Only the
        end of a landing does both; a frame that is empty higher up (the lens covered, the scene left) is
        recorded as it was seen."""
        c = self.cfg.cloud
        x, y, z = T_cam[:3, 3]
        if z - ground_height(self.heights, x, y) >= c.min_range_m:
            return False
        return len(backproject(depth_m, self.camera.intrinsics, c.pixel_stride, c.min_range_m, c.max_range_m)) == 0

    def poll(self) -> int:
        """Read the MAVLink that arrived, answer, send the telemetry due now."""
        return self.server.poll(self.now)

    def step(self) -> None:
        """One physics step, then the MAVLink port."""
        self.autopilot.step(self.dt, self.now + self.dt)
        self.now += self.dt
        self.server.poll(self.now)

    def drop_obstacle(self, center_world: np.ndarray) -> None:
        """Fault injection: a box falls onto ``center_world``; the ground truth follows."""
        c = center_world
        self.scene = with_obstacle(
            self.scene, c[:2], self.cfg.sim.intruder_size_m, self.cfg.sim.intruder_height_m, c[2]
        )
        from evland3d.sim.ground_truth import scene_ground_truth

        self.heights, self.clearance = scene_ground_truth(self.scene)
        log.info("t=%.1f s: an obstacle drops onto (%.2f, %.2f)", self.now, *c[:2])

    def judge(self, landing: bool) -> tuple[str, str] | None:
        """(outcome, reason) once the flight is over, else None. ``landing``: a descent is under way
        (a vehicle on the ground otherwise has not landed anywhere on purpose)."""
        s = self.vehicle.state
        terrain = self.heights.max_within(s.position_world[0], s.position_world[1], self.radius_m)
        hit_terrain = not s.landed and s.position_world[2] < terrain - STEP_TOLERANCE_M
        if self.disarmed_in_air is None and not s.landed and not self.autopilot.armed:
            # the motors stopped in the air (a GCS kill switch, a crash or motor-failure detector): it falls
            ground = ground_height(self.heights, *s.position_world[:2])
            self.disarmed_in_air = (self.now, float(s.position_world[2] - ground))
        if self.disarmed_in_air is not None and (s.landed or hit_terrain):
            t, h = self.disarmed_in_air
            return "crashed", f"disarmed {h:.1f} m above the ground at t={t:.1f} s: fell"
        if hit_terrain:
            return "crashed", f"footprint hit terrain {terrain:.2f} m high at t={self.now:.1f} s"
        if s.landed and landing:
            ground = ground_height(self.heights, *s.position_world[:2])
            if terrain - ground > STEP_TOLERANCE_M:
                return "crashed", f"touched down with the footprint over a {terrain - ground:.2f} m step"
            return "landed", "touchdown"
        x0, y0, x1, y1 = self.heights.extent
        if self.left_scene is None and not (x0 <= s.position_world[0] < x1 and y0 <= s.position_world[1] < y1):
            self.left_scene = (self.now, float(s.position_world[0]), float(s.position_world[1]))
        if self.now >= self.cfg.sim.duration_limit_s:
            why = f"flight not finished after {self.now:.0f} s"
            if self.left_scene is not None:  # what the camera saw from then on was no ground: say so
                t, x, y = self.left_scene
                why += f"; the vehicle left the scene's ground at ({x:.1f}, {y:.1f}) m, t={t:.1f} s"
            return "timeout", why
        return None

    def site_clearance(self, center_world) -> float:
        return float(self.clearance.at(*np.asarray(center_world)[:2]))

    def close(self) -> None:
        self.server.close()
        try:
            recorder = self.recorder if self.recorder is not None else self._ended_recorder
            self.recorder = self._ended_recorder = None
            if recorder is not None:
                recorder.close()  # a bag finalised after a stop or a failure too: what was flown reads
                truth = ground_truth_path(self.record_dir, self.record_format)
                if truth is not None:
                    self.clearance.save_npz(truth)
        finally:
            if self._record_folder is not None:
                self._record_folder.close()


#: free-running pace (``--speedup``): ``io.sitl.SPEEDUP_RANGE``, the one definition the camera's client checks too
#: wall seconds a lockstep companion may take to answer a frame before it is taken as hung (``--lockstep-timeout``)
LOCKSTEP_TIMEOUT_RANGE_S = (0.1, 3600.0)
#: lockstep: simulated seconds the sitl runs on after the companion left before the verdict, beyond the
#: autopilots' own reactions to a silent companion (ArduCopter GUID_TIMEOUT 3 s; PX4 COM_OF_LOSS_T 1 s, then
#: COM_OBL_RC_ACT) and the vehicle's settling, so trajectory.csv shows what the vehicle did with its last commands
AFTER_COMPANION_S = 5.0
#: free-running PX4: how long the companion's setpoint stream runs before the operator switches to OFFBOARD
#: (PX4's offboard docs: "enables offboard control only after receiving the signal for more than a second")
OPERATOR_WARMUP_S = 1.0
#: free-running PX4: simulated seconds with a camera client and no stream before the sitl says the vehicle waits
OPERATOR_NOTE_S = 5.0


class Sitl:
    """``evland3d sitl``: :class:`SimulatedVehicle` served as one process to any MAVLink client.

    MAVLink 2 on UDP: ``companion_port`` and ``gcs_port`` on ``address`` (udpin: the client
    speaks first, as ArduPilot SITL's ports; ``gcs_out`` instead sends the GCS stream to a
    listening ground station, e.g. QGroundControl on 14550). Camera frames on
    ``127.0.0.1:camera_port`` (TCP, loopback only; :mod:`evland3d.io.sitl`).

    ``lockstep``: the simulation stands still until a camera client is connected, serves frame
    k, waits for its answer, reads the MAVLink that came, advances one frame period, serves
    frame k+1. A client that does not answer within ``lockstep_timeout_s`` (wall) is taken as
    hung: the simulation goes on free-running at wall-clock rate (the autopilot's GUID_TIMEOUT
    stops the vehicle when the setpoints stop). Free-running (``lockstep`` False): simulated
    time runs at ``speedup`` times the wall clock; a frame is sent only when the client has
    answered the last one (a slow client gets fewer frames, never old ones).

    PX4 (``execution.autopilot`` "px4"): lockstep starts in OFFBOARD (the COM_OF_LOSS_T timer from the
    companion's first message); free-running starts in Hold and :meth:`_operator` switches to OFFBOARD once
    the companion's setpoint stream has run ``OPERATOR_WARMUP_S`` (PX4 refuses OFFBOARD without it).
    Addresses: :func:`sitl_host` checks ``address`` and ``gcs_out``'s host (IPv4, resolved).

    A lockstep companion that leaves before the verdict: the simulation goes on ``AFTER_COMPANION_S``
    free-running (as fast as it computes), then ends with outcome "companion_left".
    The run ends with the judge's verdict (a touchdown in LAND, a crash, ``sim.duration_limit_s``)
    once the companion has gone or 5 s of simulated time later (the disarm takes 1 s on the ground and
    shows in the next 1 Hz HEARTBEAT); :meth:`run` returns the
    verdict and writes it to ``out_dir/sitl.json`` when given, beside ``out_dir/trajectory.csv``
    (:mod:`evland3d.sim.trajectory`: a row per physics step, the autopilot's command and mode).
    """

    def __init__(
        self,
        scene,
        cfg: Config,
        start_world,
        seed: int,
        *,
        address: str = "127.0.0.1",
        companion_port: int = 14551,
        gcs_port: int = 14550,
        gcs_out: tuple[str, int] | None = None,
        camera_port: int = 5599,
        lockstep: bool = True,
        speedup: float = 1.0,
        lockstep_timeout_s: float = 10.0,
        out_dir: str | Path | None = None,
    ):
        low, high = SPEEDUP_RANGE
        if not (math.isfinite(speedup) and low <= speedup <= high):
            raise EvlandError(
                f"--speedup must be in [{low:g}, {high:g}] (simulated seconds per wall second: below {low:g} the "
                f"simulated time stands still, 1e-310 froze it; above {high:g} the companion cannot keep up), "
                f"got {speedup:g}"
            )
        low, high = LOCKSTEP_TIMEOUT_RANGE_S
        if not (math.isfinite(lockstep_timeout_s) and low <= lockstep_timeout_s <= high):
            raise EvlandError(
                f"--lockstep-timeout must be in [{low:g}, {high:g}] s (below, a companion answering a frame in "
                f"time is taken as hung; longer, a hung one is a silent hang), got {lockstep_timeout_s:g}"
            )
        self.cfg = cfg
        address = sitl_host(f"--address {address}", address, bind=True)
        if gcs_out is not None:
            gcs_out = (sitl_host(f"--gcs-out {gcs_out[0]}:{gcs_out[1]}", gcs_out[0], bind=False), int(gcs_out[1]))
        if gcs_out is None and gcs_port == companion_port != 0:  # one UDP port cannot serve both
            raise EvlandError(
                f"--gcs-port {gcs_port}: the same port as --companion-port (each MAVLink peer needs its own port)"
            )
        try:
            self.world = SimulatedVehicle(
                scene,
                cfg,
                start_world,
                seed,
                mavlink_port=companion_port,
                extra_ports=(gcs_port if gcs_out is None else 0,),
                address=address,
                px4_initial_mode="OFFBOARD" if lockstep else "AUTO.LOITER",
            )
        except PortBindError as exc:
            option = {companion_port: "--companion-port", gcs_port: "--gcs-port"}.get(exc.port)  # type: ignore[arg-type]
            if option is None or exc.port == 0:
                raise
            raise EvlandError(f"{option} {exc.port}: cannot bind on {address} ({exc.why})") from None
        if gcs_out is not None:
            self.world.server.send_to(1, gcs_out)  # towards a listening ground station
        self._gcs_out = gcs_out
        try:
            self._listen = socket.create_server(("127.0.0.1", int(camera_port)), backlog=1)
        except OSError as exc:
            self.world.close()
            why = os.strerror(exc.errno) if exc.errno else exc  # create_server's strerror adds the address again
            raise EvlandError(f"--camera-port {camera_port}: cannot listen on 127.0.0.1 ({why})") from None
        self._listen.setblocking(False)
        self.camera_port = self._listen.getsockname()[1]
        self.lockstep, self.speedup = bool(lockstep), float(speedup)
        self.lockstep_timeout_s = float(lockstep_timeout_s)
        self.out_dir = None if out_dir is None else Path(out_dir)
        self._trajectory: TrajectoryCsv | None = None
        self._out_folder: RunFolder | None = None
        if self.out_dir is not None:
            try:
                # locked for the run (a second sitl into it is refused), an earlier run's files removed
                self._out_folder = RunFolder(self.out_dir, names=SITL_NAMES)
                self._trajectory = TrajectoryCsv(self.out_dir / "trajectory.csv")
            except BaseException:
                if self._out_folder is not None:
                    self._out_folder.close()
                self.world.close()
                self._listen.close()
                raise
        self._client: socket.socket | None = None
        self._answered = True
        self.verdict: tuple[str, str] | None = None
        self._verdict_time = None
        self._stop = False
        self._stopped_by: str | None = None  # the stop signal that ended run() ("SIGTERM", "Ctrl-C")
        self.frames_sent = 0
        # free-running PX4: the operator's switch to OFFBOARD is still to come (see _operator)
        self._operator_pending = cfg.execution.autopilot == "px4" and not self.lockstep
        self._operator_noted = False
        self._client_since_s: float | None = None  # simulated time the camera client connected
        self._companion_left_s: float | None = None  # lockstep: the companion left before the verdict

    @property
    def companion_port(self) -> int:
        return self.world.server.ports[0]

    @property
    def gcs_port(self) -> int:
        return self.world.server.ports[1]

    def describe(self) -> str:
        a = self.world.server.bind
        gcs = (
            f"GCS udp {a}:{self.gcs_port} (e.g. mavproxy.py --master=udpout:{a}:{self.gcs_port})"
            if self._gcs_out is None
            else f"GCS stream to {self._gcs_out[0]}:{self._gcs_out[1]}"
        )
        return (
            f"sitl: companion udp {a}:{self.companion_port} (--mavlink udpout:{a}:{self.companion_port}), "
            f"{gcs}, camera sitl://127.0.0.1:{self.camera_port}, "
            + ("lockstep" if self.lockstep else f"free-running x{self.speedup:g}")
        )

    def stop(self) -> None:
        self._stop = True

    # -- camera ------------------------------------------------------------

    def _accept(self, timeout_s: float) -> None:
        r, _, _ = select.select([self._listen], [], [], timeout_s)
        if not r:
            return
        try:
            client, addr = self._listen.accept()
        except (BlockingIOError, OSError):
            return
        client.setblocking(True)
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        K = self.world.camera.intrinsics
        try:
            client.sendall(
                pack_message(
                    {
                        "protocol": PROTOCOL,
                        "intrinsics": [K.width, K.height, K.fx, K.fy, K.cx, K.cy],
                        "lockstep": self.lockstep,
                        "speedup": self.speedup,
                        "rate_hz": 1.0 / self.world.frame_period_s,
                        "time_s": self.world.now,
                        "scene": self.world.scene.name,
                    }
                )
            )
        except OSError:
            client.close()
            return
        log.info("sitl: camera client %s:%d connected at t=%.2f s", addr[0], addr[1], self.world.now)
        self._client, self._answered = client, True
        self._client_since_s, self._companion_left_s = self.world.now, None

    def _refuse_other_clients(self) -> None:
        """Answer every camera client waiting while one is served with the ``busy`` hello (``io.sitl``), then
        close it: it was left in the backlog, unanswered, and its reader gave up saying "not an evland3d
        sitl camera (timed out)"."""
        while select.select([self._listen], [], [], 0.0)[0]:
            try:
                other, addr = self._listen.accept()
            except (BlockingIOError, OSError):
                return
            try:
                other.setblocking(True)
                other.settimeout(1.0)
                other.sendall(pack_message(busy_message()))
            except OSError:
                pass
            finally:
                other.close()
            log.warning("sitl: a second camera client %s:%d refused: one companion is served", addr[0], addr[1])

    def _drop_client(self, why: str) -> None:
        # after the verdict a companion leaving is the flight's normal end
        level = logging.INFO if self.verdict is not None else logging.WARNING
        log.log(level, "sitl: camera client gone at t=%.2f s (%s)", self.world.now, why)
        try:
            self._client.close()
        except OSError:
            pass
        self._client = None
        self._answered = True
        if self.lockstep and self.verdict is None:
            self._companion_left_s = self.world.now
            log.info(
                "sitl: simulating %.0f s more without the companion (free-running, as fast as it computes): "
                "the vehicle's own reaction to its last commands",
                AFTER_COMPANION_S,
            )

    def _send_frame(self) -> None:
        f = self.world.render(with_color=True)
        try:
            self._client.sendall(pack_frame(f.index, f.timestamp, f.T_world_cam, f.depth_m, f.color))
            self._answered = False
            self.frames_sent += 1
        except OSError as exc:
            self._drop_client(f"send failed: {exc.strerror or exc}")

    def _read_answer(self, timeout_s: float) -> bool:
        """True when the client answered the last frame within ``timeout_s`` (a second client meanwhile: refused)."""
        deadline = time.monotonic() + timeout_s
        while True:
            r, _, _ = select.select([self._client, self._listen], [], [], max(0.0, deadline - time.monotonic()))
            if self._listen in r:
                self._refuse_other_clients()
            if self._client in r:
                break
            if time.monotonic() >= deadline:
                return False
        try:
            data = self._client.recv(64)
        except OSError as exc:
            self._drop_client(f"receive failed: {exc.strerror or exc}")
            return False
        if not data:
            self._drop_client("closed by the client")
            return False
        self._answered = True
        return True

    # -- simulation ------------------------------------------------------------

    def _physics_frame(self) -> None:
        """The MAVLink that came, then one frame period of physics and the judge."""
        w = self.world
        w.poll()
        for _ in range(w.steps_per_frame):
            w.step()
            if self._trajectory is not None:
                self._trajectory_row()
            if self.verdict is None:
                v = w.judge(landing=w.autopilot.mode == LAND_MODE)
                if v is not None:
                    self.verdict, self._verdict_time = v, w.now
                    level = logging.INFO if v[0] == "landed" else logging.WARNING
                    log.log(level, "sitl: %s (%s) at t=%.2f s", v[0], v[1], w.now)
        self._operator()

    def _operator(self) -> None:
        """Free-running PX4: the pilot's part of the procedure, as on a real vehicle.

        The vehicle waits in the air in Hold (AUTO.LOITER). PX4 takes OFFBOARD only once the companion's
        offboard signal (its setpoint stream) is there, "receiving the signal for more than a second"
        (PX4's offboard docs; ``offboardCheck.cpp``); so the operator switches to OFFBOARD, through PX4's own
        checks, once the stream has run ``OPERATOR_WARMUP_S``, and only from the Hold it started in (a
        ground station's switch meanwhile is left alone). Without a stream it says so once, the camera
        client being connected for ``OPERATOR_NOTE_S``."""
        if not self._operator_pending:
            return
        from evland3d.execution.mavlink_messages import Px4Mode
        from evland3d.sim.autopilot import mav

        ap, now = self.world.autopilot, self.world.now
        if ap.px4_mode != Px4Mode.AUTO_LOITER:
            self._operator_pending = False  # someone else chose a mode
            return
        ran = ap.offboard_signal_for_s(now)
        if ran > OPERATOR_WARMUP_S and ap.pilot_set_mode(Px4Mode.OFFBOARD) == mav.MAV_RESULT_ACCEPTED:
            self._operator_pending = False
            log.info(
                "sitl: the companion's setpoint stream has run %.1f s: the operator switched to OFFBOARD at t=%.2f s",
                ran,
                now,
            )
        elif (
            not self._operator_noted
            and ran == 0.0
            and self._client_since_s is not None
            and now - self._client_since_s >= OPERATOR_NOTE_S
        ):
            self._operator_noted = True
            log.warning(
                "sitl: PX4 waits in Hold (AUTO.LOITER): no setpoint stream from the companion, and PX4 refuses "
                "OFFBOARD without one; the operator switches to OFFBOARD once it has run %.0f s",
                OPERATOR_WARMUP_S,
            )

    def _trajectory_row(self) -> None:
        from evland3d.execution.controller import world_to_body_frd

        v = self.world.vehicle
        command = world_to_body_frd(v.last_command_world, v.yaw_rad)
        s = v.state
        self._trajectory.row(self.world.now, s.position_world, s.velocity_world, command, self._mode_name(), None)

    def _mode_name(self) -> str:
        """The autopilot's own name of its flight mode (ArduCopter "GUIDED", PX4 "OFFBOARD", "AUTO.LOITER")."""
        ap = self.world.autopilot
        px4 = getattr(ap, "px4_mode", None)
        return str(px4) if px4 is not None else MODE_NAMES.get(ap.mode, str(ap.mode))

    def _finished(self) -> bool:
        if self._stop:
            return True
        if self.verdict is None:
            left = self._companion_left_s
            return self._client is None and left is not None and self.world.now - left >= AFTER_COMPANION_S - 1e-9
        return self._client is None or self.world.now - self._verdict_time >= 5.0 or self.verdict[0] == "timeout"

    def run(self) -> dict:
        """Serve until the verdict (see the class docstring) or :meth:`stop`; returns the summary."""
        w = self.world
        wall0 = time.monotonic()
        failed: OutputError | None = None
        try:
            while not self._finished():
                if self._client is None:
                    self._accept(0.02 if self.lockstep else 0.0)
                else:
                    self._refuse_other_clients()
                if self.lockstep and self._client is None:
                    if self._companion_left_s is not None:  # gone before the verdict: what the vehicle does now
                        self._physics_frame()
                    else:
                        w.poll()  # paused until the companion's camera connects
                    continue
                if self.lockstep:
                    if self._answered:
                        self._send_frame()
                    if self._client is not None and not self._read_answer(self.lockstep_timeout_s):
                        if self._client is not None:
                            log.warning(
                                "sitl: the companion did not answer frame %d within %.1f s: "
                                "free-running at wall-clock rate from t=%.2f s",
                                w.frames - 1,
                                self.lockstep_timeout_s,
                                w.now,
                            )
                            self.lockstep, self.speedup = False, 1.0
                            wall0 = time.monotonic() - w.now
                        continue
                    self._physics_frame()
                    continue
                # free-running: simulated time follows the wall clock
                target = (time.monotonic() - wall0) * self.speedup
                if w.now + w.frame_period_s > target:
                    if self._client is not None and not self._answered:
                        self._read_answer(0.0)
                    time.sleep(min(0.005, max(0.0, (w.now + w.frame_period_s - target) / self.speedup)))
                    w.poll()
                    continue
                if self._client is not None:
                    if not self._answered:
                        self._read_answer(0.0)
                    if self._answered and self._client is not None:
                        self._send_frame()
                self._physics_frame()
        except KeyboardInterrupt as exc:  # Ctrl-C, SIGTERM, SIGHUP: sitl.json says so, as simulate's landing.json
            self._stopped_by = stop_name(exc)
            raise
        except OutputError as exc:  # trajectory.csv on a full disk: the serving stops; sitl.json says why
            failed = exc
            raise
        finally:
            if self._client is not None:
                self._client.close()
            self._listen.close()
            w.close()
            try:
                if self._trajectory is not None:
                    self._trajectory.close()  # a full disk, the file removed: said in sitl.json below
            except OutputError as exc:
                failed = failed or exc
            summary = self.summary()
            try:
                if self.out_dir is not None and failed is not None:  # as process keeps its decision
                    line = keep_marked_failed(failed, self.out_dir / "sitl.json", summary, "what was simulated")
                    raise OutputError(line) from None
                if self.out_dir is not None:
                    try:
                        write_json_atomic(self.out_dir / "sitl.json", summary)  # whole or absent, never 0 bytes
                    except OutputError as exc:
                        log.error("sitl: %s", exc)
            finally:
                if self._out_folder is not None:
                    self._out_folder.close()
        return summary

    def summary(self) -> dict:
        w = self.world
        s = w.vehicle.state
        if self._stopped_by is not None:
            outcome, reason = interrupted_outcome(self._stopped_by, w.now)
        elif self.verdict is not None:
            outcome, reason = self.verdict
        elif self._companion_left_s is not None and self._client is None:
            outcome = "companion_left"
            left = self._companion_left_s
            reason = (
                f"the companion left at t={left:.2f} s; simulated {w.now - left:.1f} s "
                f"beyond it: the vehicle in {self._mode_name()}"
            )
        else:
            outcome, reason = "stopped", "stopped before a verdict"
        return {
            "outcome": outcome,
            "reason": reason,
            "interrupted": self._stopped_by is not None,
            "duration_s": round(w.now, 3),
            "frames": self.frames_sent,
            "position_world": [round(float(v), 4) for v in s.position_world],
            "armed": bool(w.autopilot.armed),
            "mode": self._mode_name(),
            "scene": w.scene.name,
            "seed": w.seed,
            "companion_left_s": None if self._companion_left_s is None else round(self._companion_left_s, 3),
        }
