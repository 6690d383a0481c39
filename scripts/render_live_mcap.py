#!/usr/bin/env python3
"""Draw what a Foxglove viewer shows of a live-view recording, from the MCAP alone.

    .venv/bin/python scripts/render_live_mcap.py RUN.mcap OUT.png [--time T]

Left: the /grid/belief channel (top-down, world frame) at the last message at or
before T (default: the last one), with /regions' candidate disks and labels, the
/site disk and the /pose track so far. Right: /camera/color at the last image at
or before T with /camera/annotations (tracked features, IBVS centroid and target).
Needs mcap-protobuf-support (pip) to decode the Foxglove protobuf messages. This
is a matplotlib rendering of the recorded channels, not a Foxglove screenshot.
"""

import argparse
import json
import sys

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402


def _messages(path):
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    class JsonDecoders:
        def decoder_for(self, message_encoding, schema):
            return json.loads if message_encoding == "json" else None

    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[JsonDecoders(), DecoderFactory()])
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            yield channel.topic, message.log_time / 1e9, decoded


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap")
    ap.add_argument("out")
    ap.add_argument("--time", type=float, default=None, help="data time, seconds (default: the end)")
    args = ap.parse_args()
    last: dict[str, tuple[float, object]] = {}
    track = []
    for topic, t, msg in _messages(args.mcap):
        if args.time is not None and t > args.time:
            continue
        last[topic] = (t, msg)
        if topic == "/pose":
            p = msg.pose.position
            track.append((p.x, p.y))
    if "/grid/belief" not in last:
        print(f"{args.mcap}: no /grid/belief message")
        return 2
    fig, axes = plt.subplots(1, 2, figsize=(13, 5.6), dpi=100)
    ax = axes[0]
    t_grid, g = last["/grid/belief"]
    nx = g.column_count
    data = np.frombuffer(g.data, "<f4").reshape(-1, nx, g.cell_stride // 4)[..., 0]
    x0, y0 = g.pose.position.x, g.pose.position.y
    ext = (x0, x0 + nx * g.cell_size.x, y0, y0 + data.shape[0] * g.cell_size.y)
    im = ax.imshow(np.ma.masked_invalid(data), origin="lower", extent=ext, cmap="RdYlGn", vmin=0, vmax=1)
    fig.colorbar(im, ax=ax, label="/grid/belief: p(safe)")
    if "/regions" in last:
        for e in last["/regions"][1].entities:
            for c in e.cylinders:
                ax.add_patch(
                    Circle(
                        (c.pose.position.x, c.pose.position.y), c.size.x / 2, fill=False, ec="black", lw=1.0, ls="--"
                    )
                )
            for tx in e.texts:
                ax.text(tx.pose.position.x, tx.pose.position.y, tx.text, fontsize=7, ha="center", va="center")
    site = last.get("/site/info", (None, {"site": None}))[1]["site"]
    if site is not None:
        cx, cy = site["center_world"][:2]
        ax.add_patch(Circle((cx, cy), site["radius_m"], fill=False, ec="blue", lw=2.0))
        ax.plot(cx, cy, "*", color="blue", ms=12, label=f"committed site #{site['region_id']}")
    if track:
        tr = np.array(track)
        ax.plot(tr[:, 0], tr[:, 1], "-", color="magenta", lw=1.2, label="/pose track")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title(f"/grid/belief + /regions + /site, t = {t_grid:.1f} s", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    ax = axes[1]
    if "/camera/color" in last:
        t_img, img = last["/camera/color"]
        rgb = cv2.cvtColor(cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        ax.imshow(rgb)
        if "/camera/annotations" in last:
            a = last["/camera/annotations"][1]
            for pa in a.points:
                pts = np.array([(p.x, p.y) for p in pa.points])
                if not len(pts):
                    continue
                if pa.type == 1:  # POINTS
                    ax.plot(pts[:, 0], pts[:, 1], ".", color="lime", ms=3, label="tracked ORB features")
                else:
                    for k in range(0, len(pts) - 1, 2):
                        ax.plot(pts[k : k + 2, 0], pts[k : k + 2, 1], "-", color="red", lw=2)
                    ax.plot([], [], "+", color="red", label="IBVS target s*")
            for c in a.circles:
                ax.add_patch(Circle((c.position.x, c.position.y), c.diameter / 2, fill=False, ec="yellow", lw=2))
                ax.plot([], [], "o", mfc="none", mec="yellow", label="IBVS centroid s")
        state = last.get("/supervisor", (None, {"state": "?"}))[1]["state"]
        ax.set_title(f"/camera/color + /camera/annotations, t = {t_img:.1f} s, supervisor {state}", fontsize=10)
        ax.legend(fontsize=7, loc="lower right")
    else:
        ax.text(0.5, 0.5, "no /camera/color message", ha="center", transform=ax.transAxes)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(args.out)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
