"""Live Intel RealSense camera (and librealsense ``.bag`` playback) through ``pyrealsense2``.

``RealSenseLiveReader(rs_cfg)`` streams from the first connected RealSense
camera: depth ``rs_cfg.width x rs_cfg.height @ rs_cfg.fps`` Z16, colour RGB8 at
the same size and rate (``rs_cfg.color``) and the accelerometer
(``rs_cfg.imu``, when the camera has one: D435i, D455).
``RealSenseLiveReader(rs_cfg, bag_path)`` plays a recording back through the
same code (not in real time, with the bag's own stream profiles); that is how
this reader is tested without a camera.

How the streams are driven: a ``rs.pipeline``/``rs.config`` resolves the
device and the stream profiles (live: from ``rs_cfg``; playback: from the
file), then each sensor is opened with its resolved profiles and started
with a frame callback. The pipeline's own ``start()``/``wait_for_frames()``
is not used because its frame aggregator (librealsense 2.59, checked on the
bags in ``tests/data/real``):

- drops every depth frame that arrives before the first colour frame (the
  D435 test bag loses its first depth frame of two);
- hands out the latest depth frame again with every newer colour or motion
  frame (duplicates; with a 200 Hz accelerometer, most framesets are repeats),
  paired with a colour image up to a frame period stale;
- in callback mode with non-real-time playback, never delivers the last frame.

Per-sensor callbacks deliver every depth frame exactly once; colour and
accel are associated here (see :meth:`RealSenseLiveReader.frames`).

Post-processing, in librealsense's recommended order (only the enabled
steps): decimation -> depth-to-disparity -> spatial -> temporal ->
disparity-to-depth -> hole filling. Settings chosen for landing-site
selection, where a pixel without a return must stay unknown:

- spatial: librealsense defaults (alpha 0.5, delta 20), its own hole filling
  forced off;
- temporal: librealsense defaults, but *persistence off* (librealsense's
  default "valid in 2 of last 4" fills missing pixels from earlier frames;
  the belief grid does the temporal fusion, with decay, already);
- hole filling (off by default): "nearest from around", the conservative
  mode: a hole next to an obstacle is filled with the obstacle's (nearer)
  depth rather than the ground's.

Thinned frames (``io.base.RateThinning``: their slot of the rate_hz schedule taken)
are never filtered, so the temporal filter sees the frames actually used.

Modules: :mod:`evland3d.io.realsense_device` (pyrealsense2, stream profiles,
the filters), :mod:`evland3d.io.realsense_streams` (the buffer the sensor
callbacks fill, and the colour / accel association); this one opens the
sensors, runs the callbacks and makes the frames.
"""

from __future__ import annotations

import atexit
import logging
import math
import time
import weakref
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from evland3d.config import RealSenseConfig
from evland3d.errors import FrameError, SourceError
from evland3d.io.base import RateThinning, Reader, Thinned
from evland3d.io.realsense_device import (
    COLOR_FORMATS,
    import_rs,
    make_filters,
    one_line,
    profile_intrinsics,
    profile_text,
    rotation_from_extrinsics,
)
from evland3d.io.realsense_streams import (
    LIVE_QUEUE_FRAMES,
    PLAYBACK_QUEUE_FRAMES,
    STARTUP_TIMEOUT_S,
    DepthEntry,
    StreamBuffer,
)
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)


_OPEN_READERS: weakref.WeakSet = weakref.WeakSet()


@atexit.register
def _close_open_readers() -> None:
    """Close readers left open at exit: librealsense threads calling back into a
    finalising interpreter abort the process ("FATAL: exception not rethrown")."""
    for reader in list(_OPEN_READERS):
        try:
            reader.close()
        except Exception:
            pass


