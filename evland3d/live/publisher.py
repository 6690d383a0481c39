"""``LiveView``: a run observer that publishes Foxglove channels (see the package docstring).

Frames: ``world`` (the gravity-aligned world frame, NWU, metres), ``camera``
(optical: x right, y down, z forward) and ``base_link`` (body FRD) once the
landing controller is known. Channels (topic: schema):

=========================== ===================================================================
/camera/color               foxglove.CompressedImage (JPEG, every ``image_decimation``-th pixel)
/camera/depth               foxglove.RawImage (16UC1, millimetres, every ``depth_decimation``-th)
/camera/annotations         foxglove.ImageAnnotations on /camera/color: tracked ORB features,
                            the IBVS centroid s (circle) and target s* (cross)
/cloud                      foxglove.PointCloud, world frame, at most ``cloud_max_points``
/grid/belief                foxglove.Grid, world frame, field ``belief`` (p(safe))
/grid/cues                  foxglove.Grid, fields height_m, flatness_m, slope_deg, obstacle_m,
                            likelihood (last frame-wise values; NaN: never observed)
/regions                    foxglove.SceneUpdate: each candidate's inscribed disk, "#id belief"
/site                       foxglove.SceneUpdate: the committed site's disk
/candidates                 JSON: frame, ranked candidates (persistent ids), best, commit, events
/site/info                  JSON: the committed site (region id, centre, radius, belief) or null
/ibvs                       JSON: tracked features, centroid, target, image error, region depth
/command                    JSON: supervisor state and the velocity command (body FRD, m/s)
/supervisor                 JSON: state and every transition so far this run (bounded)
/supervisor/transitions     foxglove.Log: one line per transition
/tf                         foxglove.FrameTransforms: world -> camera (-> base_link)
/pose                       foxglove.PoseInFrame: the vehicle (base_link, else camera) in world
=========================== ===================================================================

Grids are the observed part of the belief grid (bounding box of cells ever
observed), every ``grid_decimation``-th cell; cell (0, 0) of a message has its
lower-left corner at the message pose, as in ``BeliefGrid``.

This module is the loop's side (what is due, copied, handed to the thread) and
the thread itself; :mod:`evland3d.live.messages` builds and logs the messages.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import threading
import time
from pathlib import Path

import numpy as np

from evland3d.config import live_image_stride
from evland3d.errors import ConfigError, OutputError, OutputGone
from evland3d.inputs import port_number
from evland3d.live.messages import ChannelEncoders, open_channels
from evland3d.outputs import (
    FileLock,
    Overwritable,
    make_folder,
    output_error,
    refuse_dangling_link,
    refuse_if_written,
    refuse_unless_ours,
)

log = logging.getLogger(__name__)

CUE_FIELDS = (
    ("height_m", "height"),
    ("flatness_m", "flatness"),
    ("slope_deg", "slope"),
    ("obstacle_m", "obstacle"),
    ("likelihood", "likelihood"),
)
#: how long close() waits for the WebSocket server to stop, seconds
SERVER_STOP_WAIT_S = 2.0
#: transitions carried in each /supervisor message (the latest)
SUPERVISOR_TRANSITIONS = 20


def parse_listen(text: str) -> tuple[str, int]:
    """``"PORT"`` -> (127.0.0.1, PORT); ``"HOST:PORT"`` / ``"[V6HOST]:PORT"`` -> (HOST, PORT)."""
    host, _, port = text.rpartition(":")
    host = host.strip("[]") if host else "127.0.0.1"
    try:
        value = port_number(port)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535 or not host:
        raise ConfigError(f"--live expects [HOST:]PORT (port 0-65535, 0 = any free), got '{text}'")
    return host, value


def listen_url(host: str, port: int) -> str:
    """The ``ws://`` address a viewer opens: an IPv6 host in brackets (``ws://[::1]:8765``)."""
    return f"ws://[{host}]:{port}" if ":" in host else f"ws://{host}:{port}"


def serves_beyond_this_machine(host: str) -> bool:
    """True unless ``host`` is a loopback address or ``localhost`` (a wildcard serves every interface)."""
    import ipaddress

    if host.lower() == "localhost":
        return False
    try:
        return not ipaddress.ip_address(host).is_loopback
    except ValueError:
        return True  # a name: it may resolve anywhere


