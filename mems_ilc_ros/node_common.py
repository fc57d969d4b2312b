"""What every node of the graph shares: parameters from the one schema, and its main()."""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import time
import traceback

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.lifecycle import LifecycleNodeMixin
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.task import Future

from .core import auth
from .core.params import ParamError, is_ros_param, node_schema, read_only, read_only_reason, rules_reason
from .node_logger import NodeLogger

RCLError = _rclpy.RCLError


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


def count_refused(node, key: str, log, text: str):
    """node.refused[key] += 1, and text to log the first time only: a peer's flood of bad messages costs
    a count each, not a log line each (the counts go out in the node's status)."""
    node.refused[key] += 1
    if node.refused[key] == 1:
        log(text)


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
        self._logger = NodeLogger(self._logger.name)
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

    def destroy_node(self):
        diag = getattr(self, "_diagnostics", None)
        if diag is not None:  # a state held back (diagnostics.MIN_GAP_S) goes out before the node does
            diag.close()
        super().destroy_node()


class ManagedExperimentNode(LifecycleNodeMixin, ExperimentNode):
    """An ExperimentNode that is also a managed (lifecycle) node: the same parameters, key and on-set
    callbacks, plus the standard lifecycle services (<node>/change_state, <node>/get_state, ...) and
    the transition callbacks on_configure, on_activate, on_deactivate, on_cleanup, on_shutdown and
    on_error, which a subclass overrides. The node starts in unconfigured."""

    def __init__(self, node_name: str, **kwargs):
        ExperimentNode.__init__(self, node_name, **kwargs)
        LifecycleNodeMixin.__init__(self, enable_communication_interface=True)
        # rclpy raises out of the executor on a transition the current state does not have: one
        # peer's request would end the node. It is refused instead (success false), and logged.
        srv = self._service_change_state
        inner = srv.callback

        def change_state(request, response):
            try:
                return inner(request, response)
            except RCLError as exc:
                t = request.transition
                self.get_logger().warn(f"lifecycle transition {t.label or t.id} refused in state "
                                       f"{self.lifecycle_state}: {exc}")
                response.success = False
                return response
        srv.callback = change_state

    def destroy_node(self):
        # rclpy's LifecycleNode leaves its state machine, which holds the node's handle, to the garbage
        # collector: until then the node stays on the graph (a node that failed to start, kept by a
        # traceback, would be seen by every later node of the process)
        super().destroy_node()
        self._state_machine.destroy_when_not_in_use()

    @property
    def lifecycle_state(self) -> str:
        """The state's label: unconfigured, inactive, active, finalized (or a transition's, such as
        configuring, while one runs)."""
        return self._state_machine.current_state[1]


PARENT_PID_ENV = "MEMS_ILC_PARENT_PID"  # set by mems-ilc for the nodes it starts: end with it
PARENT_WATCH_S = 0.2  # how often a started node checks that mems-ilc still runs
_PR_SET_PDEATHSIG = 1
# the kernel's word that mems-ilc died: a signal of its own, since the SIGTERM of a user and the death
# of a parent call for different waits, and the parent pid (os.getppid) of a node whose mems-ilc is
# being killed changes only once every thread of that process has gone, some time after the signal
PARENT_DEATH_SIGNAL = signal.SIGRTMIN


class _Stop:
    """SIGINT / SIGTERM, or the death of the mems-ilc (pid parent) that started the node, end the spin
    loop; orphaned says it was the death."""

    def __init__(self, parent: int | None = None):
        self.why, self.parent, self.orphaned = None, parent, False
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        signal.signal(PARENT_DEATH_SIGNAL, self._on_parent_death)  # before prctl: its default ends the process

    def _on_signal(self, signum, _frame):
        self.why = f"signal {signum}"

    def _on_parent_death(self, _signum, _frame):
        self.parent_exited()

    def parent_exited(self):
        self.why, self.orphaned = f"parent process {self.parent} exited", True


