"""trial_recorder: every trial of an experiment into a rosbag2 bag with MCAP storage.

Subscribes with raw=True (serialized CDR, nothing decoded) to the experiment's topics and writes
the bytes straight into the bag with rosbags: a real rosbag2 layout (metadata.yaml plus the .mcap
file) with each topic's QoS profile, readable by `ros2 bag`, Foxglove, PlotJuggler, rosbags and
the mcap libraries. Timestamps are the recorder's clock at receipt (sim time under
use_sim_time, like `ros2 bag record`). Frames are recorded only with record_images: true.

The bag is closed (metadata.yaml and the MCAP summary written) when the node is destroyed: on
SIGINT, on SIGTERM and at the end of a run. After SIGKILL there is no metadata.yaml and the MCAP
file has no summary section; its messages up to the last flushed chunk are still there
(`mcap recover` rebuilds such a file).
"""
from __future__ import annotations

import os
import time

from diagnostic_msgs.msg import DiagnosticStatus
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray, Header

from . import wire
from .node_common import ExperimentNode, run_node

# topic, message class, rosbags type name, QoS of the subscription
TOPICS = (
    ("ilc/reference", Float64MultiArray, wire.LATCHED_SUB_QOS),
    ("ilc/feedforward", Float64MultiArray, wire.LATCHED_SUB_QOS),
    ("stage/applied_voltage", Float64MultiArray, wire.STREAM_QOS),
    ("stage/ground_truth", Float64MultiArray, wire.STREAM_QOS),
    ("stage/camera_trigger", Header, wire.STREAM_QOS),
    ("sim/exposure", Float64MultiArray, wire.STREAM_QOS),
    ("stage/trial_done", DiagnosticStatus, wire.STREAM_QOS),
    ("stage/status", DiagnosticStatus, wire.STATUS_QOS),
    ("camera/measurement", JointState, wire.STREAM_QOS),
    ("estimator/estimate", Float64MultiArray, wire.STREAM_QOS),
    ("estimator/beta", Float64MultiArray, wire.STREAM_QOS),
    ("estimator/mean_residual", Float64MultiArray, wire.STREAM_QOS),
    ("estimator/status", DiagnosticStatus, wire.STATUS_QOS),
    ("ilc/metrics", DiagnosticStatus, wire.RESULTS_QOS),
    ("ilc/status", DiagnosticStatus, wire.STATUS_QOS),
    ("/clock", Clock, wire.STREAM_QOS),
)
IMAGES = ("camera/image_raw", Image, wire.SENSOR_QOS)


def ros_type_name(cls) -> str:
    """'std_msgs/msg/Float64MultiArray' for std_msgs.msg.Float64MultiArray."""
    return f"{cls.__module__.split('.')[0]}/msg/{cls.__name__}"


def bag_qos(qos) -> Qos:
    """An rclpy QoS profile as rosbag2 metadata records it."""
    zero = QosTime(0, 0)
    return Qos(QosHistory(int(qos.history)), int(qos.depth), QosReliability(int(qos.reliability)),
               QosDurability(int(qos.durability)), zero, zero, QosLiveliness(int(qos.liveliness)), zero, False)


class TrialRecorder(ExperimentNode):
    schema_name = "trial_recorder"

    def __init__(self, **kwargs):
        super().__init__("trial_recorder", **kwargs)
        path = self.p["bag_path"] or time.strftime(f"mems_ilc_{self.p['experiment'] or 'run'}_%Y%m%d_%H%M%S")
        if os.path.exists(path):
            raise ValueError(f"bag path {path!r} exists: the recorder never overwrites a bag")
        self.path = path
        self.counts = {}
        self._writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._writer.open()
        try:
            typestore = get_typestore(Stores.ROS2_JAZZY)
            topics = TOPICS + ((IMAGES,) if self.p["record_images"] else ())
            for topic, cls, qos in topics:
                name = self.resolve_topic_name(topic)
                conn = self._writer.add_connection(name, ros_type_name(cls), typestore=typestore,
                                                   offered_qos_profiles=[bag_qos(qos)])
                self.counts[name] = 0
                self.create_subscription(cls, topic, self._writer_for(conn, name), qos, raw=True)
            self.pub_status = self.create_publisher(DiagnosticStatus, "trial_recorder/status", wire.STATUS_QOS)
            self._publish_status()
        except BaseException:  # interrupted while starting: still leave a closed, readable bag
            self.close()
            raise
        self.get_logger().info(f"recording {len(topics)} topics into {path}")

    def _publish_status(self):
        self.pub_status.publish(wire.status_msg("trial_recorder", wire.OK, "recording", {
            "path": self.path, "ilc_metrics": self.counts.get(self.resolve_topic_name("ilc/metrics"), 0),
            "messages": sum(self.counts.values())}))

    def _writer_for(self, conn, name):
        report = name == self.resolve_topic_name("ilc/metrics")

        def write(data: bytes):
            if self._writer is not None:
                self._writer.write(conn, self.get_clock().now().nanoseconds, data)
                self.counts[name] += 1
                if report:  # a trial is complete in the bag: say so (the driver waits for it)
                    self._publish_status()
        return write

    def close(self):
        """Write metadata.yaml and the MCAP summary; safe to call twice."""
        if self._writer is not None:
            writer, self._writer = self._writer, None
            writer.close()

    def destroy_node(self):
        self.close()
        return super().destroy_node()


def main(args=None):
    return run_node(TrialRecorder, args)


if __name__ == "__main__":
    main()