def _import_foxglove():
    try:
        import foxglove
    except ImportError:
        raise ConfigError("the live view needs the Foxglove SDK: pip install 'evland3d[live]'") from None
    return foxglove


#: the SDK's chunk size (``MCAPWriteOptions.chunk_size``): a file system with less free space than one
#: chunk when the SDK reports a failed write was full when it wrote
MCAP_CHUNK_BYTES = 1 << 20
MCAP_MAGIC = b"\x89MCAP0\r\n"
#: what a cut live recording is renamed to (``recording_failed``): never taken for a whole one
PARTIAL_SUFFIX = ".partial"
#: what a live recording is, for ``outputs.FileLock``: a file given as ``--live-record`` that is no MCAP (the
#: user's notes) is never written over; an earlier recording (an MCAP, also one cut short) is
LIVE_RECORDING = Overwritable(
    "an MCAP file", lambda first: first.startswith(MCAP_MAGIC[:6]), "--live-record", "it does not start as one does"
)


def write_failure_cause(path: Path, exc: BaseException) -> str:
    """Why the SDK could not write the MCAP at ``path``, as the kernel said it to the SDK.

    The SDK keeps only its own words ("MCAP error: I/O error from writing ...", or at close "attempted
    another write after a write method failed"), never the first failure's cause: it is found again
    from the file and its file system. At the size limit of the process (``RLIMIT_FSIZE``): "File too
    large"; less free space than one chunk: "No space left on device"; else the SDK's words."""
    import os
    import resource

    try:
        size = path.stat().st_size
        limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        if limit != resource.RLIM_INFINITY and size + MCAP_CHUNK_BYTES > limit:
            return os.strerror(errno.EFBIG)
        fs = os.statvfs(path.parent)
        free = (fs.f_bfree if os.geteuid() == 0 else fs.f_bavail) * fs.f_frsize
        if path.is_file() and free < MCAP_CHUNK_BYTES:
            return os.strerror(errno.ENOSPC)
    except OSError:
        pass
    return f"{type(exc).__name__}: {exc}"


def recording_failed(path: Path, exc: BaseException, written: Path | None = None) -> OutputError:
    """The one line of a live recording the SDK could not finish (``write_failure_cause``).

    ``path`` is the recording the user named; ``written`` the ``.partial`` file the SDK wrote for it
    (``LiveView``), or None when it wrote ``path`` itself (a device, or a caller of its own). A regular file
    left without its MCAP footer (the SDK's writes stopped at the first failure) is kept as ``NAME.partial``:
    what was written is kept (MCAP readers read a file without its summary, e.g. ``mcap recover``), and nothing
    at the path given claims a whole recording. A ``written`` file with nothing in it is removed."""
    import os

    file = path if written is None else written
    line = f"{path}: cannot write the live recording ({write_failure_cause(file, exc)})"
    try:
        if not file.is_file():  # a device (/dev/full)
            return OutputError(line)
        if file.stat().st_size == 0:  # nothing written
            if written is not None:
                _remove_quietly(written)
            return OutputError(line)
        with open(file, "rb") as f:
            f.seek(max(0, file.stat().st_size - len(MCAP_MAGIC)))
            whole = f.read() == MCAP_MAGIC
        if whole:  # finished after all: nothing cut
            return OutputError(line if written is None else f"{line}; what was written is kept as {written}")
        partial = written
        if partial is None:
            partial = path.with_name(path.name + PARTIAL_SUFFIX)
            if os.path.lexists(partial):
                return OutputError(f"{line}; {path} is cut short (no MCAP footer)")
            os.rename(path, partial)
    except OSError:
        return OutputError(f"{line}; {file} is cut short (no MCAP footer)")
    return OutputError(f"{line}; what was written is kept, cut short (no MCAP footer), as {partial}")