def _die_with_parent(parent: int) -> bool:
    """The kernel sends PARENT_DEATH_SIGNAL when the parent dies (SIGKILL included); False if it is
    gone already."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL), 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the parent watch in the spin loop remains
        pass
    return os.getppid() == parent


READERS_MATCH_S = 3.0  # at most this long, once, a node's first output waits for its writer's readers


def await_readers(node, pub, topic: str, timeout_s: float = READERS_MATCH_S) -> bool:
    """Block until pub's writer has matched every reader of `topic` that this node's graph shows, or
    timeout_s passes; True if matched. A volatile writer's messages reach only the readers matched when
    they are sent, and a writer can match a reader some time after the graph shows it (trial 1 of a
    --processes run lost its trial_done or camera frames at one reader so). Discovery runs in DDS's own
    threads, so the wait, in a callback, does not hold it up."""
    end = time.monotonic() + timeout_s
    while pub.get_subscription_count() < node.count_subscribers(topic):
        if time.monotonic() >= end:
            node.get_logger().warn(f"{topic}: {pub.get_subscription_count()} of {node.count_subscribers(topic)} "
                                   f"readers matched after {timeout_s:g} s; publishing anyway")
            return False
        time.sleep(0.005)
    return True


def await_readers_once(node, outputs):
    """await_readers for each (publisher, topic) of outputs, on the node's first call only: its first
    output waits for its readers' match, the later ones go out at once."""
    if getattr(node, "_readers_awaited", False):
        return
    node._readers_awaited = True
    for pub, topic in outputs:
        await_readers(node, pub, topic)


EXECUTORS = ("events", "single")  # make_executor's kinds: the first is what the one-process graph spins on


class _Wrapped:
    """An executor of rclpy's C++ core behind a Python object whose attributes can be replaced
    (live.attach extends shutdown), everything else passed through."""

    def __init__(self, inner):
        self._inner = inner

    def __getattr__(self, name):
        return getattr(self._inner, name)


def make_executor(context=None, kind: str = EXECUTORS[0]):
    """The executor a node or the graph spins on.

    events: rclpy's EventsExecutor (rclpy.experimental), which reacts to each ready entity instead of
    rebuilding a wait set of every subscription, service, QoS event and timer of every node before
    each callback (SingleThreadedExecutor's cost grows with the entities and is paid per callback).
    single: rclpy's SingleThreadedExecutor, also where rclpy has no EventsExecutor.
    """
    if kind not in EXECUTORS:
        raise ValueError(f"executor {kind!r}: one of {', '.join(EXECUTORS)}")
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:  # an rclpy older than 7.1
            pass
        else:
            return _Wrapped(EventsExecutor(context=context))
    return SingleThreadedExecutor(context=context)


