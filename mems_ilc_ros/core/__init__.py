"""ROS-free core: plant, references, vision, estimator, ILC, metrics and the experiment runner.

Nothing in this package imports rclpy.
"""