def mcap_profile(path: Path) -> str | None:
    """The profile of the MCAP file at ``path`` (its Header record: "" for the Foxglove SDK's live recordings,
    "ros2" for a ROS 2 bag's), None when it is none (missing, no MCAP, unreadable)."""
    import struct

    try:
        with open(path, "rb") as f:
            head = f.read(len(MCAP_MAGIC) + 13 + 256)
    except OSError:
        return None
    if not head.startswith(MCAP_MAGIC) or len(head) < len(MCAP_MAGIC) + 13 or head[len(MCAP_MAGIC)] != 0x01:
        return None
    start = len(MCAP_MAGIC) + 9  # opcode 1 (Header), uint64 record length, then the profile: uint32 length, bytes
    (n,) = struct.unpack_from("<I", head, start)
    profile = head[start + 4 : start + 4 + n]
    return profile.decode("utf-8", "replace") if len(profile) == n else None


def partial_path(record: Path) -> Path | None:
    """Where a live recording at ``record`` is written until its run ends (``RECORD.partial``), None when that name
    is longer than the file system takes (the recording is then written at ``record`` itself)."""
    partial = record.with_name(record.name + PARTIAL_SUFFIX)
    return partial if _fits(partial) else None


def _fits(path: Path) -> bool:
    """Whether the name of ``path`` is no longer than its folder's file system takes (``PC_NAME_MAX``)."""
    try:
        name_max = os.pathconf(path.parent if path.parent.exists() else ".", "PC_NAME_MAX")
    except (OSError, ValueError):
        name_max = 255
    return len(os.fsencode(path.name)) <= name_max


def _free_name(partial: Path) -> Path | None:
    """The first of ``NAME.partial.1``, ``.2``, ... that names nothing and fits the file system (None after 999)."""
    for n in range(1, 1000):
        kept = partial.with_name(f"{partial.name}.{n}")
        if not _fits(kept):
            return None
        if not os.path.lexists(kept):
            return kept
    return None


def _remove_quietly(path: Path) -> None:
    """Remove ``path``, a recording this run made and holds nothing; one that cannot be is left (logged)."""
    try:
        path.unlink()
    except OSError as exc:
        log.info("live view: could not remove the empty live recording %s (%s)", path, exc.strerror or exc)


