"""camera_node: synthetic frames of the device tips and 10 Hz pattern matching.

render: true  - on each trigger (sim/exposure from stage_node) render the frame from the tips'
                exposure positions, publish it on camera/image_raw (sensor-data QoS) when something
                subscribes to it, match it.
render: false - match every frame arriving on image_topic (a real camera driver), paired with
                the trigger whose stamp it carries.
Either way camera/measurement carries the positions stamped with the trigger instant; a rejected
match is published with position NaN, never as a position.
"""
from __future__ import annotations

from collections import OrderedDict

import numpy as np
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray, Header

from . import wire
from .core.experiment import camera_from_params
from .node_common import ExperimentNode, run_node


def image_msg(frame: np.ndarray, t_ns: int, frame_id: str = "camera") -> Image:
    msg = Image()
    wire.set_stamp(msg.header.stamp, t_ns)
    msg.header.frame_id = frame_id
    msg.height, msg.width = frame.shape
    msg.encoding = "mono8"
    msg.is_bigendian = 0
    msg.step = frame.shape[1]
    msg.data = frame.tobytes()
    return msg


def image_array(msg: Image) -> np.ndarray:
    if msg.encoding not in ("mono8", "8UC1"):
        raise wire.WireError(f"image encoding {msg.encoding!r} is not mono8")
    data = np.frombuffer(msg.data, dtype=np.uint8)
    if msg.step < msg.width or data.size < msg.step * msg.height:
        raise wire.WireError("image data shorter than height x step")
    return data[:msg.step * msg.height].reshape(msg.height, msg.step)[:, :msg.width]


class CameraNode(ExperimentNode):
    schema_name = "camera_node"

    def __init__(self, **kwargs):
        super().__init__("camera_node", **kwargs)
        self.camera = camera_from_params(self.p)
        self.pub_meas = self.create_publisher(JointState, "camera/measurement", wire.STREAM_QOS)
        self.pub_image = self.create_publisher(Image, "camera/image_raw", wire.SENSOR_QOS)
        self._triggers = OrderedDict()  # stamp_ns -> meta, for frames from a real camera
        self.create_subscription(Float64MultiArray, "sim/exposure", self._on_exposure, wire.STREAM_QOS)
        if not self.p["render"]:  # match a real camera's frames, paired with the triggers (read at start-up)
            self.create_subscription(Header, "stage/camera_trigger", self._on_trigger, wire.STREAM_QOS)
            self.create_subscription(Image, self.p["image_topic"], self._on_image, wire.SENSOR_QOS)
        self.frames = 0
        self.rejected = 0

    def params_changed(self):
        self.camera = camera_from_params(self.p)

    def _publish(self, meta: dict, t_ns: int, match):
        self.frames += 1
        if not match.accepted.all():
            self.rejected += int((~match.accepted).sum())
            self.get_logger().warn(f"frame {meta}: rejected: {'; '.join(r for r in match.reasons if r)}")
        self.pub_meas.publish(wire.measurement_msg(meta, t_ns, np.where(match.accepted, match.x_um, np.nan),
                                                   match.score))

    def _on_exposure(self, msg: Float64MultiArray):
        if not self.p["render"]:
            return
        try:
            meta, x_um = wire.parse_series(msg, wire.UM)
            trial, frame = wire.meta_int(meta, "trial"), wire.meta_int(meta, "frame")
            t_ns = wire.meta_int(meta, "t0_ns") + int(round(frame * 1e9 / self.p["camera_rate_hz"]))
        except wire.WireError as exc:
            self.get_logger().error(f"bad exposure message: {exc}")
            return
        attempt = int(meta.get("attempt", 1))
        img, match = self.camera.measure(x_um, trial, frame, attempt)
        if img is None:
            self.get_logger().warn(f"trial {trial} frame {frame}: frame lost (drop_rate {self.p['drop_rate']})")
            return
        if self.p["publish_images"] and self.pub_image.get_subscription_count() > 0:  # 1.3 MB a frame: only if read
            self.pub_image.publish(image_msg(img, t_ns))
        self._publish({"run": meta["run"], "trial": trial, "attempt": attempt, "frame": frame}, t_ns, match)

    def _on_trigger(self, msg: Header):
        self._triggers[wire.stamp_ns(msg.stamp)] = msg.frame_id
        while len(self._triggers) > 1000:
            self._triggers.popitem(last=False)

    def _on_image(self, msg: Image):
        t_ns = wire.stamp_ns(msg.header.stamp)
        frame_id = self._triggers.get(t_ns)
        if frame_id is None:
            self.get_logger().warn(f"frame stamped {t_ns} ns matches no camera trigger: dropped")
            return
        try:
            img = image_array(msg)
        except wire.WireError as exc:
            self.get_logger().error(f"bad image: {exc}")
            return
        self._publish(wire.decode_meta(frame_id), t_ns, self.camera.matcher.match(img))


def main(args=None):
    return run_node(CameraNode, args)


if __name__ == "__main__":
    main()
