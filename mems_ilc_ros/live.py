"""The live view: a run served to Foxglove while it plays (`mems-ilc run --live`).

An rclpy node in the mems-ilc process subscribes to the run's topics and logs what it hears to
channels of a foxglove-sdk WebSocket server bound to 127.0.0.1 (Foxglove's "Open connection",
ws://127.0.0.1:PORT; config/foxglove/mems_ilc.json is a layout of these channels). Every channel is
JSON with a JSON Schema; the log time of a message is the sim time of its newest sample.

    /live/reference    r(k) of the current trial (um, f_i), when the trial starts
    /live/output       the stage's x of the current trial so far (um, ground truth at f_g)
    /live/estimate     x(k|K_f) of the trial just estimated (um, f_i)
    /live/error_10hz   measured x - r at the frames of the current trial so far (um, f_c)
    /live/error_100hz  x - r at f_g of the current trial so far (um)
    /live/metrics      one message per trial: its RMS figures (um) and beta
    /live/camera/image        the latest camera frame (foxglove.RawImage, mono8), at most MAX_IMAGE_HZ
    /live/camera/annotations  the matched tips on that frame (foxglove.ImageAnnotations; red: rejected)

Series are {run, trial, attempt, t_s: [...], stages: [{name, value_um: [...]}]} with t_s from the
trial's start, so a Plot panel draws value_um against t_s. With the run's key, a message without the
run's tag is counted (refused) and never shown.
"""
from __future__ import annotations

import base64
import json
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray

from . import wire

DEFAULT_PORT = 8765
HOST = "127.0.0.1"
MAX_IMAGE_HZ = 5.0  # frames sent per wall second at most (a full frame is about 1.7 MB of JSON)

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_TIME = {"type": "object", "properties": {"sec": _INT, "nsec": _INT}, "required": ["sec", "nsec"]}
_SERIES = {
    "type": "object", "title": "mems_ilc_ros.Series",
    "properties": {"run": _INT, "trial": _INT, "attempt": _INT, "rate_hz": _NUM,
                   "t_s": {"type": "array", "items": _NUM},
                   "stages": {"type": "array", "items": {
                       "type": "object", "required": ["name", "value_um"],
                       "properties": {"name": {"type": "string"},
                                      "value_um": {"type": "array", "items": {"type": ["number", "null"]}}}}}},
    "required": ["run", "trial", "attempt", "rate_hz", "t_s", "stages"]}
_OPT = {"type": ["number", "null"]}
_METRICS = {
    "type": "object", "title": "mems_ilc_ros.TrialMetrics",
    "properties": {"run": _INT, "trial": _INT, "attempts": _INT, "rms_10hz_um": _NUM, "rms_100hz_um": _NUM,
                   "max_abs_100hz_um": _NUM, "rms_estimator_um": _OPT, "beta": _OPT},
    "required": ["run", "trial", "attempts", "rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um",
                 "rms_estimator_um", "beta"]}
# Foxglove's own schemas (foxglove.RawImage, foxglove.ImageAnnotations) in their JSON form (bytes: base64)
_COLOR = {"type": "object", "properties": {"r": _NUM, "g": _NUM, "b": _NUM, "a": _NUM},
          "required": ["r", "g", "b", "a"]}
_POINT2 = {"type": "object", "properties": {"x": _NUM, "y": _NUM}, "required": ["x", "y"]}
RAW_IMAGE = {
    "type": "object", "title": "foxglove.RawImage",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"}, "width": _INT, "height": _INT,
                   "encoding": {"type": "string"}, "step": _INT,
                   "data": {"type": "string", "contentEncoding": "base64"}},
    "required": ["timestamp", "frame_id", "width", "height", "encoding", "step", "data"]}
IMAGE_ANNOTATIONS = {
    "type": "object", "title": "foxglove.ImageAnnotations",
    "properties": {
        "circles": {"type": "array", "items": {
            "type": "object", "properties": {"timestamp": _TIME, "position": _POINT2, "diameter": _NUM,
                                             "thickness": _NUM, "fill_color": _COLOR, "outline_color": _COLOR},
            "required": ["timestamp", "position", "diameter", "thickness", "fill_color", "outline_color"]}},
        "points": {"type": "array", "items": {"type": "object"}},
        "texts": {"type": "array", "items": {
            "type": "object", "properties": {"timestamp": _TIME, "position": _POINT2, "text": {"type": "string"},
                                             "font_size": _NUM, "text_color": _COLOR,
                                             "background_color": _COLOR},
            "required": ["timestamp", "position", "text", "font_size", "text_color", "background_color"]}}},
    "required": ["circles", "points", "texts"]}

# channel -> (schema name, JSON schema)
CHANNELS = {
    "/live/reference": ("mems_ilc_ros.Series", _SERIES),
    "/live/output": ("mems_ilc_ros.Series", _SERIES),
    "/live/estimate": ("mems_ilc_ros.Series", _SERIES),
    "/live/error_10hz": ("mems_ilc_ros.Series", _SERIES),
    "/live/error_100hz": ("mems_ilc_ros.Series", _SERIES),
    "/live/metrics": ("mems_ilc_ros.TrialMetrics", _METRICS),
    "/live/camera/image": ("foxglove.RawImage", RAW_IMAGE),
    "/live/camera/annotations": ("foxglove.ImageAnnotations", IMAGE_ANNOTATIONS),
}


