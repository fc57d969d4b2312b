"""What every node of the graph shares: parameters from the one schema, and its main()."""
from __future__ import annotations

import sys

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from .core import auth
from .core.params import ParamError, is_ros_param, node_schema, read_only, read_only_reason, rules_reason


def _descriptor(p, fixed: bool) -> ParameterDescriptor:
    d = ParameterDescriptor(description=p.description, read_only=fixed)
    if p.choices:
        d.additional_constraints = "one of: " + ", ".join(map(str, p.choices))
    if p.min is not None and p.max is not None:
        if p.kind is float:
            d.floating_point_range = [FloatingPointRange(from_value=float(p.min), to_value=float(p.max))]
        elif p.kind is int:
            d.integer_range = [IntegerRange(from_value=int(p.min), to_value=int(p.max), step=1)]
    elif p.positive:
        d.additional_constraints = "> 0" + (f", <= {p.max:g}" if p.max is not None else "")
    elif p.min is not None:
        d.additional_constraints = f">= {p.min}"
    if fixed:
        d.additional_constraints = (d.additional_constraints + "; " if d.additional_constraints else "") + \
            "read-only while the node runs"
    return d


class ExperimentNode(Node):
    """A node whose parameters are its block of an experiment file (core/params.py).

    Unknown keys in the parameter file are a start-up error naming the key (rclpy's own, such as
    use_sim_time or qos_overrides.*, are accepted). A parameter set at run time is checked like the
    file in the on-set callback and applied in the post-set callback (params_changed); a rejected
    value keeps the old one. A parameter that cannot take effect while the node runs (params.LIVE)
    is read-only: its descriptor says so and a set is refused with the reason.
    """

    schema_name = ""

    def __init__(self, node_name: str, **kwargs):
        # every stage is a simulator of its own: its sim time is `clock` in its namespace (/clock at the
        # root), so two graphs in two namespaces keep their own time (rclpy's time source reads /clock)
        cli_args = list(kwargs.pop("cli_args", None) or [])
        super().__init__(node_name, cli_args=cli_args + ["--ros-args", "-r", "/clock:=clock"], **kwargs)
        self._schema = {p.name: p for p in node_schema(self.schema_name)}
        for p in self._schema.values():
            self.declare_parameter(p.name, p.default, _descriptor(p, read_only(self.schema_name, p.name)))
        unknown = sorted(n for n in self._parameter_overrides if n not in self._schema and not is_ros_param(n))
        if unknown:
            raise ParamError(f"{self.get_name()}: unknown parameter(s) {', '.join(map(repr, unknown))} "
                             f"in the parameter file or command line")
        self.p = {name: self.get_parameter(name).value for name in self._schema}
        for name, value in self.p.items():
            reason = self._schema[name].check(value)
            if reason:
                raise ParamError(f"{self.get_name()}: {reason}")
        reason = rules_reason(self.schema_name, self.p)
        if reason:
            raise ParamError(f"{self.get_name()}: {reason}")
        # the run's key: tags every message this node publishes and checks every one it acts on
        self.key = auth.load_key(self.p["auth_key_file"]) if self.p["auth_key_file"] else None
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._on_post_set)

    # rclpy's descriptor check refuses a read-only parameter before the on-set callback runs, with
    # a reason that does not say why: the node answers first, with its own
    def set_parameters_atomically(self, parameter_list) -> SetParametersResult:
        return self._read_only_refusal(parameter_list) or super().set_parameters_atomically(parameter_list)

    def set_parameters(self, parameter_list) -> list:
        return [self.set_parameters_atomically([prm]) for prm in parameter_list]

    def _read_only_refusal(self, params) -> SetParametersResult | None:
        for prm in params:
            if prm.name in self._schema and read_only(self.schema_name, prm.name):
                return SetParametersResult(successful=False, reason=read_only_reason(self.schema_name, prm.name))
        return None

    def _on_set(self, params) -> SetParametersResult:
        """Validation only: nothing changes here (that is _on_post_set's job)."""
        refused = self._read_only_refusal(params)
        if refused:
            return refused
        new = dict(self.p)
        for prm in params:
            spec = self._schema.get(prm.name)
            if spec is None:
                continue  # rclpy's own (use_sim_time): rclpy applies it
            reason = spec.check(prm.value)
            if reason:
                return SetParametersResult(successful=False, reason=reason)
            new[prm.name] = spec.coerce(prm.value)
        reason = rules_reason(self.schema_name, new) or self.validate_params(new)
        if reason:
            return SetParametersResult(successful=False, reason=reason)
        return SetParametersResult(successful=True)

    def _on_post_set(self, params):
        changed = {prm.name: self._schema[prm.name].coerce(prm.value) for prm in params if prm.name in self._schema}
        if changed:
            self.p = {**self.p, **changed}
            self.params_changed()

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