class RealSenseLiveReader(Reader):
    """Depth frames from a RealSense camera, or from a ``.bag`` played back by librealsense.

    A stream: ``n_frames`` is None and ``len()`` raises TypeError; iterate
    :meth:`frames`. Each depth frame becomes a :class:`~evland3d.types.Frame`:

    - ``timestamp``: ``frame.get_timestamp() / 1000`` (seconds, device clock);
    - ``source``: ``"realsense"``, or the bag path;
    - ``depth_m``: (H, W) float32, metres (depth counts x the depth sensor's
      ``get_depth_scale()``), 0 = no return, after the post-processing;
    - ``intrinsics``: those of the output (possibly decimated) depth frame;
    - ``color``: (Hc, Wc, 3) uint8 RGB, the colour image nearest in time
      within ``COLOR_MAX_DT_S``, else None (the colour camera's own image, not
      aligned to depth);
    - ``accel_cam``: (3,) float64 m/s^2 in the depth camera frame (rotated
      with ``accel_profile.get_extrinsics_to(depth_profile)``): the mean of
      the accel samples in the ``IMU_WINDOW_S`` up to the depth frame's
      time (see :meth:`~evland3d.io.realsense_streams.StreamBuffer.accel_for`); None without an accel stream or when the
      samples are stale. librealsense reports specific force (+9.81 along up
      when still), the Frame convention.
    - ``T_world_cam``: None.

    Raises SourceError when pyrealsense2 is missing, no camera is connected,
    the stream profile cannot be resolved, or the bag cannot be played.
    """

    def __init__(self, rs_cfg: RealSenseConfig | None = None, bag_path: str | None = None) -> None:
        rs = import_rs()
        self._rs = rs
        self.cfg = rs_cfg if rs_cfg is not None else RealSenseConfig()
        self.bag_path = None if bag_path is None else str(bag_path)
        self.path = self.bag_path or "realsense"
        self._sensors: list = []
        self._opened: list = []
        self._started = False
        self._closed = False
        self._next_index = 0
        self._buffer = StreamBuffer(live=self.bag_path is None)
        self._output_intrinsics: CameraIntrinsics | None = None
        self._playback = None

        _OPEN_READERS.add(self)
        self._pipeline = rs.pipeline()
        config = rs.config()
        if self.bag_path is not None:
            self._configure_playback(config)
        else:
            self._configure_live(config)
        try:
            self._profile = config.resolve(rs.pipeline_wrapper(self._pipeline))
        except RuntimeError as exc:
            raise SourceError(self._resolve_error(exc)) from None
        self._device = self._profile.get_device()
        try:
            self._setup_streams()
            self._filters = make_filters(self._rs, self.cfg)
            self._open_sensors()
        except BaseException:
            self.close()
            raise
        log.info(
            "%s: depth %s, depth unit %g m, colour %s, accel %s, filters %s",
            self.path,
            profile_text(self._depth_profile),
            self.depth_unit,
            profile_text(self._color_profile) if self._color_profile else "off",
            profile_text(self._accel_profile) if self._accel_profile else "off",
            ", ".join(self.filter_names) or "none",
        )

    # ------------------------------------------------------------ set-up

    def _configure_playback(self, config) -> None:
        p = Path(self.bag_path)
        if not p.exists():
            raise SourceError(f"{p}: no such file")
        if not p.is_file():
            raise SourceError(f"{p}: not a file (expected a librealsense .bag recording)")
        config.enable_device_from_file(str(p), repeat_playback=False)
        self._requested = None  # the bag's own stream profiles

    def _configure_live(self, config) -> None:
        rs, c = self._rs, self.cfg
        try:
            devices = rs.context().query_devices()
            n_devices = len(devices)
        except RuntimeError as exc:
            raise SourceError(f"realsense: cannot list the cameras ({one_line(exc)})") from None
        if n_devices == 0:
            raise SourceError("realsense: no RealSense device connected")
        dev = devices[0]
        if n_devices > 1:
            log.warning("realsense: %d cameras connected, using the first one", n_devices)
        kinds = {str(p.stream_type()) for s in dev.query_sensors() for p in s.get_stream_profiles()}
        if dev.supports(rs.camera_info.serial_number):
            config.enable_device(dev.get_info(rs.camera_info.serial_number))
        config.enable_stream(rs.stream.depth, c.width, c.height, rs.format.z16, c.fps)
        want_color = c.color and str(rs.stream.color) in kinds
        if c.color and not want_color:
            log.warning("realsense: the camera has no colour stream; colour off")
        if want_color:
            config.enable_stream(rs.stream.color, c.width, c.height, rs.format.rgb8, c.fps)
        want_accel = c.imu and str(rs.stream.accel) in kinds
        if c.imu and not want_accel:
            log.info("realsense: the camera has no accelerometer; gravity from the ground plane")
        if want_accel:
            config.enable_stream(rs.stream.accel)
        self._requested = {
            "depth": f"{c.width}x{c.height}@{c.fps} z16",
            "color": f"{c.width}x{c.height}@{c.fps} rgb8" if want_color else None,
            "accel": want_accel,
        }

    def _resolve_error(self, exc: BaseException) -> str:
        if self.bag_path is not None:
            return f"{self.bag_path}: librealsense cannot play it ({one_line(exc)})"
        req = self._requested
        asked = f"depth {req['depth']}" + (f" + colour {req['color']}" if req["color"] else "")
        asked += " + accel" if req["accel"] else ""
        return (
            f"realsense: the camera cannot stream {asked} ({one_line(exc)}); "
            "change realsense.width/height/fps or set realsense.color=false"
        )

    def _setup_streams(self) -> None:
        rs = self._rs
        streams = list(self._profile.get_streams())
        depth = [p for p in streams if p.stream_type() == rs.stream.depth]
        if not depth:
            found = ", ".join(profile_text(p) for p in streams) or "none"
            raise SourceError(f"{self.path}: no depth stream (streams: {found})")
        self._depth_profile = depth[0]
        if self._depth_profile.format() != rs.format.z16:
            raise SourceError(f"{self.path}: depth stream is {profile_text(self._depth_profile)}, expected Z16")
        self.intrinsics = profile_intrinsics(self._depth_profile)

        self._color_profile = None
        if self.cfg.color:
            color = [p for p in streams if p.stream_type() == rs.stream.color]
            if color and str(color[0].format()).split(".")[-1] in COLOR_FORMATS:
                self._color_profile = color[0]
            elif color:
                log.warning("%s: colour stream %s not RGB/BGR; colour off", self.path, profile_text(color[0]))
        self._accel_profile = None
        self._R_depth_accel = np.eye(3)
        if self.cfg.imu:
            accel = [p for p in streams if p.stream_type() == rs.stream.accel]
            self._accel_profile = accel[0] if accel else None
        if self._accel_profile is not None:
            try:
                self._R_depth_accel = rotation_from_extrinsics(
                    self._accel_profile.get_extrinsics_to(self._depth_profile)
                )
            except RuntimeError:
                log.info("%s: no accel-to-depth extrinsics; taking accel axes = depth camera axes", self.path)
        self._stream_texts = [
            profile_text(p) for p in (self._depth_profile, self._color_profile, self._accel_profile) if p is not None
        ]
        self._device_info = {}
        for key, name in (
            ("name", rs.camera_info.name),
            ("serial", rs.camera_info.serial_number),
            ("firmware", rs.camera_info.firmware_version),
            ("product_line", rs.camera_info.product_line),
            ("usb", rs.camera_info.usb_type_descriptor),
        ):
            try:
                if self._device.supports(name):
                    self._device_info[key] = self._device.get_info(name)
            except RuntimeError:
                pass
        self.has_imu = any(
            p.stream_type() in (rs.stream.accel, rs.stream.gyro)
            for s in self._device.query_sensors()
            for p in s.get_stream_profiles()
        )

        wanted = [p for p in (self._depth_profile, self._color_profile, self._accel_profile) if p is not None]
        self._depth_sensor = None
        for sensor in self._device.query_sensors():
            ids = {p.unique_id() for p in sensor.get_stream_profiles()}
            mine = [p for p in wanted if p.unique_id() in ids]
            if not mine:
                continue
            self._sensors.append((sensor, mine))
            if self._depth_profile.unique_id() in ids:
                self._depth_sensor = sensor
        if self._depth_sensor is None or not self._depth_sensor.is_depth_sensor():
            raise SourceError(f"{self.path}: the depth stream's sensor is not a depth sensor")
        self.depth_unit = float(self._depth_sensor.as_depth_sensor().get_depth_scale())
        if not (self.depth_unit > 0 and math.isfinite(self.depth_unit)):
            raise SourceError(f"{self.path}: depth unit {self.depth_unit} is not a positive number")

        if self.bag_path is not None:
            self._playback = self._device.as_playback()
            self._playback.set_real_time(False)
            self._playback.set_status_changed_callback(self._on_status)

    @property
    def filter_names(self) -> list[str]:
        return [name for name, _ in self._filters]

    def _open_sensors(self) -> None:
        for sensor, profiles in self._sensors:
            try:
                sensor.open(profiles)
            except RuntimeError as exc:
                raise SourceError(
                    f"{self.path}: cannot open {sensor.get_info(self._rs.camera_info.name)} ({one_line(exc)})"
                ) from None
            self._opened.append(sensor)

    def _start(self) -> None:
        if self._started:
            return
        if self._closed:
            raise SourceError(f"{self.path}: the reader is closed")
        self._started = True
        # playback starts with the first sensor started: frames of sensors started later
        # would be lost, so it is held paused until all are started
        if self._playback is not None:
            self._playback.pause()
        for sensor, _ in self._sensors:
            try:
                sensor.start(self._on_frame)
            except RuntimeError as exc:
                raise SourceError(
                    f"{self.path}: cannot start {sensor.get_info(self._rs.camera_info.name)} ({one_line(exc)})"
                ) from None
        if self._playback is not None:
            self._playback.resume()

    # --------------------------------------------------- callbacks (librealsense threads)

    def _on_status(self, status) -> None:
        rs, buf = self._rs, self._buffer
        with buf.cond:
            if status == rs.playback_status.playing:
                buf.playing_seen = True
            elif status == rs.playback_status.stopped and buf.playing_seen:
                buf.ended = True
            buf.cond.notify_all()

    def _on_frame(self, frame) -> None:
        try:
            if frame.is_frameset():
                for f in frame.as_frameset():
                    self._on_single(f)
            else:
                self._on_single(frame)
        except Exception as exc:  # never let an exception into librealsense's thread
            with self._buffer.cond:
                self._buffer.callback_error = one_line(exc)
                self._buffer.cond.notify_all()

    def _on_single(self, f) -> None:
        rs, buf = self._rs, self._buffer
        stream = f.profile.stream_type()
        t_s = f.get_timestamp() / 1000.0
        domain = f.get_frame_timestamp_domain()
        if stream == rs.stream.accel:
            m = f.as_motion_frame().get_motion_data()
            with buf.cond:
                buf.accel.append((t_s, domain, np.array([m.x, m.y, m.z], dtype=np.float64)))
                buf.arrivals += 1
                buf.cond.notify_all()
            return
        if stream == rs.stream.color:
            image = np.array(np.asanyarray(f.get_data()), copy=True)
            with buf.cond:
                buf.colors.append((t_s, domain, image, str(f.profile.format()).split(".")[-1]))
                buf.arrivals += 1
                buf.cond.notify_all()
            return
        if stream != rs.stream.depth:
            return
        f.keep()
        # live: stamp the arrival on time.monotonic(), the onboard loop's clock, so a frame that
        # waited in the queue counts as old; a played-back recording has no host time
        entry = DepthEntry(frame=f, t_s=t_s, domain=domain, host_time_s=time.monotonic() if buf.live else None)
        with buf.cond:
            if buf.live:
                if len(buf.depth) >= LIVE_QUEUE_FRAMES:
                    buf.depth.popleft()
                    buf.dropped += 1
            else:
                while len(buf.depth) >= PLAYBACK_QUEUE_FRAMES and not buf.closing:
                    buf.cond.wait(0.1)  # back-pressure: non-real-time playback waits for the consumer
                if buf.closing:
                    return
            buf.depth.append(entry)
            buf.cond.notify_all()

    # ------------------------------------------------------------ consumer

    def _next_entry(self, first: bool) -> DepthEntry | None:
        """The next depth frame; None at the end of a bag; SourceError on a stale stream."""
        buf = self._buffer
        timeout = max(self.cfg.timeout_s, STARTUP_TIMEOUT_S) if first else self.cfg.timeout_s
        deadline = time.monotonic() + timeout
        with buf.cond:
            while True:
                if buf.depth:
                    entry = buf.depth.popleft()
                    buf.cond.notify_all()
                    return entry
                if buf.callback_error is not None:
                    raise SourceError(f"{self.path}: frame callback failed ({buf.callback_error})")
                if buf.ended:
                    return None
                left = deadline - time.monotonic()
                if left <= 0:
                    what = "playback stalled" if self.bag_path is not None else "stale stream"
                    raise SourceError(f"{self.path}: no frame for {float(timeout)} s ({what})")
                buf.cond.wait(min(left, 0.1))

    def _make_frame(self, index: int, entry: DepthEntry) -> Frame:
        try:
            out = entry.frame
            for _, filt in self._filters:
                out = filt.process(out)
            if not out.is_depth_frame():
                raise ValueError(f"post-processing gave a {out.profile.format()} frame, not depth")
            counts = np.asanyarray(out.get_data())
            if counts.ndim != 2 or counts.dtype != np.uint16 or counts.size == 0:
                raise ValueError(f"depth data is {counts.dtype} {counts.shape}, expected (H, W) uint16")
            intr = profile_intrinsics(out.profile)
            if (intr.width, intr.height) != (counts.shape[1], counts.shape[0]):
                raise ValueError(
                    f"image is {counts.shape[1]}x{counts.shape[0]}, intrinsics say {intr.width}x{intr.height}"
                )
            depth_m = np.multiply(counts, np.float32(self.depth_unit), dtype=np.float32)
        except (RuntimeError, ValueError) as exc:
            raise FrameError(f"{self.path}: depth frame {index}: unusable ({one_line(exc)})") from None
        finally:
            entry.frame = None  # release it to librealsense's frame pool
        self._output_intrinsics = intr
        return Frame(
            index=index,
            timestamp=entry.t_s,
            source=self.path,
            depth_m=depth_m,
            intrinsics=intr,
            T_world_cam=None,
            accel_cam=self._buffer.accel_for(entry.t_s, entry.domain, self._R_depth_accel, self.path)
            if self._accel_profile is not None
            else None,
            color=self._buffer.color_for(entry.t_s, entry.domain, self.path)
            if self._color_profile is not None
            else None,
            host_time_s=entry.host_time_s,
        )

    # ------------------------------------------------------------------ API

    @property
    def n_frames(self) -> int | None:
        return None

    @property
    def live(self) -> bool:
        return self.bag_path is None

    def __len__(self) -> int:
        raise TypeError(
            f"{self.path}: a RealSense stream has no length (n_frames is None); iterate reader.frames() instead"
        )

    def read(self, index: int) -> Frame:
        raise TypeError(f"{self.path}: a RealSense stream has no random access; iterate reader.frames()")

    def timestamp(self, index: int) -> float:
        raise TypeError(f"{self.path}: a RealSense stream has no random access; iterate reader.frames()")

    def frames(
        self, max_frames: int | None = None, min_period_s: float = 0.0
    ) -> Iterator[Frame | FrameError | Thinned]:
        """Depth frames as they arrive, indexed 0, 1, ... in arrival order.

        A frame ``RateThinning(min_period_s)`` thins comes as
        ``Thinned`` (never filtered or decoded); a frame that cannot be used
        as its FrameError. Ends after ``max_frames`` (counting every index)
        or at the end of a bag. Live: raises SourceError when no frame comes
        within ``timeout_s`` (``STARTUP_TIMEOUT_S`` for the first one).
        Frames the consumer was too slow for are dropped (live only; counted
        in ``describe()["dropped_frames"]``). Calling ``frames()`` again
        continues the stream.
        """
        self._start()
        thinning = RateThinning(min_period_s)
        n = 0
        while max_frames is None or n < max_frames:
            entry = self._next_entry(first=self._next_index == 0)
            if entry is None:
                return
            index = self._next_index
            self._next_index += 1
            n += 1
            if thinning.thinned(entry.t_s):
                entry.frame = None
                yield Thinned(index, entry.t_s)
                continue
            try:
                yield self._make_frame(index, entry)
            except FrameError as exc:
                exc.frame_index = index
                yield exc

    def describe(self) -> dict:
        """Device, streams, intrinsics, depth unit, filters and IMU of the stream."""
        intr = self.intrinsics
        out = self._output_intrinsics

        def k(i: CameraIntrinsics | None):
            return (
                None
                if i is None
                else {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy}
            )

        return {
            "path": self.path,
            "format": "librealsense playback" if self.bag_path is not None else "librealsense live camera",
            "device": dict(self._device_info),
            "frames": None,
            "streams": list(self._stream_texts),
            "intrinsics": k(intr),
            "output_intrinsics": k(out),
            "depth_unit": self.depth_unit,
            "filters": self.filter_names,
            "has_color": self._color_profile is not None,
            "has_imu": self.has_imu,
            "has_accel": self._accel_profile is not None,
            "has_poses": False,
            "frames_delivered": self._next_index,
            "dropped_frames": self._buffer.dropped,
        }

    def close(self) -> None:
        """Stop and close the sensors (idempotent)."""
        if self._closed:
            return
        self._closed = True
        buf = self._buffer
        with buf.cond:
            buf.closing = True
            buf.cond.notify_all()
        if self._started:
            for sensor, _ in self._sensors:
                try:
                    sensor.stop()
                except RuntimeError as exc:
                    log.debug("%s: stopping a sensor: %s", self.path, one_line(exc))
        for sensor in self._opened:
            try:
                sensor.close()
            except RuntimeError as exc:
                log.debug("%s: closing a sensor: %s", self.path, one_line(exc))
        self._opened = []
        with buf.cond:
            buf.depth.clear()
            buf.colors.clear()
        # Release the librealsense objects now, while the interpreter is fully alive: a
        # playback device destroyed during interpreter shutdown calls back into Python
        # (status callback) from its own thread, which aborts the process.
        self._sensors = []
        self._depth_sensor = None
        self._playback = None
        self._device = None
        self._profile = None
        self._pipeline = None