def _time(ns: int) -> dict:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _finite(values) -> list:
    return [None if not np.isfinite(v) else float(v) for v in values]


class _Trial:
    """What the view has of the trial under way."""

    def __init__(self, key, t0_ns):
        self.key, self.t0_ns = key, t0_ns
        self.truth = {}   # truth sample index -> x (n,) um
        self.frames = {}  # frame index -> x (n,) um (NaN: rejected)


class LiveView(Node):
    def __init__(self, context, params: dict, port: int = DEFAULT_PORT, key: bytes | None = None,
                 host: str = HOST):
        if host not in ("127.0.0.1", "localhost", "::1"):
            raise ValueError(f"the live view binds the loopback interface only, not {host!r}")
        super().__init__("mems_ilc_live", context=context)
        import foxglove
        from .core.build import camera_from_params
        self.key = key
        ip = params["ilc_node"]
        self.n = ip["n_stages"]
        self.f_i, self.f_c, self.f_g = ip["control_rate_hz"], ip["camera_rate_hz"], ip["ground_truth_rate_hz"]
        self.n_per_truth = int(round(self.f_i / self.f_g))
        self.n_per_frame = int(round(self.f_i / self.f_c))
        cam = camera_from_params(params["camera_node"])
        self.rest_px, self.um_per_px = cam.rest_px, cam.params.um_per_px
        self.refused = 0
        self.handled = 0
        self.sent = {name: 0 for name in CHANNELS}
        self._fox = foxglove.Context()
        self.server = foxglove.start_server(name="mems_ilc_ros", host=host, port=port, context=self._fox)
        self.port = self.server.port
        self.channels = {
            name: foxglove.Channel(name, message_encoding="json", context=self._fox,
                                   schema=foxglove.Schema(name=sname, encoding="jsonschema",
                                                          data=json.dumps(schema).encode()))
            for name, (sname, schema) in CHANNELS.items()}
        self.reference = None   # (run, (n, K+1) um)
        self.trial = None
        self._image = None      # (t_ns, Image) of the latest camera frame
        self._match = None      # (t_ns, x um) of the latest measurement (the frame and its match meet)
        self._image_sent = 0.0
        for topic, handler in (("ilc/reference", self._on_reference), ("stage/ground_truth", self._on_truth),
                               ("camera/measurement", self._on_measurement),
                               ("estimator/estimate", self._on_estimate), ("ilc/metrics", self._on_metrics),
                               ("camera/image_raw", self._on_image)):
            wire.subscribe(self, topic, self._guarded(handler))
        self.closed = False

    # ---- out
    def _log(self, name, msg: dict, t_ns: int):
        self.channels[name].log(msg, log_time=int(t_ns))
        self.sent[name] += 1

    def drain(self, executor, quiet_s: float = 0.2, limit_s: float = 2.0):
        """Spin executor until nothing has come for the view for quiet_s (the run's last messages)."""
        end = time.monotonic() + limit_s
        last, quiet_since = self.handled, time.monotonic()
        while time.monotonic() < end and time.monotonic() - quiet_since < quiet_s:
            executor.spin_once(timeout_sec=0.02)
            if self.handled != last:
                last, quiet_since = self.handled, time.monotonic()

    def _series(self, name, key, rate_hz, t_s, values):
        self._log(name, {"run": key.run, "trial": key.trial, "attempt": key.attempt, "rate_hz": float(rate_hz),
                         "t_s": [float(t) for t in t_s],
                         "stages": [{"name": f"stage{i}", "value_um": _finite(values[i])} for i in range(self.n)]},
                  self.trial.t0_ns + int(round(t_s[-1] * 1e9)) if len(t_s) else self.trial.t0_ns)

    # ---- in
    def _guarded(self, handler):
        def on_message(msg):
            self.handled += 1
            try:
                handler(msg)
            except wire.AuthFailure:
                self.refused += 1
            except (wire.WireError, KeyError, ValueError, IndexError) as exc:
                self.get_logger().debug(f"live view: message dropped: {exc}")
        return on_message

    def _on_reference(self, msg: Float64MultiArray):
        meta, r = wire.parse_series(msg, wire.UM, key=self.key)
        self.reference = (wire.meta_int(meta, "run"), r)

    def _current(self, meta) -> _Trial | None:
        """The trial meta names, made the current one (its reference sent) when it is new."""
        key = wire.trial_key(meta)
        if self.trial is None or self.trial.key != key:
            if self.reference is None or self.reference[0] != key.run:
                return None
            self.trial = _Trial(key, wire.meta_int(meta, "t0_ns"))
            r = self.reference[1]
            self._series("/live/reference", key, self.f_i, np.arange(r.shape[1]) / self.f_i, r)
        return self.trial

    def _on_truth(self, msg):
        meta, x = wire.parse_series(msg, wire.UM, key=self.key)
        tr = self._current(meta)
        if tr is None:
            return
        start = wire.meta_int(meta, "start")
        for j in range(x.shape[1]):
            tr.truth[start + j] = x[:, j]
        idx = sorted(tr.truth)
        xs = np.array([tr.truth[j] for j in idx]).T
        t_s = np.array(idx) / self.f_g
        self._series("/live/output", tr.key, self.f_g, t_s, xs)
        r = self.reference[1][:, np.array(idx) * self.n_per_truth]
        self._series("/live/error_100hz", tr.key, self.f_g, t_s, xs - r)

    def _on_measurement(self, msg: JointState):
        meta, t_ns, x, score = wire.parse_measurement(msg, key=self.key)
        tr = self._current(dict(meta, t0_ns=t_ns - int(round(int(meta["frame"]) * 1e9 / self.f_c))))
        if tr is None:
            return
        frame = wire.meta_int(meta, "frame")
        tr.frames[frame] = x
        idx = sorted(tr.frames)
        xs = np.array([tr.frames[f] for f in idx]).T
        r = self.reference[1][:, np.array(idx) * self.n_per_frame]
        self._series("/live/error_10hz", tr.key, self.f_c, np.array(idx) / self.f_c, xs - r)
        self._match = (t_ns, x)
        self._show_frame()

    def _on_estimate(self, msg):
        meta, x = wire.parse_series(msg, wire.UM, key=self.key)
        tr = self._current(meta)
        if tr is not None:
            self._series("/live/estimate", tr.key, self.f_i, np.arange(x.shape[1]) / self.f_i, x)

    def _on_metrics(self, msg: DiagnosticStatus):
        s = wire.summary_from_metrics(msg, key=self.key)
        v = wire.status_values(msg, key=self.key)
        t_ns = self.trial.t0_ns if self.trial is not None else 0
        self._log("/live/metrics", {"run": int(v["run"]), "trial": s["trial"], "attempts": s["attempts"],
                                    **{k: s[k] for k in ("rms_10hz_um", "rms_100hz_um", "max_abs_100hz_um",
                                                         "rms_estimator_um", "beta")}}, t_ns)

    def _on_image(self, msg: Image):
        self._image = (wire.stamp_ns(msg.header.stamp), msg)
        self._show_frame()

    def _show_frame(self):
        """The latest frame with its matched tips (whichever of the two arrives second), at most
        MAX_IMAGE_HZ a wall second."""
        if self._image is None or self._match is None or self._image[0] != self._match[0]:
            return
        t_ns, x_um = self._match
        now = time.monotonic()
        if now - self._image_sent < 1.0 / MAX_IMAGE_HZ:
            return
        self._image_sent = now
        img = self._image[1]
        stamp = _time(t_ns)
        self._log("/live/camera/image", {"timestamp": stamp, "frame_id": img.header.frame_id or "camera",
                                         "width": img.width, "height": img.height, "encoding": img.encoding,
                                         "step": img.step, "data": base64.b64encode(bytes(img.data)).decode()},
                  t_ns)
        green, red, clear = ({"r": 0.1, "g": 0.9, "b": 0.2, "a": 1.0}, {"r": 1.0, "g": 0.2, "b": 0.1, "a": 1.0},
                             {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0})
        circles, texts = [], []
        for i, ((rx, ry), xi) in enumerate(zip(self.rest_px, x_um)):
            ok = bool(np.isfinite(xi))
            pos = {"x": float(rx + (xi if ok else 0.0) / self.um_per_px), "y": float(ry)}
            circles.append({"timestamp": stamp, "position": pos, "diameter": 14.0, "thickness": 2.0,
                            "fill_color": clear, "outline_color": green if ok else red})
            texts.append({"timestamp": stamp, "position": {"x": pos["x"] + 9.0, "y": pos["y"] - 9.0},
                          "text": f"stage{i}: " + (f"{xi:.2f} um" if ok else "rejected"), "font_size": 12.0,
                          "text_color": green if ok else red, "background_color": clear})
        self._log("/live/camera/annotations", {"circles": circles, "points": [], "texts": texts}, t_ns)

    def close(self):
        if not self.closed:
            self.closed = True
            self.server.stop()


def attach(context, executor, params: dict, port: int = DEFAULT_PORT, key: bytes | None = None) -> LiveView:
    """Serve the run on ws://127.0.0.1:port: the view's node joins executor, takes what is still on its
    way to it when the executor shuts down (the last trial's metrics come as the run ends), and the
    server stops when the context shuts down (or on view.close())."""
    view = LiveView(context, params, port=port, key=key)
    executor.add_node(view)
    shutdown = executor.shutdown

    def shutdown_after_the_view(*args, **kwargs):
        if context.ok():
            view.drain(executor)
        return shutdown(*args, **kwargs)
    executor.shutdown = shutdown_after_the_view
    context.on_shutdown(view.close)
    return view
