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

from collections import Counter, OrderedDict

import numpy as np

from . import diagnostics, wire
from .core.build import camera_from_params
from .node_common import ExperimentNode, run_node


class CameraNode(ExperimentNode):
    schema_name = "camera_node"

    def __init__(self, **kwargs):
        super().__init__("camera_node", **kwargs)
        self.camera = camera_from_params(self.p)
        self.pub_meas = wire.publisher(self, "camera/measurement")
        self.pub_image = wire.publisher(self, "camera/image_raw")
        self._triggers = OrderedDict()  # stamp_ns -> meta, for frames from a real camera
        self.refused = Counter()        # messages without the run's tag, by topic
        wire.subscribe(self, "sim/exposure", self._on_exposure)
        if not self.p["render"]:  # match a real camera's frames, paired with the triggers (read at start-up)
            wire.subscribe(self, "stage/camera_trigger", self._on_trigger)
            wire.subscribe(self, "camera/image_raw", self._on_image, topic=self.p["image_topic"])
        self.frames = 0
        self.rejected = 0
        self.plots = diagnostics.PlotStreams(self, "plot/measurement")
        diagnostics.of(self, lambda: {"frames": self.frames, "rejected": self.rejected})

    def params_changed(self):
        self.camera = camera_from_params(self.p)

    def _publish(self, meta: dict, t_ns: int, match):
        self.frames += 1
        if not match.accepted.all():
            self.rejected += int((~match.accepted).sum())
            self.get_logger().warn(f"frame {meta}: rejected: {'; '.join(r for r in match.reasons if r)}")
        self.pub_meas.publish(wire.measurement_msg(meta, t_ns, np.where(match.accepted, match.x_um, np.nan),
                                                   match.score, key=self.key))
        self.plots.publish("plot/measurement", [t_ns], np.where(match.accepted, match.x_um, np.nan)[:, None])

    def _on_exposure(self, msg):
        if not self.p["render"]:
            return
        try:
            meta, x_um = wire.parse_series(msg, wire.UM, key=self.key)
            trial, frame = wire.meta_int(meta, "trial"), wire.meta_int(meta, "frame")
            t_ns = wire.meta_int(meta, "t0_ns") + int(round(frame * 1e9 / self.p["camera_rate_hz"]))
        except wire.AuthFailure:
            self.refused["tag_sim/exposure"] += 1
            return
        except wire.WireError as exc:
            self.get_logger().error(f"bad exposure message: {exc}")
            return
        attempt = int(meta.get("attempt", 1))
        img, match = self.camera.measure(x_um, trial, frame, attempt)
        if img is None:
            self.get_logger().warn(f"trial {trial} frame {frame}: frame lost (drop_rate {self.p['drop_rate']})")
            return
        if self.p["publish_images"] and self.pub_image.get_subscription_count() > 0:  # 1.3 MB a frame: only if read
            self.pub_image.publish(wire.image_msg(img, t_ns))
        self._publish({"run": meta["run"], "trial": trial, "attempt": attempt, "frame": frame}, t_ns, match)

    def _on_trigger(self, msg):
        try:
            meta, t_ns = wire.parse_trigger(msg, key=self.key)
        except wire.WireError:
            self.refused["tag_stage/camera_trigger"] += 1
            return
        self._triggers[t_ns] = meta
        while len(self._triggers) > 1000:
            self._triggers.popitem(last=False)

    def _on_image(self, msg):
        t_ns = wire.stamp_ns(msg.header.stamp)
        meta = self._triggers.get(t_ns)
        if meta is None:
            self.get_logger().warn(f"frame stamped {t_ns} ns matches no camera trigger: dropped")
            return
        try:
            img = wire.image_array(msg)
        except wire.WireError as exc:
            self.get_logger().error(f"bad image: {exc}")
            return
        self._publish(meta, t_ns, self.camera.matcher.match(img))


def main(args=None):
    return run_node(CameraNode, args)


if __name__ == "__main__":
    main()
