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
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from evland3d.errors import ConfigError, OutputError
from evland3d.geometry.camera import backproject, transform_points

log = logging.getLogger(__name__)

#: topic -> schema name (JSON channels: "json")
CHANNELS = {
    "/camera/color": "foxglove.CompressedImage",
    "/camera/depth": "foxglove.RawImage",
    "/camera/annotations": "foxglove.ImageAnnotations",
    "/cloud": "foxglove.PointCloud",
    "/grid/belief": "foxglove.Grid",
    "/grid/cues": "foxglove.Grid",
    "/regions": "foxglove.SceneUpdate",
    "/site": "foxglove.SceneUpdate",
    "/candidates": "json",
    "/site/info": "json",
    "/ibvs": "json",
    "/command": "json",
    "/supervisor": "json",
    "/supervisor/transitions": "foxglove.Log",
    "/tf": "foxglove.FrameTransforms",
    "/pose": "foxglove.PoseInFrame",
}

#: the JSON channels' schemas (advertised to viewers; kept loose: values may be null)
_JSON_SCHEMAS = {
    "/candidates": (
        "evland3d.Candidates",
        ["frame_index", "timestamp", "candidates", "best_region_id", "commit", "region_events"],
    ),
    "/site/info": ("evland3d.Site", ["site"]),
    "/ibvs": (
        "evland3d.Ibvs",
        ["time_s", "state", "features_px", "centroid_px", "target_px", "image_error", "n_tracked", "region_depth_m"],
    ),
    "/command": (
        "evland3d.Command",
        ["time_s", "state", "velocity_body_frd_mps", "request_mode", "landing_target", "reason"],
    ),
    "/supervisor": ("evland3d.Supervisor", ["time_s", "state", "transitions"]),
}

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
        value = int(port)
    except ValueError:
        value = -1
    if not 0 <= value <= 65535 or not host:
        raise ConfigError(f"--live expects [HOST:]PORT (port 0-65535, 0 = any free), got '{text}'")
    return host, value


def _import_foxglove():
    try:
        import foxglove
    except ImportError:
        raise ConfigError("the live view needs the Foxglove SDK: pip install 'evland3d[live]'") from None
    return foxglove


def _jsonable(v):
    """Non-finite floats as null (JSON has no NaN), numpy scalars/arrays as Python values."""
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (np.floating, float)):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def _quat(R: np.ndarray):
    x, y, z, w = Rotation.from_matrix(np.asarray(R, float)).as_quat()
    return x, y, z, w


