"""mems-ilc template and mems-ilc calibrate: a real camera's template and image scale from recorded frames.

A frame is read from a PNG (8- or 16-bit, grey or colour) or from an image topic of a rosbag2 bag
(MCAP or sqlite3, read with rosbags), and turned into the matcher's gray exactly as camera_node
turns a live frame (core/vision.gray_frame).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .core.vision import CutTemplate, VisionError, calibrate_um_per_px, cut_template, gray_frame, locate_px


def read_png(path: str) -> np.ndarray:
    import cv2
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise VisionError(f"{path}: not a readable image file")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[..., :3]
    encoding = {(2, np.uint8): "mono8", (2, np.uint16): "mono16", (3, np.uint8): "bgr8"}.get((img.ndim, img.dtype.type))
    if encoding is None:
        raise VisionError(f"{path}: a {img.dtype} image of shape {img.shape} is not mono8, mono16 or 8-bit colour")
    img = np.ascontiguousarray(img, dtype=img.dtype.newbyteorder("<"))
    h, w = img.shape[:2]
    return gray_frame(img.tobytes(), h, w, img.strides[0], encoding)


def read_bag_frame(path: str, topic: str | None = None, index: int = 0) -> tuple:
    """(gray, 'topic[index]') of the index-th frame on an image topic of the bag at path."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from .wire import IMAGE_TYPE  # here: the wire module loads rclpy, which `mems-ilc run --backend core` never needs
    with AnyReader([Path(path)], default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
        images = [c for c in reader.connections if c.msgtype == IMAGE_TYPE]
        names = sorted({c.topic for c in images})
        if topic is not None:
            images = [c for c in images if c.topic.lstrip("/") == topic.lstrip("/")]
        if not images or (topic is None and len(names) > 1):
            raise VisionError(f"{path}: {'no' if not names else 'which'} image topic "
                              f"({', '.join(names) or 'none'} in the bag); name one with --topic")
        k = -1  # an image topic may be in the bag with no message (the recorder makes it before the trials)
        for k, (conn, _t, raw) in enumerate(reader.messages(connections=images)):
            if k == index:
                m = reader.deserialize(raw, conn.msgtype)
                gray = gray_frame(np.asarray(m.data, np.uint8).tobytes(), m.height, m.width, m.step, m.encoding,
                                  bool(m.is_bigendian))
                return gray, f"{conn.topic}[{index}]"
    raise VisionError(f"{path}: the image topic holds {k + 1} frames, no frame {index}")


def read_frame(source: str, topic: str | None = None, index: int = 0) -> tuple:
    """(gray, what it is) of a PNG file or a bag's frame."""
    if Path(source).is_file() and not source.endswith((".mcap", ".db3")):
        return read_png(source), source
    if not Path(source).exists():
        raise VisionError(f"{source}: no such PNG file or bag")
    gray, which = read_bag_frame(source, topic, index)
    return gray, f"{source}:{which}"


def parse_roi(text: str) -> tuple:
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise VisionError(f"--roi {text!r} is not x,y,w,h in whole pixels") from None
    return x, y, w, h


def rest_origin(cut: CutTemplate, frames) -> tuple:
    """Where the template sits, on average, in frames of the tip at the same place (vibration averaged out):
    its position in each frame, minus where it is found in the frame it was cut from, plus its ROI origin."""
    first = np.array(locate_px(frames[0], cut.template)[0])
    found = np.array([locate_px(f, cut.template)[0] for f in frames])
    return tuple(float(v) for v in np.asarray(cut.origin_px) + found.mean(axis=0) - first)


def cmd_template(ns) -> int:
    if ns.frames < 1:
        raise VisionError(f"--frames must be >= 1, got {ns.frames}")
    gray, what = read_frame(ns.source, ns.topic, ns.index)
    cut = cut_template(gray, parse_roi(ns.roi), ns.x_um, what)
    if ns.frames > 1:
        if Path(ns.source).is_file() and not ns.source.endswith((".mcap", ".db3")):
            raise VisionError("--frames > 1 needs a bag (a PNG holds one frame)")
        more = [read_bag_frame(ns.source, ns.topic, ns.index + k)[0] for k in range(ns.frames)]
        cut = CutTemplate(cut.template, rest_origin(cut, more), cut.x_um, f"{what} +{ns.frames - 1} frames")
    cut.save(ns.out)
    h, w = cut.template.shape
    print(f"wrote {ns.out}: a {w}x{h} px template from {what}, top-left at column {cut.origin_px[0]:.3f}, "
          f"row {cut.origin_px[1]:.3f} over {ns.frames} frame(s), tip at x = {cut.x_um:g} um "
          f"(set camera_node's template_file to it)")
    return 0


def cmd_calibrate(ns) -> int:
    a, _ = read_frame(ns.first, ns.topic, ns.index_first)
    b, _ = read_frame(ns.second, ns.topic, ns.index_second)
    res = calibrate_um_per_px(a, b, CutTemplate.load(ns.template).template, ns.distance_um)
    print(f"um_per_px: {res['um_per_px']:.6g}  (the target moved {res['shift_px']:.3f} px along x and "
          f"{res['lateral_px']:.3f} px across for {ns.distance_um:g} um; scores {res['scores'][0]:.3f}, "
          f"{res['scores'][1]:.3f})")
    if ns.out:
        Path(ns.out).write_text("/**/camera_node:\n  ros__parameters:\n"
                                f"    um_per_px: {res['um_per_px']!r}\n")
        print(f"wrote {ns.out}")
    return 0


def add_commands(sub):
    """The template and calibrate subcommands of mems-ilc."""
    t = sub.add_parser("template", help="cut the matcher's template from a recorded frame (bag or PNG)")
    t.add_argument("source", help="a PNG file, or a rosbag2 bag (directory or .mcap)")
    t.add_argument("--roi", required=True, help="x,y,w,h of the template in the frame (px)")
    t.add_argument("--out", required=True, help="template file to write (camera_node's template_file)")
    t.add_argument("--topic", default=None, help="bag: the image topic (needed if it holds several)")
    t.add_argument("--index", type=int, default=0, help="bag: which frame on the topic (0: the first)")
    t.add_argument("--x-um", type=float, default=0.0, help="where the tip is in that frame, um from rest")
    t.add_argument("--frames", type=int, default=1, help="bag: the tip's place averaged over this many frames "
                   "from --index (all with the tip at the same place), so that vibration does not bias it")
    t.set_defaults(func=cmd_template)
    c = sub.add_parser("calibrate", help="um_per_px from two frames of the target a known distance apart")
    c.add_argument("first", help="PNG or bag: the target at the first position")
    c.add_argument("second", help="PNG or bag: the target moved by --distance-um along x")
    c.add_argument("--distance-um", type=float, required=True, help="the known move between the frames (um)")
    c.add_argument("--template", required=True, help="a template file of the target (mems-ilc template)")
    c.add_argument("--topic", default=None, help="bag: the image topic")
    c.add_argument("--index-first", type=int, default=0, help="bag: the first position's frame")
    c.add_argument("--index-second", type=int, default=0, help="bag: the second position's frame")
    c.add_argument("--out", default=None, help="also write a parameter file with um_per_px")
    c.set_defaults(func=cmd_calibrate)
