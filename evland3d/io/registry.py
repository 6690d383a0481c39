"""Pick the reader from the source (DESIGN.md "Contract: inputs")."""
from __future__ import annotations

from pathlib import Path

from evland3d.config import RealSenseConfig
from evland3d.errors import SourceError
from evland3d.io.base import Reader


def open_source(source: str, rate_hz: float = 10.0, load_color: bool = False,
                rs_cfg: RealSenseConfig | None = None, via_librealsense: bool = False) -> Reader:
    """A reader for ``source``: ``sitl://127.0.0.1:PORT`` (the camera of ``evland3d sitl``), ``realsense`` (the live camera), a ``.bag``, a TUM folder, a PLY/PCD file or folder.

    ``rs_cfg`` (default ``RealSenseConfig()``) sets the stream and post-processing of the
    live camera, and of a ``.bag`` when ``via_librealsense`` is set: then the bag is
    played back by librealsense through the live reader instead of being read by the
    pure-Python reader (for tests and comparison; needs pyrealsense2). For these two,
    colour follows ``rs_cfg.color``, not ``load_color``.
    """
    if source.lower().startswith("sitl:"):
        from evland3d.io.sitl import SitlReader

        return SitlReader(source)
    if source == "realsense":
        from evland3d.io.realsense_live import RealSenseLiveReader

        return RealSenseLiveReader(rs_cfg if rs_cfg is not None else RealSenseConfig())
    p = Path(source)
    if not p.exists():
        raise SourceError(f"{p}: no such file or folder")
    if p.is_file() and p.suffix.lower() == ".bag":
        if via_librealsense:
            from evland3d.io.realsense_live import RealSenseLiveReader

            return RealSenseLiveReader(rs_cfg if rs_cfg is not None else RealSenseConfig(), bag_path=str(p))
        from evland3d.io.realsense_bag import RealSenseBagReader

        return RealSenseBagReader(str(p), load_color=load_color)
    if p.is_dir() and (p / "depth.txt").is_file():
        from evland3d.io.tum import TumReader

        return TumReader(p, load_color=load_color)
    if p.suffix.lower() in (".ply", ".pcd") or p.is_dir():
        from evland3d.io.cloud import CloudReader

        return CloudReader(p, rate_hz=rate_hz)
    raise SourceError(f"{p}: unknown source type (expected a .bag, a TUM folder with depth.txt, "
                      "or .ply/.pcd files)")
