"""Foxglove messages of the live view: its channels and one encoder per stream.

Runs on the live view's own thread (``LiveView`` hands it copies); every
message is logged with ``log_time`` = the data time in ns. Frames, topics and
schemas: the :mod:`evland3d.live.publisher` docstring.
"""

from __future__ import annotations

import json
import math

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from evland3d.geometry.camera import backproject, transform_points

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


def open_channels(fg, ch, ctx) -> dict:
    """{topic: channel} for every topic of ``CHANNELS`` in the Foxglove context ``ctx``
    (``fg``: the foxglove module, ``ch``: ``foxglove.channels``)."""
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
    out = {}
    for topic, schema in CHANNELS.items():
        if schema == "json":
            name, keys = _JSON_SCHEMAS[topic]
            js = {"title": name, "type": "object", "properties": {k: {} for k in keys}, "required": keys}
            out[topic] = fg.Channel(
                topic,
                schema=fg.Schema(name=name, encoding="jsonschema", data=json.dumps(js).encode()),
                message_encoding="json",
                context=ctx,
            )
        else:
            out[topic] = typed[schema](topic, context=ctx)
    return out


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


class ChannelEncoders:
    """Builds and logs each stream's messages (``cfg``: the ``live`` config section;
    ``m``: ``foxglove.messages``; ``channels``: from ``open_channels``)."""

    def __init__(self, cfg, m, channels: dict) -> None:
        self.cfg = cfg
        self._m = m
        self._ch = channels
        self._rng = np.random.default_rng(0)
        #: the stride the last colour image was sent at (``config.live_image_stride``): the annotations' scale
        self.colour_stride = cfg.image_decimation

    def _ts(self, t: float):
        return self._m.Timestamp.from_epoch_secs(max(float(t), 0.0))

    @staticmethod
    def _ns(t: float) -> int:
        return round(max(float(t), 0.0) * 1e9)

    def color(self, t, rgb) -> None:
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.cfg.jpeg_quality]
        )
        if ok:
            self._ch["/camera/color"].log(
                self._m.CompressedImage(timestamp=self._ts(t), frame_id="camera", data=buf.tobytes(), format="jpeg"),
                log_time=self._ns(t),
            )

    def depth(self, t, depth_m) -> None:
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

    def cloud(self, t, frame, T) -> None:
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

    def grid(self, t, topic, corner, cell, layers) -> None:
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

    def regions(self, t, frame_index, cands, best, commit, events, site) -> None:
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

    def transitions(self, t, new) -> None:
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

    def landing(
        self, t, now_s, state, feats, centroid, target, image_error, n_tracked, depth_m, cmd, tail, have_color
    ) -> None:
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
        if have_color:
            self._annotations(ts, ns, feats, centroid, target)

    def _annotations(self, ts, ns: int, feats, centroid, target) -> None:
        """/camera/annotations on the decimated colour image: features, target s* (cross), centroid s (circle)."""
        m = self._m
        k = float(self.colour_stride)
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

    def pose(self, t, T_world_cam, T_body_cam) -> None:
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
