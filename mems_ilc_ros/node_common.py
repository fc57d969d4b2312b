"""What every node of the graph shares: parameters from the one schema, and its main()."""
from __future__ import annotations

import sys

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from .core import auth
from .core.params import ParamError, check_consistency, node_schema


def _descriptor(p) -> ParameterDescriptor:
    d = ParameterDescriptor(description=p.description, read_only=p.read_only)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(map(str, p.choices))
    if p.min is not None and p.max is not None:
        if p.kind is float:
            d.floating_point_range = [FloatingPointRange(from_value=float(p.min), to_value=float(p.max))]
        elif p.kind is int:
            d.integer_range = [IntegerRange(from_value=int(p.min), to_value=int(p.max), step=1)]
    elif p.positive:
        d.additional_constraints = "> 0"
    elif p.min is not None:
        d.additional_constraints = f">= {p.min}"
    return d


SHARED_RATES = ("n_stages", "control_rate_hz", "camera_rate_hz", "ground_truth_rate_hz", "duration_s")


class ExperimentNode(Node):
    """A node whose parameters are its block of an experiment file (core/params.py).

    Unknown keys in the parameter file are a start-up error naming the key. A parameter set at
    run time is checked like the file; a rejected value keeps the old one. The shared rates are
    read-only once the node runs.
    """

    schema_name = ""

    def __init__(self, node_name: str, **kwargs):
        super().__init__(node_name, **kwargs)
        self._schema = {p.name: p for p in node_schema(self.schema_name)}
        for p in self._schema.values():
            desc = _descriptor(p)
            if p.name in SHARED_RATES:
                desc.read_only = True
            self.declare_parameter(p.name, p.default, desc)
        unknown = sorted(set(self._parameter_overrides) - set(self._schema) - {"use_sim_time"})
        if unknown:
            raise ParamError(f"{self.get_name()}: unknown parameter(s) {', '.join(map(repr, unknown))} "
                             f"in the parameter file or command line")
        self.p = {name: self.get_parameter(name).value for name in self._schema}
        for name, value in self.p.items():
            reason = self._schema[name].check(value)
            if reason:
                raise ParamError(f"{self.get_name()}: {reason}")
        check_consistency(self.p)
        # the run's key: tags every message this node publishes and checks every one it acts on
        self.key = auth.load_key(self.p["auth_key_file"]) if self.p["auth_key_file"] else None
        self.add_on_set_parameters_callback(self._on_set)

    def _on_set(self, params) -> SetParametersResult:
        new = dict(self.p)
        for prm in params:
            if prm.name == "use_sim_time":
                continue
            spec = self._schema.get(prm.name)
            if spec is None:
                return SetParametersResult(successful=False, reason=f"unknown parameter {prm.name!r}")
            reason = spec.check(prm.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            new[prm.name] = spec.coerce(prm.value)
        reason = self.validate_params(new)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        self.p = new
        self.params_changed()
        return SetParametersResult(successful=True)

    def validate_params(self, values: dict) -> str | None:
        """Node-specific cross checks of a candidate parameter set; None when acceptable."""
        return None

    def params_changed(self):
        """Called after an accepted parameter change (the new values are in self.p)."""


def run_node(node_cls, args=None) -> int:
    """main() of every node: spin until Ctrl-C or shutdown, then clean up."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = node_cls()
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ParamError, ValueError) as exc:  # auth.AuthError is a ValueError
        print(f"{node_cls.__name__}: error: {exc}", file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code
