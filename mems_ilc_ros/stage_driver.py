"""The device behind stage_node: a small driver interface, and the drivers found by entry point.

Modelled on ros2_control's hardware interface: the node's lifecycle transitions call the driver's
on_configure (open the device), on_activate, on_deactivate, on_cleanup (close it) and on_shutdown;
between them, write() hands the driver one trial's samples and read() reports what the device
applied and when it triggered the camera. output_zero() puts 0 V on every channel: the node calls it
on deactivate, shutdown, error and exit, and publishes what it returns.

The node does the interlock before write(): a driver only ever gets samples in [0, v_max_v], of
shape (n_stages, K) at control_rate_hz. The node's time is the trial's sample index k (0..K);
k is turned into a stamp by the node (t0 + k / control_rate_hz).

Optional capabilities (a real DAQ has neither): TRUTH, the stage's true position at sample instants
(the simulator's ground truth, for scoring), and EXPOSURE, the positions over a frame's exposure (for
the camera renderer). A driver lists the ones it has in `capabilities`; the node publishes
stage/ground_truth and sim/exposure only for a driver that has them.

Drivers are found through the entry-point group ENTRY_POINT_GROUP (`name = module:Class` in a
package's setup.py / setup.cfg); the node's `driver` parameter names one.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from importlib import metadata

import numpy as np

from .core.params import ParamError

ENTRY_POINT_GROUP = "mems_ilc_ros.stage_drivers"
TRUTH = "truth"
EXPOSURE = "exposure"
# this package's own drivers, known also when its entry points are not installed (a source tree on PYTHONPATH)
BUILTIN = {"sim": "mems_ilc_ros.sim_driver:SimDriver"}


class DriverError(OSError):
    """The device cannot be opened or used; the message says why in one line."""


@dataclass
class Readback:
    """What the device did over the sample instants [k0, k1) of the trial (k = K is the trial's end)."""

    applied: np.ndarray                            # (n, m) volts applied at samples k0 .. k0 + m - 1
    triggers: list = field(default_factory=list)   # (frame, k): camera triggers fired at sample k


class StageDriver:
    """The interface a stage/DAQ driver implements (the simulated stage is sim_driver.SimDriver)."""

    capabilities: frozenset = frozenset()  # of TRUTH, EXPOSURE

    def __init__(self, params: dict):
        """params: the stage_node's parameters (core/params.py); nothing is opened here."""
        self.p = dict(params)

    # ---- lifecycle (each may raise DriverError: the transition fails and says why)
    def on_configure(self):
        """Open the device."""

    def on_activate(self):
        """Arm the output: write() may come from now on."""

    def on_deactivate(self):
        """Disarm (the node has called output_zero() just before)."""

    def on_cleanup(self):
        """Close the device (the node may configure again)."""

    def on_shutdown(self):
        """Close the device for good (the node has called output_zero() just before)."""

    def params_changed(self, params: dict):
        """Parameters changed at run time; called between trials only."""
        self.p = dict(params)

    # ---- the trial
    def write(self, trial: int, attempt: int, u: np.ndarray):
        """Load one trial's samples u (n, K), volts, already inside [0, v_max_v]; played from k = 0."""
        raise NotImplementedError

    def read(self, k0: int, k1: int) -> Readback:
        """The applied samples and triggers of the instants [k0, k1) of the trial last written."""
        raise NotImplementedError

    def output_zero(self) -> np.ndarray:
        """Put 0 V on every channel now; returns the (n,) volts the device then applies."""
        raise NotImplementedError

    # ---- optional capabilities
    def truth(self, steps: np.ndarray) -> np.ndarray:
        """TRUTH: (n, len(steps)) true positions (um) at the sample instants steps."""
        raise NotImplementedError(f"{type(self).__name__} has no ground truth")

    def exposure(self, frame: int) -> np.ndarray:
        """EXPOSURE: (n, M) positions (um) over the exposure of frame `frame` of the trial."""
        raise NotImplementedError(f"{type(self).__name__} has no exposure positions")


def available() -> dict:
    """{name: entry point} of every driver found: this package's own and those of the entry-point group.
    A name registered by two packages with different targets is an error naming both."""
    found = {name: metadata.EntryPoint(name, value, ENTRY_POINT_GROUP) for name, value in BUILTIN.items()}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in found and found[ep.name].value != ep.value:
            raise ParamError(f"stage driver {ep.name!r} is registered twice: {found[ep.name].value} and {ep.value}")
        found[ep.name] = ep
    return found


def load(name: str) -> type:
    """The driver class registered as name; ParamError (one line, naming the drivers found) if none."""
    found = available()
    if name not in found:
        raise ParamError(f"stage_node: unknown driver {name!r} (drivers found in entry-point group "
                         f"{ENTRY_POINT_GROUP}: {', '.join(sorted(found))})")
    try:
        cls = found[name].load()
    except Exception as exc:  # noqa: BLE001 - whatever the package's import raises, say it in one line
        raise ParamError(f"stage_node: driver {name!r} ({found[name].value}) cannot be loaded: "
                         f"{type(exc).__name__}: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, StageDriver)):
        raise ParamError(f"stage_node: driver {name!r} ({found[name].value}) is not a StageDriver subclass")
    return cls
