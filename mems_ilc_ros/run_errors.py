"""How a run's failure is told, without ROS: the core backend's command line reports through these
too, and must not load rclpy to do it (graph.py raises GraphError; a core run never imports graph)."""
from __future__ import annotations


class GraphError(RuntimeError):
    """The graph could not run the experiment; the message says what was missing."""


def one_line(exc: BaseException) -> str:
    """An exception as one line of text: its type where the message alone would not say what it is."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, (GraphError, ValueError)) else f"{type(exc).__name__}: {text}"
