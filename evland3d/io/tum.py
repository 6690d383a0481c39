"""TUM RGB-D layout reader: a folder with ``depth.txt`` (docs/design.md "Contract: inputs")."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np

from evland3d.errors import FrameError, SourceError
from evland3d.geometry.checks import DEFAULT_MAX_POSE_RATE_DPS, DEFAULT_MAX_POSE_SPEED_MPS
from evland3d.inputs import file_problem
from evland3d.io.base import Reader
from evland3d.io.common import (
    ASSOCIATION_WINDOW_S,
    POSE_ACCEL_CHECK_FRAMES,
    UnusableColour,
    nearest_index,
    nearest_indices,
    present,
    read_accelerometer,
    read_camera_json,
    read_image,
    read_timestamped_files,
    read_tum_trajectory,
    sort_by_time,
    warn_poses_tilted_from_gravity,
    warn_repeated_listings,
    warn_unread_side_files,
)
from evland3d.io.freshness import HISTORY
from evland3d.types import CameraIntrinsics, Frame

log = logging.getLogger(__name__)

#: TUM Freiburg 1 intrinsics and depth scale, used without camera.json
TUM_FR1 = CameraIntrinsics(640, 480, 517.3, 516.5, 318.6, 255.3)
TUM_DEPTH_SCALE = 5000.0
#: when this many first listed depth images (or all, if fewer) are missing, the folder is refused at once:
#: a depth.txt of 2,000,000 lines into nothing took 47 s to skip frame by frame before the one error line
MISSING_FIRST_FRAMES = 100
#: nearer than any depth camera measures (m): a float image read to this is in other units than depth_scale says
FLOAT_METRES_MIN_M = 0.05
#: the timed side files of a TUM folder: (what a depth frame has of one, what the file holds)
SIDE_FILES = {
    "groundtruth.txt": ("a groundtruth pose", "poses"),
    "accelerometer.txt": ("an accelerometer sample", "accelerometer samples"),
    "rgb.txt": ("a colour image", "colour images"),
}


class TumReader(Reader):
    """Depth frames (and optional RGB, poses, accelerometer) of a TUM RGB-D folder."""

    def __init__(
        self,
        path: str | Path,
        load_color: bool = False,
        max_pose_speed_mps: float = DEFAULT_MAX_POSE_SPEED_MPS,
        max_pose_rate_dps: float = DEFAULT_MAX_POSE_RATE_DPS,
    ):
        root = Path(path)
        self.path = str(root)
        self.root = root
        self.load_color = load_color
        if not present(root / "depth.txt"):
            raise SourceError(f"{root}: not a TUM RGB-D folder (no depth.txt)")
        self.stamps, self.files = read_timestamped_files(root / "depth.txt")
        if len(self.files) == 0:
            raise SourceError(f"{root / 'depth.txt'}: lists no depth frames")
        warn_repeated_listings(
            root / "depth.txt",
            self.files,
            f"each listing is read as a new frame (skipped as a repeated image within {HISTORY} fresh frames of the "
            "last, fused again as new evidence after that)",
        )
        self.stamps, self.files = sort_by_time(self.stamps, self.files)
        self._refuse_missing_images(root / "depth.txt")

        cam = root / "camera.json"
        if present(cam):
            self.intrinsics, scale = read_camera_json(cam)
            if scale is None:  # 1000 (RealSense) or 5000 (TUM): a guess would scale every depth 5x wrong
                raise SourceError(
                    f"{cam}: no 'depth_scale' (depth image units per metre, e.g. 1000 for a "
                    "RealSense, 5000 for the TUM benchmark)"
                )
            self.depth_scale = scale
        else:  # the TUM benchmark's own camera: announced, it decides every depth and angle
            log.warning(
                "%s: no camera.json, using the TUM fr1 intrinsics (640x480, fx 517.3) and depth scale 5000", root
            )
            self.intrinsics, self.depth_scale = TUM_FR1, TUM_DEPTH_SCALE

        # every timed side file that is there is read, and checked against depth.txt, by one rule whatever
        # the command (process needs no colour; inspect refused a garbage rgb.txt that process ignored)
        self.rgb_stamps = self.rgb_files = None
        rgb_files = None
        self._unusable_color = UnusableColour(str(root), log)
        self.has_rgb = present(root / "rgb.txt")
        if self.has_rgb:
            self.rgb_stamps, rgb_files = sort_by_time(*read_timestamped_files(root / "rgb.txt"))
            self.rgb_files = rgb_files if load_color else None  # the paths only when read
            if load_color and _first_all_missing(root, rgb_files):  # rgb/ not copied: one line, not one a frame
                n = min(len(rgb_files), MISSING_FIRST_FRAMES)
                log.warning(
                    "%s: %s missing (e.g. %s not found in %s): images not copied? Colour is not read: every frame "
                    "is fused without it",
                    root / "rgb.txt",
                    "the one colour image it lists is" if n == 1 else f"the first {n} colour images it lists are all",
                    rgb_files[0],
                    root,
                )
                self.rgb_files = None
        has_poses = present(root / "groundtruth.txt")
        warn_unread_side_files(
            root,
            "a TUM folder",
            {"poses": "groundtruth.txt", "accelerometer": "accelerometer.txt", "camera": "camera.json"},
            {} if has_poses else {"poses": "its frames have no poses"},
        )
        self.pose_stamps = self.poses = None
        if has_poses:
            stamps, poses, glitch = read_tum_trajectory(root / "groundtruth.txt", max_pose_speed_mps, max_pose_rate_dps)
            # a glitch's samples are dropped: a frame then takes another pose within 20 ms, or is skipped
            self.pose_stamps, self.poses = sort_by_time(stamps[~glitch], poses[~glitch])
        self.acc_stamps = self.acc = None
        if present(root / "accelerometer.txt"):
            self.acc_stamps, self.acc = sort_by_time(*read_accelerometer(root / "accelerometer.txt"))
        if self.pose_stamps is not None:
            has = self._frames_near("groundtruth.txt", self.pose_stamps, SIDE_FILES["groundtruth.txt"], "not read")
            self.stamps, self.files = self.stamps[has], self.files[has]
        if self.acc_stamps is not None:
            self._frames_near(
                "accelerometer.txt",
                self.acc_stamps,
                SIDE_FILES["accelerometer.txt"],
                "their gravity is found from the ground plane",
            )
        if self.rgb_stamps is not None:
            self._frames_near(
                "rgb.txt", self.rgb_stamps, SIDE_FILES["rgb.txt"], "shown without colour" if load_color else None
            )
        if self.poses is not None and self.acc is not None:
            self._warn_poses_tilted_from_gravity()
        if rgb_files is not None:
            self._refuse_colour_of_another_size(rgb_files)

    def _warn_poses_tilted_from_gravity(self) -> None:
        """``warn_poses_tilted_from_gravity`` of groundtruth.txt against accelerometer.txt: each frame's pose and
        the mean of the accelerometer's samples within ``ASSOCIATION_WINDOW_S``, as ``read`` takes them (from
        the lists alone, no image read)."""
        assert self.pose_stamps is not None and self.poses is not None
        assert self.acc_stamps is not None and self.acc is not None
        acc_stamps, acc, poses, w = self.acc_stamps, self.acc, self.poses, ASSOCIATION_WINDOW_S
        pose_of = nearest_indices(self.pose_stamps, self.stamps)  # each frame's pose (read's); vectorised
        lo = np.searchsorted(acc_stamps, self.stamps - w, "left")
        hi = np.searchsorted(acc_stamps, self.stamps + w, "right")

        both = np.flatnonzero((pose_of >= 0) & (hi > lo))
        # spread over the whole recording, not its first frames (h24: a tilt from frame 150 of 902 was silent)
        spread = both[np.unique(np.linspace(0, len(both) - 1, min(len(both), POSE_ACCEL_CHECK_FRAMES)).astype(int))]

        def pairs():
            for k in spread:
                near = acc[lo[k] : hi[k]][np.abs(acc_stamps[lo[k] : hi[k]] - self.stamps[k]) <= w]
                yield poses[pose_of[k]][:3, :3], (near.mean(axis=0) if len(near) else None)

        warn_poses_tilted_from_gravity(
            str(self.root / "groundtruth.txt"), str(self.root / "accelerometer.txt"), pairs()
        )

    def _refuse_colour_of_another_size(self, rgb_files: np.ndarray) -> None:
        """SourceError, at open and whatever the command, when the colour images of the first and the last depth
        frame (those that have one whose header can be read) are both of another size than the depth
        (``_colour_size_problem``): the colour stream is, not one file. The line is the one ``_read_color``
        says of the first's frame.

        Each frame's colour is checked only where colour is read: 320x240 colour images passed ``process``
        (exit 0, nothing said) while ``process --report``, ``inspect`` and ``onboard`` refused them (h19). Read
        from the two headers alone. One odd image among colour of the depth's size stays its frame's
        (``_read_color``); a missing or undecodable one is ``UnusableColour``'s.
        """
        assert self.rgb_stamps is not None
        ends = []
        n = len(self.stamps)
        for inward in (range(min(n, COLOUR_SIZE_LOOK)), range(n - 1, max(-1, n - 1 - COLOUR_SIZE_LOOK), -1)):
            found = None  # the first frame from this end with a colour image whose header reads (h24: a first
            for k in inward:  # line missing, or its image, skipped the whole check)
                j = nearest_index(self.rgb_stamps, float(self.stamps[k]))
                if j is None or file_problem(self.root / rgb_files[j]) is not None:
                    continue
                try:
                    size, _ = _header_size_and_mode(self.root / rgb_files[j], "colour image")
                except FrameError:
                    continue
                if size is not None:
                    found = (k, j, size)
                    break
            if found is None:
                return
            k, j, size = found
            problem = _colour_size_problem(size, self.intrinsics)
            if problem is None:
                return
            ends.append(f"{self.root / rgb_files[j]}: frame {k}: {problem}")
        raise SourceError(ends[0])

    def _refuse_missing_images(self, listing: Path) -> None:
        """SourceError when the first ``MISSING_FIRST_FRAMES`` listed depth images are all not there."""
        first = self.files[:MISSING_FIRST_FRAMES]
        if _first_all_missing(self.root, first):
            n = len(first)
            if n == 1:
                what = "the one depth image it lists is"
            else:
                what = f"the {'first ' if n < len(self.files) else ''}{n} depth images it lists are all"
            raise SourceError(
                f"{listing}: {what} missing "
                f"(e.g. {first[0]} not found in {self.root}): images not copied, or depth.txt of another folder?"
            )

    def _frames_near(self, name: str, stamps: np.ndarray, what: tuple[str, str], then: str | None) -> np.ndarray:
        """Which depth frames have a sample of the side file ``name`` within ``ASSOCIATION_WINDOW_S``.

        One rule for every timed side file (``SIDE_FILES``), found from the two lists at once (no image
        read): no sample at all, or none near any frame, is a SourceError naming both time spans (a
        file of another clock or recording); some frames without one are one warning counting them,
        ``then`` saying what becomes of them (no warning when None: nothing reads them). An
        accelerometer.txt 5 s off was ignored without a word while groundtruth.txt was refused; a
        depth.txt of 3,000,000 lines none of which had a pose took hours to skip frame by frame.
        """
        side = self.root / name
        one, plural = what
        if len(stamps) == 0:
            raise SourceError(f"{side}: holds no {plural}")
        has = nearest_indices(stamps, self.stamps) >= 0
        if has.all():
            return has
        window = f"{ASSOCIATION_WINDOW_S * 1000:.0f} ms"
        spans = f"depth.txt {self.stamps[0]:.6f}-{self.stamps[-1]:.6f} s, {name} {stamps[0]:.6f}-{stamps[-1]:.6f} s"
        if not has.any():
            raise SourceError(
                f"{self.root / 'depth.txt'}: none of its {len(has)} depth frames has {one} within {window} "
                f"({spans}): timestamps of another clock, or {name} of another recording?"
            )
        if then is not None:
            k = int(np.argmin(has))
            log.warning(
                "%s: %d of %d depth frames have no %s within %s (first: %s at %.6f s; %s); %s",
                self.root / "depth.txt",
                int((~has).sum()),
                len(has),
                one.split(" ", 1)[1],
                window,
                self.files[k],
                self.stamps[k],
                spans,
                then,
            )
        return has

    def __len__(self) -> int:
        return len(self.files)

    def timestamp(self, index: int) -> float:
        return float(self.stamps[index])

    def describe(self) -> dict:
        i = self.intrinsics
        return {
            "path": self.path,
            "layout": "tum",
            "frames": len(self),
            "intrinsics": {"width": i.width, "height": i.height, "fx": i.fx, "fy": i.fy, "cx": i.cx, "cy": i.cy},
            "depth_scale": self.depth_scale,
            "rgb": self.has_rgb,
            "poses": self.poses is not None,
            "accelerometer": self.acc is not None,
            "duration_s": float(self.stamps[-1] - self.stamps[0]),
        }

    def read(self, index: int) -> Frame:
        t = float(self.stamps[index])
        path = self.root / self.files[index]
        frame = Frame(
            index=index, timestamp=t, source=str(path), intrinsics=self.intrinsics, depth_m=self._read_depth(path)
        )
        if self.poses is not None:
            j = nearest_index(self.pose_stamps, t)
            if j is None:
                raise FrameError(f"{path}: no groundtruth pose within {ASSOCIATION_WINDOW_S * 1000:.0f} ms")
            frame.T_world_cam = self.poses[j]
        if self.acc is not None:
            near = np.abs(self.acc_stamps - t) <= ASSOCIATION_WINDOW_S
            if np.any(near):
                frame.accel_cam = self.acc[near].mean(axis=0)
        if self.load_color and self.rgb_files is not None:
            j = nearest_index(self.rgb_stamps, t)
            if j is not None:
                frame.color = self._read_color(index, self.root / self.rgb_files[j])
        return frame

    def _read_color(self, index: int, path: Path) -> np.ndarray | None:
        """(H, W, 3) uint8 RGB of the colour image ``path`` listed for frame ``index``; None, announced
        (``UnusableColour``), when it is missing or cannot be read or decoded: the frame is fused without it.

        Its header's size is read first (``_header_size``, as the depth image's): one of another size
        than the depth is a FrameError (the frame is refused, as ``pipeline``'s colour check refuses it)
        before it is decoded. A PNG of 1.1 MB whose header said 20000x20000 took 10 s and 1.2 GB a frame
        to decode before that check refused it.
        """
        i = self.intrinsics
        try:
            why = file_problem(path)
            if why is not None:
                raise FrameError(f"{path}: colour image {why}")
            size, mode = _header_size_and_mode(path, "colour image")
            if size is None:
                raise FrameError(f"{path}: colour image cannot be decoded")
            if mode in DEPTH_LIKE_MODES:  # decoded as colour it would be a grey picture of the depth
                raise FrameError(
                    f"{path}: colour image is a {DEPTH_LIKE_MODES[mode]} one-channel image, no colour (rgb.txt "
                    "lists depth images?)"
                )
        except FrameError as exc:
            self._unusable_color.unusable(index, str(exc))
            return None
        problem = _colour_size_problem(size, i)
        if problem is not None:
            raise FrameError(f"{path}: frame {index}: {problem}")
        try:
            bgr = read_image(path, cv2.IMREAD_COLOR, "colour image")
            if bgr is None:
                raise FrameError(f"{path}: colour image cannot be decoded")
        except FrameError as exc:
            self._unusable_color.unusable(index, str(exc))
            return None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _read_depth(self, path: Path) -> np.ndarray:
        """(H, W) float32 metres from a 16-bit PNG (or float TIFF); 0 = no return."""
        why = file_problem(path)
        if why is not None:
            raise FrameError(f"{path}: depth image {why}")
        self._check_size(path)
        raw = read_image(path, cv2.IMREAD_UNCHANGED, "depth image")
        if raw is None:
            raise FrameError(f"{path}: cannot decode the depth image")
        if raw.ndim != 2:
            raise FrameError(f"{path}: depth image must have one channel, got shape {raw.shape}")
        i = self.intrinsics
        if raw.shape != (i.height, i.width):
            raise FrameError(
                f"{path}: depth image is {raw.shape[1]}x{raw.shape[0]}, camera model says {i.width}x{i.height}"
            )
        if raw.dtype.kind == "f":
            bad = ~np.isfinite(raw) | (raw < 0)
            if np.any(bad):
                raise FrameError(
                    f"{path}: {int(bad.sum())} depth values are NaN, inf or negative (use 0 for no return)"
                )
            self._refuse_float_metres(path, raw)
        elif raw.dtype != np.uint16:
            raise FrameError(f"{path}: unsupported depth pixel type {raw.dtype}")
        return raw.astype(np.float32) / np.float32(self.depth_scale)

    def _refuse_float_metres(self, path: Path, raw: np.ndarray) -> None:
        """FrameError for a float depth image in metres read with a scale for integer units.

        A float TIFF (decoded by content, whatever its name) is read as value / depth_scale, like
        the PNG. Values like metres (median 0.1-100) that this makes closer than any depth camera
        measures (< ``FLOAT_METRES_MIN_M``) said only "no valid depth in range" further on.
        """
        positive = raw[raw > 0]
        if positive.size == 0:
            return
        median = float(np.median(positive))
        if 0.1 <= median <= 100 and median / self.depth_scale < FLOAT_METRES_MIN_M:
            named = " named .png" if path.suffix.lower() == ".png" else ""
            raise FrameError(
                f"{path}: a {8 * raw.dtype.itemsize}-bit float TIFF{named} (not a 16-bit PNG) whose values look "
                f"like metres (median {median:.3g}), read as value / depth_scale {self.depth_scale:g} = "
                f"{median / self.depth_scale:.3g} m; give depth_scale 1 in camera.json for depth in metres"
            )

    def _check_size(self, path: Path) -> None:
        """Refuse a depth image whose header size differs from the camera model, before decoding it
        (``_header_size``); a file whose size cannot be read is refused too, so no header escapes the check."""
        i = self.intrinsics
        size = _header_size(path, "depth image")
        if size is None:
            raise FrameError(f"{path}: not a depth image whose size can be read (16-bit PNG or float TIFF)")
        if size != (i.width, i.height):
            raise FrameError(f"{path}: depth image {_size_text(size)}, camera model says {i.width}x{i.height}")


#: Pillow's modes of a one-channel image of more than 8 bits: a depth image, never a colour one
DEPTH_LIKE_MODES = {"I;16": "16-bit", "I;16B": "16-bit", "I;16L": "16-bit", "I": "32-bit integer", "F": "32-bit float"}


def _header_size(path: Path, what: str) -> tuple[int, int] | str | None:
    """(width, height) that the header of the image file ``path`` says, read without decoding the image.

    The one header check of every image a TUM folder lists (depth and colour). OpenCV picks the
    decoder from the file's content, not its name, and allocates what the header says (up to 2^30
    pixels: a 40000x40000 PGM, a 16000x16000 deflate TIFF of 1 MB) before it finds the data missing.
    Pillow's ``Image.open`` reads only the header of every format OpenCV decodes (PNG, PGM/PNM, TIFF,
    JPEG, BMP...); a 64-bit float TIFF, which Pillow cannot open, is read by ``_tiff_size``. A header
    claiming more pixels than Pillow's decompression-bomb bound is that bound as text ("header claims
    more than N pixels"); None when no size can be read (no image); FrameError naming ``what`` when the
    file cannot be read.
    """
    return _header_size_and_mode(path, what)[0]


def _header_size_and_mode(path: Path, what: str) -> tuple[tuple[int, int] | str | None, str | None]:
    """``_header_size`` and Pillow's mode of the image ("RGB", "L", "I;16": ``DEPTH_LIKE_MODES``; None when
    Pillow cannot open it), from one read of the header."""
    import warnings

    from PIL import Image, UnidentifiedImageError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as im:
                w, h = im.size
                mode = im.mode
    except Image.DecompressionBombError:
        return f"header claims more than {2 * Image.MAX_IMAGE_PIXELS:,} pixels", None
    except ValueError as exc:
        if "MAX_TEXT" in str(exc):  # a zTXt / iTXt / iCCP chunk that inflates past Pillow's bound: a bomb
            return "header holds a compressed text chunk larger than Pillow's bound (a decompression bomb?)", None
        return _tiff_size(path), None
    except (UnidentifiedImageError, SyntaxError):
        return _tiff_size(path), None  # Pillow has no mode for a 64-bit float TIFF, which OpenCV reads
    except OSError as exc:
        raise FrameError(f"{path}: cannot read the {what} ({exc.strerror or exc})") from None
    return (w, h), mode


#: how many frames from each end the colour-size check at open looks through for one whose colour header reads
COLOUR_SIZE_LOOK = 20


def _colour_size_problem(size: tuple[int, int] | str, i: CameraIntrinsics) -> str | None:
    """Why a colour image of header ``size`` (``_header_size``) cannot be the colour of depth frames of ``i``'s
    size, or None: the colour is the depth's size, registered to it (either orientation passes here: a JPEG's
    EXIF may turn it; the pipeline checks the decoded image)."""
    if size in ((i.width, i.height), (i.height, i.width)):
        return None
    return (
        f"its colour image {_size_text(size, 3)}, the depth {i.width}x{i.height}: the colour must be "
        f"{i.width}x{i.height}x3, registered to the depth (aligned to its pixels), to track the site in it"
    )


def _size_text(size: tuple[int, int] | str, channels: int | None = None) -> str:
    """``is 640x480`` (``is 640x480x3`` with the ``channels`` it is decoded to) of a ``_header_size``, or what
    it says of a header past the bomb bound."""
    if not isinstance(size, tuple):
        return size
    return f"is {size[0]}x{size[1]}" + (f"x{channels}" if channels else "")


def _first_all_missing(root: Path, files: np.ndarray) -> bool:
    """Whether the first ``MISSING_FIRST_FRAMES`` images a list names (all, if fewer) are all not in ``root``."""
    return len(files) > 0 and all(file_problem(root / f) == "not found" for f in files[:MISSING_FIRST_FRAMES])


def _tiff_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the first IFD of a TIFF file (tags 256 and 257), or None if it is no TIFF."""
    import struct

    try:
        with open(path, "rb") as f:
            head = f.read(8)
            if head[:4] not in (b"II*\x00", b"MM\x00*"):
                return None
            e = "<" if head[:2] == b"II" else ">"
            f.seek(struct.unpack(e + "I", head[4:8])[0])
            (n,) = struct.unpack(e + "H", f.read(2))
            entries = f.read(12 * min(n, 4096))
    except (OSError, struct.error):
        return None
    size = {}
    for k in range(len(entries) // 12):
        tag, kind, _count = struct.unpack(e + "HHI", entries[12 * k : 12 * k + 8])
        if tag in (256, 257) and kind in (3, 4):  # SHORT or LONG, held in the entry itself
            size[tag] = struct.unpack(
                e + ("H" if kind == 3 else "I"), entries[12 * k + 8 : 12 * k + (10 if kind == 3 else 12)]
            )[0]
    return (size[256], size[257]) if len(size) == 2 else None