class LiveView:
    """Publishes a run's state to a Foxglove WebSocket (``listen``) and/or an MCAP file (``record``).

    ``listen``: (host, port) or None; port 0 picks a free one (see ``port``).
    ``record``: path of the MCAP file to write (overwritten), or None.
    Call ``close()`` at the end of the run (it flushes the queue and finishes the MCAP).
    """

    def __init__(self, cfg, listen: tuple[str, int] | None = None, record: str | Path | None = None):
        if listen is None and record is None:
            raise ConfigError("the live view needs a port to serve or a file to record")
        fg = _import_foxglove()
        from foxglove import channels as ch
        from foxglove import messages as m

        self._m = m
        self.cfg = cfg.live
        self.rho_min_m = cfg.feasibility.rho_min_m
        self._ctx = fg.Context()
        self.server = None
        self._writer = None
        self._record = record
        if record is not None:
            try:
                Path(record).parent.mkdir(parents=True, exist_ok=True)
                self._writer = fg.open_mcap(str(record), allow_overwrite=True, context=self._ctx)
            except OSError as exc:
                raise OutputError(f"{record}: cannot write the live recording ({exc.strerror or exc})") from None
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
                raise ConfigError(f"--live {host}:{port}: cannot serve the live view ({exc})") from None
            log.info(
                "live view on ws://%s:%d (open it in Foxglove: Open connection > Foxglove WebSocket)",
                host,
                self.server.port,
            )
        typed = {
            "foxglove.CompressedImage": ch.CompressedImageChannel,
            "foxglove.RawImage": ch.RawImageChannel,
            "foxglove.ImageAnnotations": ch.ImageAnnotationsChannel,
            "foxglove.PointCloud": ch.PointCloudChannel,
            "foxglove.Grid": ch.GridChannel,
            "foxglove.SceneUpdate": ch.SceneUpdateChannel,
            "foxglove.Log": ch.LogChannel,
            "foxglove.FrameTransforms": ch.FrameTransformsChannel,
            "foxglove.PoseInFrame": ch.PoseInFrameChannel,
        }
        self._ch = {}
        for topic, schema in CHANNELS.items():
            if schema == "json":
                name, keys = _JSON_SCHEMAS[topic]
                js = {"title": name, "type": "object", "properties": {k: {} for k in keys}, "required": keys}
                self._ch[topic] = fg.Channel(
                    topic,
                    schema=fg.Schema(name=name, encoding="jsonschema", data=json.dumps(js).encode()),
                    message_encoding="json",
                    context=self._ctx,
                )
            else:
                self._ch[topic] = typed[schema](topic, context=self._ctx)
        self._queue: queue.Queue = queue.Queue(maxsize=self.cfg.queue_frames)
        self._last: dict[str, float] = {}
        self._T_world_cam: np.ndarray | None = None
        self._T_body_cam: np.ndarray | None = None
        self._site = None
        self._last_transition = None
        self._t_frame: float | None = None
        self._frames_have_color = False
        self._rng = np.random.default_rng(0)
        #: jobs handed over / dropped because the queue was full, per stream
        self.sent: dict[str, int] = {}
        self.dropped: dict[str, int] = {}
        #: CPU time the publisher's thread spent per stream, seconds
        self.cpu_s: dict[str, float] = {}
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="evland3d-live", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int | None:
        return None if self.server is None else int(self.server.port)

    # -- the loop's side: cheap copies, never a wait ---------------------------------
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
            img = np.ascontiguousarray(frame.color[:: c.image_decimation, :: c.image_decimation])
            self._submit("color", (self._color, t, img))
        if frame.depth_m is not None and self._due("depth", t):
            d = np.ascontiguousarray(frame.depth_m[:: c.depth_decimation, :: c.depth_decimation])
            self._submit("depth", (self._depth, t, d))
        if self._due("cloud", t):
            self._submit("cloud", (self._cloud, t, frame, T))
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
                            self._grid,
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
                            self._grid,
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
                    self._regions,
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
            self._submit("pose", (self._pose, t, T, None))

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
                "transitions", (self._transitions, t, [(x.time_s, x.from_state, x.to_state, x.reason) for x in new])
            )
        self._T_body_cam = np.array(controller.T_body_cam, float)
        c = self.cfg
        if color is not None and not self._frames_have_color and self._due("color", t):
            # a loop whose frames carry no colour (the simulator's) hands it here
            img = np.ascontiguousarray(color[:: c.image_decimation, :: c.image_decimation])
            self._submit("color", (self._color, t, img))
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
                self._landing,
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
            self._submit("pose", (self._pose, t, self._T_world_cam, self._T_body_cam))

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

    def _ts(self, t: float):
        return self._m.Timestamp.from_epoch_secs(max(float(t), 0.0))

    @staticmethod
    def _ns(t: float) -> int:
        return round(max(float(t), 0.0) * 1e9)

    def _color(self, t, rgb) -> None:
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality]
        )
        if ok:
            self._ch["/camera/color"].log(
                self._m.CompressedImage(timestamp=self._ts(t), frame_id="camera", data=buf.tobytes(), format="jpeg"),
                log_time=self._ns(t),
            )

    def _depth(self, t, depth_m) -> None:
        mm = np.clip(np.nan_to_num(depth_m, nan=0.0) * 1000.0, 0, 65535).astype("<u2")
        self._ch["/camera/depth"].log(
            self._m.RawImage(
                timestamp=self._ts(t),
                frame_id="camera",
                width=mm.shape[1],
                height=mm.shape[0],
                encoding="16UC1",
                step=2 * mm.shape[1],
                data=mm.tobytes(),
            ),
            log_time=self._ns(t),
        )

    def _cloud(self, t, frame, T) -> None:
        n_max = self.cfg.cloud_max_points
        if frame.depth_m is not None and frame.intrinsics is not None:
            h, w = frame.depth_m.shape
            stride = max(1, math.ceil(math.sqrt(h * w / n_max)))
            pts = transform_points(T, backproject(frame.depth_m, frame.intrinsics, stride, 1e-3))
        elif frame.points is not None:
            pts = np.asarray(frame.points, float)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            if frame.points_frame != "world":
                pts = transform_points(T, pts)
        else:
            return
        if len(pts) > n_max:
            pts = pts[np.sort(self._rng.choice(len(pts), n_max, replace=False))]
        m = self._m
        f32 = m.PackedElementFieldNumericType.Float32
        fields = [m.PackedElementField(name=n, offset=4 * i, type=f32) for i, n in enumerate("xyz")]
        self._ch["/cloud"].log(
            m.PointCloud(
                timestamp=self._ts(t),
                frame_id="world",
                pose=self._identity(),
                point_stride=12,
                fields=fields,
                data=np.ascontiguousarray(pts, "<f4").tobytes(),
            ),
            log_time=self._ns(t),
        )

    def _identity(self):
        m = self._m
        return m.Pose(position=m.Vector3(x=0.0, y=0.0, z=0.0), orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))

    def _grid(self, t, topic, corner, cell, layers) -> None:
        m = self._m
        nx = layers[0][1].shape[1]
        data = np.stack([a for _, a in layers], axis=-1).astype("<f4")  # (ny, nx, fields)
        f32 = m.PackedElementFieldNumericType.Float32
        fields = [m.PackedElementField(name=n, offset=4 * i, type=f32) for i, (n, _) in enumerate(layers)]
        pose = m.Pose(
            position=m.Vector3(x=float(corner[0]), y=float(corner[1]), z=0.0),
            orientation=m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
        )
        self._ch[topic].log(
            m.Grid(
                timestamp=self._ts(t),
                frame_id="world",
                pose=pose,
                column_count=nx,
                cell_size=m.Vector2(x=float(cell), y=float(cell)),
                row_stride=4 * len(layers) * nx,
                cell_stride=4 * len(layers),
                fields=fields,
                data=data.tobytes(),
            ),
            log_time=self._ns(t),
        )

    def _disk(self, entity_id, t, c, radius_m, rgba, label, lifetime_s=None):
        m = self._m
        x, y, z = (float(v) if math.isfinite(v) else 0.0 for v in c.center_world)
        q = m.Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
        cyl = m.CylinderPrimitive(
            pose=m.Pose(position=m.Vector3(x=x, y=y, z=z + 0.02), orientation=q),
            size=m.Vector3(x=2 * radius_m, y=2 * radius_m, z=0.02),
            bottom_scale=1.0,
            top_scale=1.0,
            color=m.Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3]),
        )
        text = m.TextPrimitive(
            pose=m.Pose(position=m.Vector3(x=x, y=y, z=z + 0.3), orientation=q),
            billboard=True,
            font_size=14.0,
            scale_invariant=True,
            color=m.Color(r=1.0, g=1.0, b=1.0, a=1.0),
            text=label,
        )
        return m.SceneEntity(
            timestamp=self._ts(t),
            frame_id="world",
            id=entity_id,
            cylinders=[cyl],
            texts=[text],
            metadata=[m.KeyValuePair(key="region_id", value=str(c.region_id))],
        )

    def _regions(self, t, frame_index, cands, best, commit, events, site) -> None:
        m = self._m
        ents = []
        for c in cands[:20]:
            rgba = (
                (0.10, 0.59, 0.25, 0.35 + 0.6 * float(np.clip(c.belief, 0, 1)))
                if c.feasible
                else (0.99, 0.68, 0.38, 0.5)
            )
            ents.append(
                self._disk(f"region {c.region_id}", t, c, max(c.radius_m, 0.05), rgba, f"#{c.region_id} {c.belief:.2f}")
            )
        delete_all = m.SceneEntityDeletion(timestamp=self._ts(t), type=m.SceneEntityDeletionType.All)
        self._ch["/regions"].log(m.SceneUpdate(deletions=[delete_all], entities=ents), log_time=self._ns(t))
        self._ch["/candidates"].log(
            _jsonable(
                {
                    "frame_index": frame_index,
                    "timestamp": t,
                    "candidates": [c.to_json() for c in cands[:20]],
                    "best_region_id": None if best is None else best.region_id,
                    "commit": commit,
                    "region_events": None if events is None else events.to_json(),
                }
            ),
            log_time=self._ns(t),
        )
        site_ents = (
            []
            if site is None
            else [
                self._disk(
                    "site", t, site, site.radius_m, (0.1, 0.3, 1.0, 0.8), f"site #{site.region_id} {site.belief:.2f}"
                )
            ]
        )
        self._ch["/site"].log(m.SceneUpdate(deletions=[delete_all], entities=site_ents), log_time=self._ns(t))
        self._ch["/site/info"].log(_jsonable({"site": None if site is None else site.to_json()}), log_time=self._ns(t))

    def _transitions(self, t, new) -> None:
        m = self._m
        for time_s, a, b, reason in new:
            self._ch["/supervisor/transitions"].log(
                m.Log(
                    timestamp=self._ts(t),
                    level=m.LogLevel.Info,
                    message=f"t={time_s:.2f} s: {a} -> {b} ({reason})",
                    name="supervisor",
                ),
                log_time=self._ns(t),
            )

    def _landing(
        self, t, now_s, state, feats, centroid, target, image_error, n_tracked, depth_m, cmd, tail, have_color
    ) -> None:
        m = self._m
        k = float(self.cfg.image_decimation)
        ns, ts = self._ns(t), self._ts(t)
        t = now_s  # the payloads' time_s: the loop's clock, as in the supervisor's transitions
        self._ch["/ibvs"].log(
            _jsonable(
                {
                    "time_s": t,
                    "state": state,
                    "features_px": np.round(feats, 1),
                    "centroid_px": centroid,
                    "target_px": list(target),
                    "image_error": image_error,
                    "n_tracked": n_tracked,
                    "region_depth_m": depth_m,
                }
            ),
            log_time=ns,
        )
        vel, mode, lt, reason = cmd if cmd is not None else (None, None, False, "")
        self._ch["/command"].log(
            _jsonable(
                {
                    "time_s": t,
                    "state": state,
                    "velocity_body_frd_mps": vel,
                    "request_mode": mode,
                    "landing_target": lt,
                    "reason": reason,
                }
            ),
            log_time=ns,
        )
        self._ch["/supervisor"].log(
            _jsonable(
                {
                    "time_s": t,
                    "state": state,
                    "transitions": [{"time_s": a, "from": b, "to": c, "reason": d} for a, b, c, d in tail],
                }
            ),
            log_time=ns,
        )
        if not have_color:
            return
        pts = [
            m.PointsAnnotation(
                timestamp=ts,
                type=m.PointsAnnotationType.Points,
                thickness=4.0,
                points=[m.Point2(x=float(u) / k, y=float(v) / k) for u, v in feats],
                outline_color=m.Color(r=0.0, g=1.0, b=0.0, a=1.0),
            )
        ]
        tx, ty = target[0] / k, target[1] / k
        pts.append(
            m.PointsAnnotation(
                timestamp=ts,
                type=m.PointsAnnotationType.LineList,
                thickness=2.0,
                points=[
                    m.Point2(x=tx - 8, y=ty),
                    m.Point2(x=tx + 8, y=ty),
                    m.Point2(x=tx, y=ty - 8),
                    m.Point2(x=tx, y=ty + 8),
                ],
                outline_color=m.Color(r=1.0, g=0.0, b=0.0, a=1.0),
            )
        )
        circles = (
            []
            if centroid is None
            else [
                m.CircleAnnotation(
                    timestamp=ts,
                    position=m.Point2(x=centroid[0] / k, y=centroid[1] / k),
                    diameter=12.0,
                    thickness=2.0,
                    outline_color=m.Color(r=1.0, g=1.0, b=0.0, a=1.0),
                    fill_color=m.Color(r=0.0, g=0.0, b=0.0, a=0.0),
                )
            ]
        )
        self._ch["/camera/annotations"].log(m.ImageAnnotations(timestamp=ts, circles=circles, points=pts), log_time=ns)

    def _pose(self, t, T_world_cam, T_body_cam) -> None:
        m = self._m
        ts = self._ts(t)

        def tf(parent, child, T):
            x, y, z, w = _quat(T[:3, :3])
            return m.FrameTransform(
                timestamp=ts,
                parent_frame_id=parent,
                child_frame_id=child,
                translation=m.Vector3(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                rotation=m.Quaternion(x=x, y=y, z=z, w=w),
            )

        tfs = [tf("world", "camera", T_world_cam)]
        T_vehicle = T_world_cam
        if T_body_cam is not None:
            T_vehicle = T_world_cam @ np.linalg.inv(T_body_cam)
            tfs.append(tf("world", "base_link", T_vehicle))
        self._ch["/tf"].log(m.FrameTransforms(transforms=tfs), log_time=self._ns(t))
        x, y, z, w = _quat(T_vehicle[:3, :3])
        self._ch["/pose"].log(
            m.PoseInFrame(
                timestamp=ts,
                frame_id="world",
                pose=m.Pose(
                    position=m.Vector3(x=float(T_vehicle[0, 3]), y=float(T_vehicle[1, 3]), z=float(T_vehicle[2, 3])),
                    orientation=m.Quaternion(x=x, y=y, z=z, w=w),
                ),
            ),
            log_time=self._ns(t),
        )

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
                failed = OutputError(f"{self._record}: cannot write the live recording ({exc})")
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