class LiveView:
    """Publishes a run's state to a Foxglove WebSocket (``listen``) and/or an MCAP file (``record``).

    ``listen``: (host, port) or None; port 0 picks a free one (see ``port``).
    ``record``: path of the MCAP file to write, or None. It is written as ``RECORD.partial`` and renamed
    ``RECORD`` at ``close``, replacing an earlier recording there only then; a run no frame reached (refused or
    stopped before its first frame) leaves nothing, and the earlier recording stays.
    Call ``close()`` at the end of the run (it flushes the queue and finishes the MCAP).
    """

    def __init__(self, cfg, listen: tuple[str, int] | None = None, record: str | Path | None = None):
        if listen is None and record is None:
            raise ConfigError("the live view needs a port to serve or a file to record")
        fg = _import_foxglove()
        from foxglove import channels as ch
        from foxglove import messages as m

        self.cfg = cfg.live
        self.rho_min_m = cfg.feasibility.rho_min_m
        self._ctx = fg.Context()
        self.server = None
        self._writer = None
        self._record = None if record is None else Path(record)
        #: the file the SDK writes: ``RECORD.partial`` until the run ends well, then renamed ``RECORD``, so an
        #: earlier recording at ``RECORD`` stays whole until a new one replaces it (and stays when the run records
        #: no frame); a device (``/dev/null``) is written directly
        self._written: Path | None = None
        self._target: Path | None = None
        self._record_lock: FileLock | None = None
        if self._record is not None:
            self._written = self._open_recording(fg, self._record)
        if listen is not None:
            host, port = listen
            try:
                self.server = fg.start_server(
                    name="evland3d",
                    host=host,
                    port=port,
                    context=self._ctx,
                    message_backlog_size=self.cfg.backlog_messages,
                )
            except Exception as exc:  # the SDK raises its own error type for a busy/bad address
                if self._writer is not None:
                    self._writer.close()
                    if self._written != self._record:  # nothing of this run's is left; an earlier one stays
                        _remove_quietly(self._written)
                if self._record_lock is not None:
                    self._record_lock.close()
                raise ConfigError(f"--live {host}:{port}: cannot serve the live view ({exc})") from None
            log.info(
                "live view on %s (open it in Foxglove: Open connection > Foxglove WebSocket)",
                listen_url(host, self.server.port),
            )
            if serves_beyond_this_machine(host):
                log.warning(
                    "the live view serves %s beyond this machine (%s): it has no authentication; "
                    "anyone who can reach the port sees the run",
                    listen_url(host, self.server.port),
                    "every interface" if host in ("0.0.0.0", "::") else "not a loopback address",
                )
        self._encode = ChannelEncoders(self.cfg, m, open_channels(fg, ch, self._ctx))
        self._queue: queue.Queue = queue.Queue(maxsize=self.cfg.queue_frames)
        self._last: dict[str, float] = {}
        self._T_world_cam: np.ndarray | None = None
        self._T_body_cam: np.ndarray | None = None
        self._site = None
        self._last_transition = None
        self._t_frame: float | None = None
        self._frames_have_color = False
        #: jobs handed over / dropped because the queue was full, per stream
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        #: CPU time the publisher's thread spent per stream, seconds
        self.cpu_s: dict[str, float] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="evland3d-live", daemon=True)
        self._thread.start()

    def _open_recording(self, fg, record: Path) -> Path:
        """Lock and open the file the SDK writes for ``record`` (see ``_written``); returns its path."""
        from evland3d.inputs import file_problem

        why = file_problem(record)
        if why is not None and why.startswith("is a"):  # a FIFO would block the run until read
            raise OutputError(f"{record}: cannot write the live recording ({why}, not a file)")
        refuse_dangling_link(record)
        make_folder(record.parent, "cannot write the live recording")
        written = self._target = record
        if not os.path.lexists(record) or record.is_file():
            refuse_unless_ours(record, LIVE_RECORDING)  # the user's notes at RECORD: never replaced
            profile = mcap_profile(record)
            if profile not in (None, ""):  # a ROS 2 bag's MCAP (profile "ros2"), which process reads
                raise OutputError(
                    f"{record}: an MCAP recording of profile {profile!r} (a ROS 2 bag: no live "
                    "recording), and --live-record writes the file anew; move it or give another --live-record"
                )
            if record.is_symlink():  # a link to a recording: the file it names is written anew, the link stays
                self._target = Path(os.path.realpath(record))
            refuse_if_written(self._target, record)  # a file another run writes (its own FILE.partial, h17)
            partial = partial_path(self._target)
            if partial is not None:  # else a name too long for its partial's (h16): written directly, as before
                written = partial
        if written != record and (written.is_symlink() or (os.path.lexists(written) and not written.is_file())):
            raise OutputError(  # a link (to /dev/null, to the user's file) would take the recording elsewhere
                f"{written}: is where --live-record {record} is written until the run ends, and it is "
                f"{'a symbolic link' if written.is_symlink() else 'no regular file'}; move it or give another "
                "--live-record"
            )
        created = not os.path.lexists(written)
        # locked before the SDK opens (and truncates) it: a second run's recording is refused
        self._record_lock = FileLock(written, " the live recording", ours=LIVE_RECORDING, for_path=record)
        if written != record and not created and written.stat().st_size > 0:
            # an earlier run's recording cut short (killed, or its disk full): kept under a new name rather than
            # refused (a companion restarted after a crash would not fly again until someone moved it, h16); refused
            # only when no name is free
            kept = _free_name(written)
            if kept is None:  # 999 kept already (a crash loop), or a name that cannot grow: nothing is replaced
                self._record_lock.close()
                raise OutputError(
                    f"{written}: holds an earlier run's cut live recording, and no free name beside it to keep it "
                    "(FILE.partial.1 to .999 taken, or too long); move them or give another --live-record"
                )
            try:  # the lock held across the rename: a second run started at once is refused, not kept over it
                os.rename(written, kept)
            except OSError as exc:
                self._record_lock.close()
                raise output_error(written, exc, "cannot keep an earlier run's cut recording aside") from None
            log.warning("%s: an earlier run's live recording, cut short, is kept as %s", written, kept)
            earlier, created = self._record_lock, True
            try:
                self._record_lock = FileLock(written, " the live recording", ours=LIVE_RECORDING, for_path=record)
            finally:
                earlier.close()
        try:
            self._writer = fg.open_mcap(str(written), allow_overwrite=True, context=self._ctx)
        except OSError as exc:
            self._record_lock.close()
            if created:  # the lock's empty file: nothing of this run's is left
                _remove_quietly(written)
            raise output_error(record, exc, "cannot write the live recording") from None
        return written

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    # -- the loop's side: cheap copies, never a wait ---------------------------------
    def _colour_sample(self, color: np.ndarray) -> np.ndarray:
        """The colour image as sent: every ``live_image_stride``-th pixel (the annotations are drawn at it)."""
        k = live_image_stride(color.shape, self.cfg.image_decimation)
        self._encode.colour_stride = k
        return np.ascontiguousarray(color[::k, ::k])

    def _due(self, stream: str, t: float, hz: float | None = None) -> bool:
        """Whether ``stream`` is due at data time ``t`` (its rate: ``live.<stream>_hz`` unless given)."""
        hz = getattr(self.cfg, f"{stream}_hz") if hz is None else hz
        if hz <= 0:
            return False
        last = self._last.get(stream)
        if last is not None and last <= t < last + 1.0 / hz - 1e-9:
            return False
        self._last[stream] = t
        return True

    def _submit(self, stream: str, job) -> None:
        try:
            self._queue.put_nowait((stream, job))
            self.sent[stream] = self.sent.get(stream, 0) + 1
        except queue.Full:
            self.dropped[stream] = self.dropped.get(stream, 0) + 1

    def on_skip(self, frame_index: int, error: str) -> None:
        return None

    def on_frame(self, pipeline, frame, result, committed_now: bool = False) -> None:
        t = float(result.timestamp)
        self._t_frame = t
        self._frames_have_color = frame.color is not None
        T = np.array(result.T_world_cam, float)
        self._T_world_cam = T
        if committed_now:
            self._site = result.best
        c = self.cfg
        if frame.color is not None and self._due("color", t):
            self._submit("color", (self._encode.color, t, self._colour_sample(frame.color)))
        if frame.depth_m is not None and self._due("depth", t):
            k = live_image_stride(frame.depth_m.shape, c.depth_decimation)
            d = np.ascontiguousarray(frame.depth_m[::k, ::k])
            self._submit("depth", (self._encode.depth, t, d))
        if self._due("cloud", t):
            self._submit("cloud", (self._encode.cloud, t, frame, T))
        grid_due, cues_due = self._due("grid", t), self._due("cues", t)
        if grid_due or cues_due:
            g = pipeline.grid
            seen = g.layers["n_obs"] > 0
            rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
            if len(rows):
                k = c.grid_decimation
                box = (slice(rows[0], rows[-1] + 1, k), slice(cols[0], cols[-1] + 1, k))
                corner = g.origin_xy + np.array([cols[0], rows[0]]) * g.resolution_m
                cell = g.resolution_m * k
                if grid_due:
                    self._submit(
                        "grid",
                        (
                            self._encode.grid,
                            t,
                            "/grid/belief",
                            corner,
                            cell,
                            [("belief", g.layers["belief"][box].astype(np.float32))],
                        ),
                    )
                if cues_due:
                    self._submit(
                        "cues",
                        (
                            self._encode.grid,
                            t,
                            "/grid/cues",
                            corner,
                            cell,
                            [(name, g.layers[layer][box].astype(np.float32)) for name, layer in CUE_FIELDS],
                        ),
                    )
        if self._due("regions", t):
            self._submit(
                "regions",
                (
                    self._encode.regions,
                    t,
                    result.frame_index,
                    list(result.candidates),
                    result.best,
                    bool(result.commit),
                    result.region_events,
                    self._site,
                ),
            )
        if self._T_body_cam is None and self._due("pose", t, c.landing_hz):  # no landing loop: the camera
            self._submit("pose", (self._encode.pose, t, T, None))

    def on_landing(self, now_s: float, state: str, controller, info, color) -> None:
        # stamps: the data time of the frame this step followed (the loop's clock ``now_s`` may be
        # another clock, e.g. monotonic onboard against the camera's); payloads carry ``now_s`` too
        t = self._t_frame if self._t_frame is not None else float(now_s)
        self._site = controller.site
        sup = controller.supervisor
        trs = sup.transitions
        if trs and trs[-1] is not self._last_transition:
            seen = next((i for i in range(len(trs) - 1, -1, -1) if trs[i] is self._last_transition), None)
            new = trs if seen is None else trs[seen + 1 :]
            self._last_transition = trs[-1]
            self._submit(
                "transitions",
                (self._encode.transitions, t, [(x.time_s, x.from_state, x.to_state, x.reason) for x in new]),
            )
        self._T_body_cam = np.array(controller.T_body_cam, float)
        if color is not None and not self._frames_have_color and self._due("color", t):
            # a loop whose frames carry no colour (the simulator's) hands it here
            self._submit("color", (self._encode.color, t, self._colour_sample(color)))
        if not self._due("landing", t):
            return
        tr = controller.tracker
        feats = tr.points.astype(float).copy() if tr.locked and tr.points is not None else np.zeros((0, 2))
        intr = controller.intrinsics
        d = sup.last_directive
        cmd = (
            None
            if d is None
            else (
                None if d.velocity is None else np.asarray(d.velocity, float).copy(),
                d.request_mode,
                bool(d.landing_target),
                d.reason,
            )
        )
        tail = [(x.time_s, x.from_state, x.to_state, x.reason) for x in trs[-SUPERVISOR_TRANSITIONS:]]
        self._submit(
            "landing",
            (
                self._encode.landing,
                t,
                float(now_s),
                state,
                feats,
                info.centroid_px,
                (intr.cx, intr.cy),
                info.image_error,
                info.n_tracked,
                info.region_depth_m,
                cmd,
                tail,
                color is not None,
            ),
        )
        if self._T_world_cam is not None:
            self._submit("pose", (self._encode.pose, t, self._T_world_cam, self._T_body_cam))

    # -- the publisher's thread: encode and log -----------------------------------------
    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                return
            stream, job = item
            t0 = time.thread_time()
            try:
                job[0](*job[1:])
            except Exception:  # a message that cannot be built must not end the view
                log.exception("live view: could not publish %s", stream)
            self.cpu_s[stream] = self.cpu_s.get(stream, 0.0) + time.thread_time() - t0
            time.sleep(0)  # hand the GIL back between messages: the loop's thread waits less

    # -- end ------------------------------------------------------------------------------
    def close(self, timeout_s: float = 10.0) -> None:
        """Publish what is queued, finish the MCAP file, stop the server. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(None, timeout=timeout_s)
            self._thread.join(timeout_s)
        except queue.Full:
            pass
        if self._thread.is_alive():
            log.warning("live view: the publisher did not finish within %.0f s; messages left unsent", timeout_s)
        failed = None
        if self._writer is not None:
            try:
                self._writer.close()
            except Exception as exc:  # the SDK's error for a write the disk refused (a full disk)
                failed = recording_failed(self._record, exc, self._written)
        gone = self._record_lock.gone() if self._record_lock is not None else None
        if self._record is not None and failed is None and gone is not None:  # moved beside the run (h23 F7)
            failed = OutputGone(f"{self._written}: {gone} while this run recorded into it; {self._record} not written")
        if self._record is not None and failed is None and self._written.is_file():
            if self._t_frame is None:
                # a run refused or stopped before its first frame: no recording of it is left (was: an empty
                # MCAP), and an earlier one at the path stays
                _remove_quietly(self._written)
                log.info("live view: no frame reached the live recording %s; nothing written", self._record)
            elif self._written != self._target:
                try:
                    os.replace(self._written, self._target)
                except OSError as exc:
                    why = output_error(self._record, exc, "cannot write the live recording")
                    failed = OutputError(f"{why}; what was recorded is kept, whole, as {self._written}")
        if self._record_lock is not None:
            self._record_lock.close()
        if self.server is not None:
            # the SDK's stop waits for every viewer to close; one that stopped reading (a vanished
            # radio link) holds it until its TCP connection times out: do not wait for that here
            stopper = threading.Thread(target=self.server.stop, name="evland3d-live-stop", daemon=True)
            stopper.start()
            stopper.join(SERVER_STOP_WAIT_S)
            if stopper.is_alive():
                log.info("live view: a viewer is not answering; the server stops in the background")
        if self.dropped:
            log.info("live view: dropped (queue full) %s", self.dropped)
        if failed is not None:
            raise failed
