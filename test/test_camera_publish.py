"""camera_node builds and publishes a frame only while camera/image_raw has a subscriber."""
import numpy as np
from sensor_msgs.msg import Image, JointState
from std_msgs.msg import Float64MultiArray

from conftest import tagged
from mems_ilc_ros import wire


def test_camera_publishes_frames_only_to_a_subscriber(ros):
    from mems_ilc_ros.camera_node import CameraNode
    cam = ros.add(CameraNode(context=ros.context))
    published = []
    publish = cam.pub_image.publish
    cam.pub_image.publish = lambda msg: (published.append(msg.header.stamp.sec), publish(msg))
    peer = ros.node("peer")
    meas = []
    peer.create_subscription(JointState, "camera/measurement", meas.append, wire.STREAM_QOS)
    pub = peer.create_publisher(Float64MultiArray, "sim/exposure", wire.STREAM_QOS)
    meta = {"run": 1, "trial": 1, "attempt": 1, "frame": 0, "t0_ns": 0, "rate_hz": 10.0, "start": 0}
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0, 5)
    pub.publish(tagged(wire.series_msg, meta, np.full((1, 5), 20.0), wire.UM))
    assert ros.spin_until(lambda: len(meas) == 1)
    assert published == [] and cam.pub_image.get_subscription_count() == 0
    images = []
    peer.create_subscription(Image, "camera/image_raw", images.append, wire.SENSOR_QOS)
    assert ros.spin_until(lambda: cam.pub_image.get_subscription_count() > 0, 5)
    pub.publish(tagged(wire.series_msg, dict(meta, frame=1, start=1), np.full((1, 5), 20.0), wire.UM))
    assert ros.spin_until(lambda: len(meas) == 2 and len(images) == 1)
    assert len(published) == 1
    x = [wire.parse_measurement(m)[2][0] for m in meas]
    assert all(abs(v - 20.0) < 1.0 for v in x)  # measurements unchanged either way
