"""Pick the reader from the source (DESIGN.md "Contract: inputs")."""
from __future__ import annotations

from pathlib import Path

from evland3d.errors import SourceError
from evland3d.io.base import Reader


def open_source(source: str, rate_hz: float = 10.0, load_color: bool = False) -> Reader:
    """A reader for ``source``: a ``.bag``, a TUM folder, a PLY/PCD file or folder."""
    p = Path(source)
    if not p.exists():
        raise SourceError(f"{p}: no such file or folder")
    if p.is_file() and p.suffix.lower() == ".bag":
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
