"""camera_node: the device tips' positions from frames, by pattern matching at the camera rate.

frame_source render - for each frame of sim/exposure (a stage tick's frames, from stage_node)
                      render it from the tips' exposure positions, publish it on camera/image_raw
                      (sensor-data QoS) when something subscribes to it, match it.
frame_source topic  - match every frame a camera driver publishes on image_topic (mono8, mono16,
                      rgb8 or bgr8), paired with a trigger of stage/camera_trigger by stamp (within
                      pair_tolerance_s of the trigger instant plus pair_offset_s) or by sequence
                      (core/vision.TriggerPairing); what cannot be paired, or is paired twice, is counted.
Either way camera/measurement carries the positions stamped with the trigger instant; a rejected
match is published with position NaN, never as a position. camera/status carries the counts.
"""
from __future__ import annotations

from collections import Counter

import numpy as np
from rclpy.clock import Clock, ClockType

from . import diagnostics, wire
from .core.build import camera_from_params
from .core.rates import Rates
from .core.vision import PAIR_COUNTS, TriggerPairing
from .node_common import ExperimentNode, await_readers_once, count_refused, run_node
from .process_exit import exit_process


class CameraNode(ExperimentNode):
    schema_name = "camera_node"

    def __init__(self, **kwargs):
        super().__init__("camera_node", **kwargs)
        self.camera = camera_from_params(self.p)
        self.pub_meas = wire.publisher(self, "camera/measurement")
        self.pub_image = wire.publisher(self, "camera/image_raw")
        self.pub_status = wire.publisher(self, "camera/status")
        self.refused = Counter()        # messages without the run's tag, by topic; frames in other encodings
        self.pairing = self._pairing()
        wire.subscribe(self, "sim/exposure", self._on_exposure)
        if self.p["frame_source"] == "topic":  # a camera driver's frames, paired with the triggers
            wire.subscribe(self, "stage/camera_trigger", self._on_trigger)
            wire.subscribe(self, "camera/frames", self._on_image, topic=self.p["image_topic"])
        self.frames = 0
        self.rejected = 0
        self._status_sent = None
        self._odd_sent = (0,) * (len(PAIR_COUNTS) - 1)
        self.plots = diagnostics.PlotStreams(self, "plot/measurement")
        diagnostics.of(self, self.counts)
        self.create_timer(0.5, self._publish_status, clock=Clock(clock_type=ClockType.STEADY_TIME))  # wall time

    @property
    def _frames_per_trial(self) -> int:
        return len(Rates.from_params(self.p).frame_steps)   # a trial's frames, k = 0 to K

    def _pairing(self) -> TriggerPairing:
        p = self.p
        return TriggerPairing(p["pairing"], int(round(1e9 / p["camera_rate_hz"])), self._frames_per_trial,
                              tolerance_ns=int(round(p["pair_tolerance_s"] * 1e9)),
                              offset_ns=int(round(p["pair_offset_s"] * 1e9)))

    def counts(self) -> dict:
        """What the node did and refused, as values: camera/status, /diagnostics."""
        out = {"frames": self.frames, "rejected": self.rejected}
        out.update({f"pair_{k}": v for k, v in self.pairing.counts.items()})
        out.update({f"refused_{k}": v for k, v in sorted(self.refused.items())})
        return out

    def _publish_status(self):
        values = self.counts()
        if values == self._status_sent:
            return
        self._status_sent = values
        bad = any(v for k, v in values.items() if k.startswith("refused_") or k in (
            "pair_frames_unpaired", "pair_frames_doubled", "pair_triggers_without_frame"))
        self.pub_status.publish(wire.status_msg("camera_node", wire.WARN if bad else wire.OK,
                                                self.p["frame_source"], values, key=self.key, raw=True))

    def params_changed(self):
        self.camera = camera_from_params(self.p)

    def _publish(self, meta: dict, t_ns: int, match):
        self.frames += 1
        if not match.accepted.all():
            self.rejected += int((~match.accepted).sum())
            self.get_logger().warn(f"frame {meta}: rejected: {'; '.join(r for r in match.reasons if r)}")
        await_readers_once(self, ((self.pub_meas, "camera/measurement"),))  # the first one only
        self.pub_meas.publish(wire.measurement_msg(meta, t_ns, np.where(match.accepted, match.x_um, np.nan),
                                                   match.score, key=self.key, raw=True))
        self.plots.publish("plot/measurement", [t_ns], np.where(match.accepted, match.x_um, np.nan)[:, None])

    def _on_exposure(self, msg):
        if self.p["frame_source"] != "render":
            return
        try:
            meta, x_um = wire.parse_series(msg, wire.UM, key=self.key)
            trial, t0_ns = wire.meta_int(meta, "trial"), wire.meta_int(meta, "t0_ns")
            exposures = wire.split_exposures(meta, x_um, self._frames_per_trial)
        except wire.AuthFailure:
            self.refused["tag_sim/exposure"] += 1
            return
        except wire.WireError as exc:
            return self._malformed("sim/exposure", exc)
        attempt = int(meta.get("attempt", 1))
        # 1.3 MB a frame: published only if read, and only then rendered beyond the rows the matcher reads
        publish = self.p["publish_images"] and self.pub_image.get_subscription_count() > 0
        for frame, x in exposures:
            t_ns = t0_ns + int(round(frame * 1e9 / self.p["camera_rate_hz"]))
            img, match = self.camera.measure(x, trial, frame, attempt, full_frame=publish)
            if img is None:
                self.get_logger().warn(f"trial {trial} frame {frame}: frame lost (drop_rate {self.p['drop_rate']})")
                continue
            if publish:
                self.pub_image.publish(wire.image_msg(img, t_ns))
            self._publish({"run": meta["run"], "trial": trial, "attempt": attempt, "frame": frame}, t_ns, match)

    def _malformed(self, topic, exc):
        """Counted in camera/status (refused_malformed_<topic>), logged the first time."""
        count_refused(self, f"malformed_{topic}", self.get_logger().error,
                      f"{topic}: a message dropped ({exc}); later ones are counted only")

    def _on_trigger(self, msg):
        try:
            meta, t_ns = wire.parse_trigger(msg, key=self.key)
        except wire.AuthFailure:
            self.refused["tag_stage/camera_trigger"] += 1
            return
        except wire.WireError as exc:
            return self._malformed("stage/camera_trigger", exc)
        self._match_pairs(self.pairing.trigger(meta, t_ns))

    def _on_image(self, msg):
        try:
            img = wire.image_array(msg)
        except wire.WireError as exc:
            self.refused["encoding"] += 1
            self.get_logger().error(f"frame refused: {exc}")
            self._publish_status()
            return
        self._match_pairs(self.pairing.frame(wire.stamp_ns(msg.header.stamp), img))

    def _match_pairs(self, pairs):
        for pair in pairs:
            meta = {k: pair.meta[k] for k in ("run", "trial", "attempt", "frame") if k in pair.meta}
            self._publish(meta, pair.t_ns, self.camera.matcher.match(pair.frame))
        odd = tuple(self.pairing.counts[k] for k in PAIR_COUNTS if k != "paired")
        if odd != self._odd_sent:  # at once when something could not be paired; the rest on the timer
            self._odd_sent = odd
            self._publish_status()


def main(args=None):
    """The node's process (its console script): run_node, then exit_process with its code."""
    exit_process(run_node(CameraNode, args))


if __name__ == "__main__":
    main()