class SliceSpinner:
    """Spins an executor in slices of about period_s (seconds): every callback that comes ready within a
    slice in one call into the executor, where spin_once takes one callback per call and a loop around it
    pays the call, and its own checks, once per message. A steady timer of node ends each slice by
    completing the slice's Future: rclpy's EventsExecutor (7.1) given only a timeout does not return while
    callbacks keep coming. Each slice has a new Future, since the executors add a done-callback to it."""

    def __init__(self, node, executor, period_s: float):
        self.node, self.executor, self.period_s = node, executor, period_s
        self._future, self._started = None, 0.0
        # a free-running timer: resetting it at each slice delayed the other timers of the
        # EventsExecutor (rclpy 7.1.6) more and more (a stand-in camera's run stalled so)
        self._timer = node.create_timer(period_s, self._end, clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _end(self):
        # a firing queued while nobody spun (the checks between slices took long) would end the next
        # slice at its start: a slice lasts from half a period to one and a half
        if self._future is not None and not self._future.done() and \
                time.monotonic() - self._started >= self.period_s / 2:
            self._future.set_result(True)

    def spin(self):
        """One slice: returns half a period to one and a half later (later by the callback then running)."""
        self._future = Future()
        self._started = time.monotonic()
        try:
            self.executor.spin_until_future_complete(self._future, timeout_sec=2 * self.period_s)
        finally:
            self._future = None

    def destroy(self):
        self.node.destroy_timer(self._timer)


def _spin(node, stop: _Stop):
    """Spin until a signal, rclpy shutdown, or (stop.parent set) the parent process is gone."""
    # a node process spins on SingleThreadedExecutor: on EventsExecutor, trial 1 of a --processes run
    # lost its camera frames in 1 of 6 runs, before await_readers (the one-process graph, whose nodes
    # share one executor made before anything is sent, spins on EventsExecutor)
    executor = make_executor(kind="single")
    executor.add_node(node)
    next_watch = time.monotonic() + PARENT_WATCH_S
    try:
        while stop.why is None and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
            if stop.parent is not None and time.monotonic() > next_watch:
                next_watch = time.monotonic() + PARENT_WATCH_S
                if os.getppid() != stop.parent:
                    stop.parent_exited()
    finally:
        executor.remove_node(node)
        executor.shutdown()


def _safe_stop(node, ack_timeout_s: float):
    """The node's last act before it is destroyed (stage_node: the output to 0 V), with rclpy still up;
    what it sends waits at most ack_timeout_s for its readers' acknowledgement."""
    safe_stop = getattr(node, "safe_stop", None)
    if callable(safe_stop):
        try:
            safe_stop(ack_timeout_s=ack_timeout_s)
        except Exception:  # the node still has to be destroyed; the traceback goes to its log
            traceback.print_exc()
            return 1
    return 0


FLUSH_S = 0.5  # at most this long, in all (its safe stop's wait included), a stopping node waits for acks
ORPHAN_FLUSH_S = 0.1  # the same once mems-ilc died: the readers of its driver never acknowledge


def wait_acked(pubs, timeout_s: float):
    """Wait (at most timeout_s in all) until the readers of each of pubs have acknowledged every
    message it sent; a publisher without readers, or without acknowledgements, has nothing to wait for."""
    from rclpy.duration import Duration
    end = time.monotonic() + timeout_s
    for pub in pubs:
        left = end - time.monotonic()
        if left <= 0:
            return
        try:
            if pub.get_subscription_count() > 0:
                pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
        except Exception:  # noqa: BLE001 - best effort (a best-effort writer has nothing to wait for)
            pass


def _flush(node, timeout_s: float = FLUSH_S):
    """What node sent, acknowledged by its readers (at most timeout_s in all): a process that ends right
    after a publish (say, the ILC's last metrics at Ctrl-C) would otherwise leave one reader (the
    driver) without what another (the recorder) got."""
    wait_acked(list(node.publishers), timeout_s)


def run_node(node_cls, args=None) -> int:
    """main() of every node: spin until SIGINT / SIGTERM / shutdown, then stop safely and clean up.

    The node's own handlers take the signals (not rclpy's), so after a signal the context is still
    up: node.safe_stop(ack_timeout_s) (if the node has one) runs first and can still publish, what the
    node sent is acknowledged by its readers (at most FLUSH_S from the stop, safe_stop's own wait
    included), the stop is logged, then the node is destroyed (the recorder closes its bag). A node
    started by mems-ilc (MEMS_ILC_PARENT_PID in its environment) also ends this way when mems-ilc
    dies, even by SIGKILL, its waits then cut to ORPHAN_FLUSH_S: PR_SET_PDEATHSIG sends it
    PARENT_DEATH_SIGNAL, and a watch of os.getppid() every PARENT_WATCH_S covers systems without prctl.
    Exit code 0 after a signal, 2 for bad parameters or a bag path it cannot use, 1 for an error.
    """
    parent = int(os.environ[PARENT_PID_ENV]) if os.environ.get(PARENT_PID_ENV) else None
    stop = _Stop(parent)
    if parent is not None and not _die_with_parent(parent):
        return 0  # mems-ilc ended before this node got going
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    from . import wire
    wire.keep_own_parses(False)  # one node in this process: none of its messages reaches a reader here
    node = None
    code = 0
    try:
        node = node_cls()
        _spin(node, stop)
    except ExternalShutdownException:
        pass
    except (ParamError, ValueError, OSError) as exc:  # auth.AuthError is a ValueError
        print(f"{node_cls.__name__}: error: {exc}", file=sys.stderr)
        traceback.print_exc()
        code = 2
    finally:
        if node is not None:
            # one budget, the safe stop's own wait (the stage's 0 V) counted; a short one once mems-ilc
            # died, whose readers would hold every wait to its end
            budget = ORPHAN_FLUSH_S if stop.orphaned else FLUSH_S
            end = time.monotonic() + budget
            code = _safe_stop(node, budget) or code
            _flush(node, max(0.0, end - time.monotonic()))
            if stop.why:  # after the safe stop and the flush: a plain node's first log call (rclpy's logger,
                node.get_logger().info(f"stopping: {stop.why}")  # not NodeLogger) takes 0.03-0.3 s
            node.destroy_node()
        rclpy.try_shutdown()
    return code
