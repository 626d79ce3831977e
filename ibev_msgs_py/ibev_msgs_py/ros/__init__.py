"""The shared ROS node helper: the only rclpy-importing module of ``ibev_msgs_py``.

What every ibev node gets from here
-----------------------------------
* :func:`param` / :func:`declare_dataclass`: node parameters declared from a frozen
  dataclass, with descriptors (description, numeric range, read-only for structural
  values such as the model or the rate) and validated by the dataclass' ``__post_init__``.
* :data:`TIME_MODES`: ``sim`` (lock-step; the plant is the time master and publishes
  ``clock``; all loop nodes act on message stamps) or ``realtime`` (the plant, or a real
  vehicle driver, advances on the wall clock). Estimator and controller are event-driven
  on stamps in both modes, so they need no change between them.
* :class:`IbevNode`: contract QoS for publishers and subscriptions, callbacks that turn an
  exception into a clean node failure, a count-based readiness wait with a timeout that
  fails loudly, ``finish`` / ``fail`` and a ``done`` future.
* :func:`run_nodes` / :func:`node_main`: the standard ``main(args=None)``: LOCALHOST
  discovery by default, one executor (``EventsExecutor`` unless ``IBEV_EXECUTOR=single``),
  spin until every node is done, clean shutdown on SIGINT and SIGTERM, exit status 0 on
  success or signal, 1 if a node failed, 2 for a parameter error.
* :class:`ConfigError` / :meth:`IbevNode.config_file`: a malformed configuration file
  (bad YAML or JSON, a missing key, a value of the wrong type) found while a node is built
  is a parameter error (exit 2, one message naming the parameter, the file and what is
  accepted, no traceback); any other exception there is a bug (traceback, exit 1).
"""

from __future__ import annotations

import contextlib
import ctypes
import dataclasses
import faulthandler
import json
import os
import sys
import time
import traceback
import weakref
from typing import Any, Callable, Dict, Iterable, List, Optional, Sequence, Tuple

import rclpy
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from rclpy.task import Future

try:
    from rclpy._rclpy_pybind11 import RCLError as _RCLError
except ImportError:  # pragma: no cover - every rclpy of Jazzy has it
    _RCLError = RuntimeError

from ibev_msgs_py import cdr, contract
from ibev_msgs_py.linear_model import LinearModel
from ibev_msgs_py.start_gate import StartGate
from ibev_msgs_py.validate import InputGuard, Rejected, decode

#: Prefix of the one stdout line per node with its input rejections (``inputs_report``).
INPUTS_PREFIX = "IBEV_INPUTS "
#: Weak reference to the node whose constructor runs (set by ``IbevNode.__init__``, read by
#: :func:`run_nodes` to destroy a node whose construction failed).
_BUILDING: list = []

TIME_MODES = ("sim", "realtime")
#: Longest wait at exit for the acknowledgements of every reliable publisher of a process
#: (:func:`flush_publishers`): what a dead reader can cost, once.
FLUSH_TIMEOUT_S = 2.0
EXECUTORS = ("events", "single")

# ----------------------------------------------------------------------------- QoS


def qos_profile(spec: contract.QosSpec) -> QoSProfile:
    """rclpy QoS of a contract :class:`~ibev_msgs_py.contract.QosSpec`."""
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST,
        depth=int(spec.depth),
        reliability=(ReliabilityPolicy.RELIABLE if spec.reliability == "reliable"
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )


def topic_qos(name: str) -> QoSProfile:
    """QoS of contract topic ``name`` (``clock`` and unknown names get the loop QoS)."""
    row = contract.TOPICS_BY_NAME.get(name)
    return qos_profile(row.qos if row is not None else contract.LOOP_QOS)


# ----------------------------------------------------------------------------- parameters


def param(default: Any, description: str, *, lo: Optional[float] = None,
          hi: Optional[float] = None, choices: Optional[Sequence[str]] = None,
          read_only: bool = False) -> Any:
    """A dataclass field that is also a ROS parameter.

    Parameters
    ----------
    default : bool, int, float or str
        Default value; fixes the parameter type.
    description : str
        Shown by ``ros2 param describe``; say the unit and, for assumed values, why.
    lo, hi : float, optional
        Inclusive numeric range (put into the descriptor).
    choices : sequence of str, optional
        Accepted strings (listed in the descriptor's constraints and checked).
    read_only : bool
        Structural values (model, rate, file paths) cannot change at run time.
    """
    meta = {"description": description, "lo": lo, "hi": hi,
            "choices": tuple(choices) if choices else None, "read_only": read_only}
    return dataclasses.field(default=default, metadata={"ros": meta})


def check_choice(name: str, value: str, choices: Sequence[str]) -> None:
    """Raise ``ValueError`` naming the field, the value and the accepted list."""
    if value not in choices:
        raise ValueError(f"{name}: {value!r} is not accepted; accepted: {', '.join(choices)}")


def check_range(name: str, value: float, lo: Optional[float], hi: Optional[float],
                unit: str = "") -> None:
    """Raise ``ValueError`` if ``value`` is outside ``[lo, hi]`` (or not finite)."""
    v = float(value)
    if v != v or (lo is not None and v < lo) or (hi is not None and v > hi):
        raise ValueError(f"{name}: {value}{unit} is out of range; accepted "
                         f"[{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]{unit}")


def validate_fields(obj: Any) -> None:
    """Check every :func:`param` field's range and choices (call from ``__post_init__``)."""
    for f in dataclasses.fields(obj):
        meta = f.metadata.get("ros")
        if not meta:
            continue
        value = getattr(obj, f.name)
        if meta["choices"]:
            check_choice(f.name, value, meta["choices"])
        if meta["lo"] is not None or meta["hi"] is not None:
            check_range(f.name, value, meta["lo"], meta["hi"])


def _descriptor(name: str, default: Any, meta: Dict[str, Any]) -> ParameterDescriptor:
    desc = ParameterDescriptor(name=name, description=meta["description"],
                               read_only=bool(meta["read_only"]))
    lo, hi = meta["lo"], meta["hi"]
    if isinstance(default, bool):
        desc.type = ParameterType.PARAMETER_BOOL
    elif isinstance(default, int):
        desc.type = ParameterType.PARAMETER_INTEGER
        if lo is not None and hi is not None:
            desc.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=0)]
    elif isinstance(default, float):
        desc.type = ParameterType.PARAMETER_DOUBLE
        desc.dynamic_typing = True  # accept "-p rate_hz:=50" (an INTEGER) for a double
        if lo is not None and hi is not None:
            desc.floating_point_range = [FloatingPointRange(from_value=float(lo),
                                                            to_value=float(hi), step=0.0)]
    else:
        desc.type = ParameterType.PARAMETER_STRING
    if meta["choices"]:
        desc.additional_constraints = "one of: " + ", ".join(meta["choices"])
    return desc


def declare_dataclass(node: Node, cls: type) -> Any:
    """Declare every field of dataclass ``cls`` as a parameter of ``node`` and build it.

    A field without :func:`param` metadata is declared with an empty description. A value of
    the wrong type or out of range makes rclpy or ``cls.__post_init__`` raise; the error is
    re-raised as ``ValueError`` naming the node, the field and the value.
    """
    values = {}
    for f in dataclasses.fields(cls):
        meta = f.metadata.get("ros") or {"description": "", "lo": None, "hi": None,
                                         "choices": None, "read_only": False}
        default = f.default
        if default is dataclasses.MISSING:
            raise TypeError(f"{cls.__name__}.{f.name}: parameter fields need a default")
        try:
            p = node.declare_parameter(f.name, default, _descriptor(f.name, default, meta))
        except Exception as exc:  # rclpy: InvalidParameterTypeException, out of range ...
            raise ValueError(f"node {node.get_name()}: parameter {f.name}: {exc}") from None
        value = p.value
        if isinstance(default, float):
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"node {node.get_name()}: parameter {f.name}: {value!r} is "
                                 "not a number")
            value = float(value)
        values[f.name] = value
    try:
        return cls(**values)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"node {node.get_name()}: {exc}") from None


# ----------------------------------------------------------------------------- node base


class NodeFailed(RuntimeError):
    """Raised inside a callback to stop the node with an error message."""


class ConfigError(ValueError):
    """A configuration error found while building a node (:func:`run_nodes`: exit 2).

    The message names the node, the parameter, the file and what is accepted.
    """


#: What reading a malformed configuration file raises (besides ``yaml.YAMLError``, added
#: when yaml is loaded): the file cannot be read, is not the format, lacks a key, or holds
#: a value of the wrong type or shape.
FILE_ERRORS: Tuple[type, ...] = (OSError, ValueError, KeyError, TypeError, IndexError,
                                 AttributeError)


def _file_error_types() -> Tuple[type, ...]:
    yaml = sys.modules.get("yaml")  # only a YAML reader can have raised a YAMLError
    extra = (yaml.YAMLError,) if yaml is not None and hasattr(yaml, "YAMLError") else ()
    return FILE_ERRORS + extra


def describe_file_error(exc: BaseException, name: str = "", path: Any = None) -> str:
    """One line saying what is wrong with a file, from the exception its reader raised.

    A reader's own ``"<name>: '<path>' "`` prefix is dropped (the caller names both).
    """
    def own(text: str) -> str:
        text = " ".join(str(text).split())
        if name:
            for prefix in (f"{name}: {str(path)!r} ", f"{name}: {str(path)!r}: ", f"{name}: "):
                if text.startswith(prefix):
                    return text[len(prefix):]
        return text

    yaml = sys.modules.get("yaml")
    if yaml is not None and isinstance(exc, getattr(yaml, "YAMLError", ())):
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        return f"not valid YAML{where}: {problem}"
    if isinstance(exc, json.JSONDecodeError):
        return f"not valid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
    if isinstance(exc, OSError):
        return f"cannot be read: {exc.strerror}" if exc.strerror else own(str(exc))
    if isinstance(exc, KeyError):
        return f"lacks the key {exc.args[0]!r}" if exc.args else "lacks a key"
    if isinstance(exc, ValueError):
        return own(str(exc))
    return f"{type(exc).__name__}: {own(str(exc))}"


def config_file_error(node: str, name: str, path: Any, accepted: str,
                      exc: BaseException) -> ConfigError:
    """The :class:`ConfigError` of parameter ``name`` = ``path`` of ``node`` for ``exc``."""
    return ConfigError(f"node {node}: parameter {name} = {str(path)!r}: "
                       f"{describe_file_error(exc, name, path)}; accepted: {accepted}")


def publish_start(node: Node, t0_ns: int):
    """The start protocol, driver side: publish ``plant/start`` (latched) stamped ``t0_ns``,
    the stamp of step 0, from ``node``. Call it once, before the first sample. Returns the
    publisher: keep it alive, a latched sample lives as long as its writer."""
    from std_msgs.msg import Header
    from ibev_msgs_py import convert
    pub = node.create_publisher(Header, contract.PLANT_START, topic_qos(contract.PLANT_START))
    pub.publish(convert.start_to_msg(int(t0_ns)))
    return pub


class IbevNode(Node):
    """Base of every ibev node: contract QoS, guarded callbacks, readiness, done/fail.

    Parameters
    ----------
    node_name : str
    params_cls : dataclass type, optional
        Declared as parameters; the built instance is ``self.params``.
    params : dataclass instance, optional
        Use this instead of declaring (tests, composition with injected cores).
    **node_kwargs
        Passed to ``rclpy.node.Node``.
    """

    def __init__(self, node_name: str, params_cls: Optional[type] = None,
                 params: Any = None, **node_kwargs):
        super().__init__(node_name, **node_kwargs)
        if self.get_parameter("use_sim_time").value:
            # ROS time would stall every timer until someone publishes /clock: refuse it
            super().destroy_node()
            raise ConfigError(f"node {node_name}: use_sim_time: true is not accepted; accepted: "
                              "false (the ibev nodes keep their own time: in sim mode the "
                              "plant's steps on clock, in realtime mode the steady clock)")
        self.done = Future()
        self.failure: Optional[str] = None
        if params is not None:
            self.params = params
        elif params_cls is not None:
            self.params = declare_dataclass(self, params_cls)
        else:
            self.params = None
        self._ready_timer = None
        _BUILDING[:] = [weakref.ref(self)]  # run_nodes tears it down if the build fails
        #: rcl errors of callbacks cut short by the context's shutdown (not failures)
        self.shutdown_errors = 0
        #: :class:`~ibev_msgs_py.validate.InputGuard` of a node that validates its inputs
        self.inputs: Optional[InputGuard] = None
        #: realtime: the gate that holds inputs until ``plant/start`` (:meth:`await_start`)
        self.start_gate: Optional[StartGate] = None
        self._start_hooks: List[Callable[[int], None]] = []

    def make_input_guard(self, dt_ns: int, origin_ns: Optional[int] = 0, exact: bool = False,
                         quiet_s: float = 2.0) -> InputGuard:
        """Create ``self.inputs``: stamp checks, rejection counters, one warning per burst.

        ``exact``: stamps must lie exactly on the grid (lock-step ``sim`` mode); else a
        quarter period of jitter is accepted (a real driver's clock, as the monitor).
        """
        self.inputs = InputGuard(dt_ns, origin_ns, quiet_s=quiet_s,
                                 log=lambda text: self.get_logger().warning(text),
                                 tolerance_ns=0 if exact else None)
        return self.inputs

    def input_summary(self) -> Optional[Dict[str, Any]]:
        """``{"node", "rejected", "rejected_total"}`` of ``self.inputs`` (None without one).

        :func:`run_nodes` prints it as one ``IBEV_INPUTS {json}`` stdout line per node when
        the nodes finish or are stopped (SIGINT/SIGTERM); override to report otherwise.
        """
        if self.inputs is None:
            return None
        out = self.inputs.summary(self.get_fully_qualified_name())
        gate = self.start_gate
        if gate is not None and gate.dropped:
            out.setdefault("dropped", {})[f"held before {contract.PLANT_START}"] = gate.dropped
        return out

    @contextlib.contextmanager
    def config_file(self, name: str, accepted: str):
        """Context: read parameter ``name``'s file; a malformed file is a :class:`ConfigError`.

        Put the reading *and* the checks of what was read inside, nothing else: every
        exception of :data:`FILE_ERRORS` (and ``yaml.YAMLError``) raised there becomes a
        parameter error naming the node, the parameter, the file and ``accepted``.

        Example: ``with self.config_file("linear_model_path", "a JSON object ..."):
        lin = LinearModel.load(p.linear_model_path)``.
        """
        path = getattr(self.params, name)
        try:
            yield path
        except ConfigError:
            raise
        except Exception as exc:  # noqa: BLE001 - filtered just below
            if not isinstance(exc, _file_error_types()):
                raise  # a bug, not the file: keep the traceback
            raise config_file_error(self.get_name(), name, path, accepted, exc) from None

    def pub(self, msg_type, name: str):
        """Publisher on contract topic ``name`` with the contract QoS."""
        return self.create_publisher(msg_type, name, topic_qos(name))

    def await_start(self, timeout_s: float,
                    on_start: Optional[Callable[[int], None]] = None) -> None:
        """The realtime start protocol (:mod:`ibev_msgs_py.start_gate`): take step 0 from
        ``plant/start`` and hold every input subscribed after this call until it came.

        Call it before creating the input subscriptions. At the start ``self.inputs`` gets
        its origin, ``on_start(t0_ns)`` runs, then the held messages go to their callbacks
        in arrival order (:meth:`open_start_gate` for the timeout).
        """
        from std_msgs.msg import Header
        if on_start is not None:
            self._start_hooks.append(on_start)
        self.create_subscription(Header, contract.PLANT_START, self.guard(self._on_start),
                                 topic_qos(contract.PLANT_START))
        self.open_start_gate(timeout_s)

    def open_start_gate(self, timeout_s: float) -> StartGate:
        """Hold the inputs subscribed from now on until :meth:`release_start`. When inputs
        have been held for ``timeout_s`` (steady clock) without a start, the node fails
        naming the topic: a driver that streams without ``plant/start`` is a wiring error,
        not a hang."""
        from rclpy.clock import Clock, ClockType
        gate = self.start_gate = StartGate()

        def check() -> None:
            if gate.start_ns is None and gate.waiting_s() > timeout_s:
                raise NodeFailed(
                    f"inputs arrive but no {contract.PLANT_START} came within {timeout_s:g} s "
                    f"({gate.held} held): a driver publishes it once, latched, with the stamp "
                    "of its step 0, before its first sample")
        self.create_timer(min(1.0, max(0.05, timeout_s / 10.0)), self.guard(check),
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        return gate

    def release_start(self, t0_ns: int) -> None:
        """The start is known: hand the held inputs on (once; later calls do nothing)."""
        gate = self.start_gate
        if gate is None or gate.start_ns is not None:
            return
        self.get_logger().info(f"run start: t_0 = {t0_ns} ns ({contract.PLANT_START}); "
                               f"{gate.held} input(s) held before it handed on")
        gate.open(int(t0_ns))

    def _on_start(self, msg: Any) -> None:
        try:
            stamp, _ = decode(contract.PLANT_START, msg)
            if self.inputs is not None:
                stamp = self.inputs.once(contract.PLANT_START, stamp)
        except Rejected as rej:
            if self.inputs is not None:
                self.inputs.reject(contract.PLANT_START, rej)
            return
        if self.inputs is not None and self.inputs.origin_ns is None:
            self.inputs.origin_ns = int(stamp)
        for hook in self._start_hooks:
            hook(int(stamp))
        self.release_start(int(stamp))

    def gated(self, callback: Callable[[Any], None]) -> Callable[[Any], None]:
        """``callback`` behind the start gate (unchanged when there is none)."""
        return callback if self.start_gate is None else self.start_gate.wrap(callback)

    def sub(self, msg_type, name: str, callback: Callable[[Any], None], raw: bool = False,
            light: bool = False):
        """Subscription on contract topic ``name``; an exception in ``callback`` fails the node.

        ``raw=True``: ``callback`` gets the serialized bytes. ``light=True`` (for callbacks
        that only read the message, as the loop nodes' inputs): for the types
        :mod:`ibev_msgs_py.cdr` reads (clock, joint states, stamped vectors and twists) the
        subscription is raw and ``callback`` gets a light message read from the bytes (same
        attributes, values bit-exact, ~5x cheaper than rclpy's conversion); bytes it
        declines are deserialized by rclpy as before. A light message is not a rosidl
        message: it cannot be published or copied as one.
        """
        if light and not raw:
            msgtype = _type_name(msg_type)
            if msgtype in cdr.LIGHT:
                callback = _light_reader(msg_type, msgtype, callback)
                raw = True
        return self.create_subscription(msg_type, name, self.guard(self.gated(callback)),
                                        topic_qos(name), raw=raw)

    def guard(self, callback: Callable[..., None]) -> Callable[..., None]:
        """Wrap ``callback`` so that an exception ends the node with the error logged.

        One exception is not a failure: an rcl error (``RCLError``, e.g. "Failed to
        publish: publisher's context is invalid") raised while the node's context is no
        longer ok. That is a SIGINT/SIGTERM landing in the middle of the callback (rclpy's
        signal handler shuts the context down from another thread); the node is being
        stopped, and stopped nodes exit 0. The same error with the context still ok, and
        any other exception at any time, fails the node.
        """
        def guarded(*args):
            if self.done.done():
                return
            try:
                callback(*args)
            except NodeFailed as exc:
                self.fail(str(exc))
            except Exception as exc:  # noqa: BLE001 - any error ends the run loudly
                if self.stopped_by_shutdown(exc):
                    return
                self.fail(f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
        return guarded

    def stopped_by_shutdown(self, exc: BaseException) -> bool:
        """True if ``exc`` is an rcl error caused by the context's shutdown (a signal).

        Counted in ``self.shutdown_errors`` and logged at debug level; the node is then
        left to the shutdown (:func:`spin_nodes` ends with ``ExternalShutdownException``).
        """
        if not isinstance(exc, _RCLError) or _context_ok(self.context):
            return False
        self.shutdown_errors += 1
        try:
            self.get_logger().debug(f"during shutdown: {type(exc).__name__}: {exc}")
        except Exception:  # noqa: BLE001 - logging must not turn this into a failure
            pass
        return True

    # -- readiness -----------------------------------------------------------------
    def when_ready(self, checks: Sequence[Tuple[str, Callable[[], bool]]],
                   on_ready: Callable[[], None], timeout_s: float,
                   period_s: float = 0.01) -> None:
        """Call ``on_ready`` once every check holds; fail naming the unmet ones on timeout.

        Counts of matched endpoints (``publisher.get_subscription_count()``,
        ``subscription.get_publisher_count()``) are the checks: never sleep-and-hope.
        """
        t_end = time.monotonic() + float(timeout_s)

        def poll():
            if self.done.done():
                self.destroy_timer(timer)
                return
            unmet = [label for label, ok in checks if not ok()]
            if not unmet:
                self.destroy_timer(timer)
                on_ready()
            elif time.monotonic() > t_end:
                self.destroy_timer(timer)
                raise NodeFailed(f"not ready after {timeout_s} s: waiting for {'; '.join(unmet)}")

        from rclpy.clock import Clock, ClockType
        # the steady clock: readiness must time out whatever the node's clock does
        timer = self.create_timer(period_s, self.guard(poll),
                                  clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._ready_timer = timer

    # -- end -----------------------------------------------------------------------
    def finish(self) -> None:
        """Mark this node done (its main loop returns)."""
        if not self.done.done():
            self.done.set_result(self.failure is None)

    def fail(self, message: str) -> None:
        """Log ``message`` as an error and end the node with a failure."""
        if self.failure is None:
            self.failure = message
            self.get_logger().error(message)
        self.finish()


def _context_ok(context) -> bool:
    try:
        return bool(context.ok())
    except Exception:  # noqa: BLE001 - a destroyed context is not ok
        return False


#: What a ``linear_model_path`` parameter accepts (estimator, controller); the file form is
#: the JSON Schema ``ibev_msgs_py/linear_model.schema.json`` (docs/linear_model.md).
LINEAR_MODEL_ACCEPTED = ("a JSON object (ibev-linearize --json) with A (n x n), B and C (n "
                         "numbers each) and state_names (n labels); optional c and x_op "
                         "(n numbers), u_op and speed_to_output (numbers) and the other "
                         "keys of the schema ibev_msgs_py/linear_model.schema.json "
                         "(docs/linear_model.md)")


def read_linear_model(node: IbevNode, name: str = "linear_model_path") -> LinearModel:
    """The ``LinearModel`` of the file in ``node``'s parameter ``name``, read and checked.

    :meth:`ibev_msgs_py.linear_model.LinearModel.load` (docs/linear_model.md). A file that
    cannot be read, is not JSON or is malformed raises :class:`ConfigError`.
    """
    with node.config_file(name, LINEAR_MODEL_ACCEPTED) as path:
        return LinearModel.load(path, label=name)


def _type_name(msg_type) -> str:
    """``"sensor_msgs/msg/JointState"`` of a rosidl message class."""
    return f"{msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}"


def _light_reader(msg_type, msgtype: str, callback: Callable[[Any], None]):
    """Raw-bytes callback: a light message (:func:`ibev_msgs_py.cdr.read`) to ``callback``,
    or rclpy's own message where the fast reader declines the bytes."""
    read, decline = cdr.read, cdr.Decline

    def on_raw(data) -> None:
        try:
            msg = read(data, msgtype)
        except decline:
            msg = deserialize_message(data, msg_type)
        callback(msg)

    return on_raw


def matched_subs(publisher, at_least: int) -> Callable[[], bool]:
    """Check: ``publisher`` has at least ``at_least`` matched subscriptions."""
    return lambda: publisher.get_subscription_count() >= at_least


def matched_pubs(subscription, at_least: int) -> Callable[[], bool]:
    """Check: ``subscription`` has at least ``at_least`` matched publishers."""
    return lambda: subscription.get_publisher_count() >= at_least


# ----------------------------------------------------------------------------- main


def make_executor(kind: Optional[str] = None, context=None):
    """``EventsExecutor`` (default; measured fastest) or ``SingleThreadedExecutor``.

    ``kind`` defaults to ``$IBEV_EXECUTOR`` or ``events``. MultiThreadedExecutor is not
    offered: it stalls the lock-step loop on this stack.
    """
    kind = kind or os.environ.get("IBEV_EXECUTOR", "events")
    check_choice("IBEV_EXECUTOR", kind, EXECUTORS)
    if kind == "events":
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    return SingleThreadedExecutor(context=context)


def default_environment() -> None:
    """LOCALHOST discovery unless the caller chose otherwise (the scripts' default)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def spin_nodes(nodes: Sequence[IbevNode], executor, timeout_s: Optional[float] = None) -> bool:
    """Spin ``nodes`` on ``executor`` until all are done (or the context shuts down).

    Returns True when every node is done, False on ``timeout_s``.
    """
    all_done = Future()

    def check(_=None):
        if all(n.done.done() for n in nodes) and not all_done.done():
            all_done.set_result(True)

    for n in nodes:
        n.done.add_done_callback(check)
    check()
    # spin in slices: EventsExecutor does not return on a signal-driven shutdown by itself
    t_end = None if timeout_s is None else time.monotonic() + float(timeout_s)
    context = nodes[0].context if nodes else None
    while not all_done.done():
        if context is not None and not context.ok():
            raise ExternalShutdownException()
        left = 0.25 if t_end is None else min(0.25, t_end - time.monotonic())
        if left <= 0:
            break
        executor.spin_until_future_complete(all_done, timeout_sec=left)
    return all_done.done()


def flush_publishers(node: Node, timeout_s: float = 2.0,
                     deadline_s: Optional[float] = None) -> bool:
    """Wait until every reliable publisher's messages are acknowledged (before exiting).

    One deadline for all publishers: ``deadline_s`` (a ``time.monotonic()`` value; share
    it between the nodes of a process) or ``timeout_s`` from now. A dead reader (a killed
    subscriber whose liveliness has not expired) holds each wait until the deadline, so
    the exit is delayed by at most ``timeout_s`` in all, not per publisher.

    Returns
    -------
    bool
        True if every reliable publisher was acknowledged in time.
    """
    from rclpy.duration import Duration
    if deadline_s is None:
        deadline_s = time.monotonic() + float(timeout_s)
    acked = True
    for pub in list(node.publishers):
        try:
            if pub.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = max(0.0, deadline_s - time.monotonic())
            # 0 s left still checks once (returns at once if everything is acknowledged)
            acked = bool(pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))) and acked
        except Exception:  # noqa: BLE001 - the context may be shutting down
            acked = False
    return acked


def run_nodes(factories: Sequence[Callable[[], IbevNode]], args: Optional[List[str]] = None,
              executor_kind: Optional[str] = None, process: bool = False,
              final_status: Optional[Callable[[int], int]] = None,
              exit_process: bool = False) -> int:
    """Create the nodes, spin them on one executor until done, shut down cleanly.

    Parameters
    ----------
    exit_process : bool
        With ``process``: end the process with ``_exit(status)`` right after the teardown
        instead of returning (:func:`_bounded_teardown`; the node mains, which have nothing
        to do after this call).
    process : bool
        True in a node process (the console scripts): the teardown is bounded by
        :data:`TEARDOWN_TIMEOUT_S`, after which the process ends with its status anyway
        (:func:`_exit_timer`). Fast DDS 2.14 can deadlock destroying a participant while
        discovery callbacks run (measured here: an energy monitor spinning for minutes in
        ``DomainParticipant::set_listener`` after its run was complete, four vehicles
        ending at once in one domain); everything the run produced is written by then.
    final_status : callable, optional
        Maps the status to the process's exit status before the teardown (the plant's
        watchdog status), so that a bounded teardown exits with it too.

    Returns
    -------
    int
        0 success (or stopped by SIGINT/SIGTERM), 1 a node failed, 2 a parameter error.
    """
    default_environment()
    rclpy.init(args=args)  # installs SIGINT and SIGTERM handlers that shut the context down
    nodes: List[IbevNode] = []
    executor = None
    stopped = False
    try:
        try:
            for factory in factories:
                _BUILDING.clear()
                nodes.append(factory())
            _BUILDING.clear()
            executor = make_executor(executor_kind)
        except (KeyboardInterrupt, ExternalShutdownException):
            raise
        except Exception as exc:  # noqa: BLE001 - sorted into configuration errors and bugs
            building = _BUILDING[0]() if _BUILDING else None
            _BUILDING.clear()
            message = construction_error(exc)
            if message is None:
                raise  # a bug: the traceback, exit 1
            print(f"[ibev] parameter error: {message}", file=sys.stderr)
            _teardown(nodes + ([building] if building is not None and building not in nodes
                               else []), executor)
            return 2
        for n in nodes:
            executor.add_node(n)
        spin_nodes(nodes, executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        stopped = True  # a signal (at any point): stop cleanly
    except _RCLError:
        if _context_ok(rclpy.get_default_context()):
            raise  # a genuine rcl error
        stopped = True  # the executor hit the context a signal had just shut down
    rc = 1 if any(n.failure is not None for n in nodes) else 0
    if not stopped:
        deadline = time.monotonic() + FLUSH_TIMEOUT_S  # one deadline for the whole process
        try:
            for n in nodes:
                flush_publishers(n, deadline_s=deadline)
        except KeyboardInterrupt:
            pass  # SIGINT while flushing: the nodes were done, stop now
    print_input_summaries(nodes)
    if final_status is not None:
        rc = final_status(rc)
    if process:
        _bounded_teardown(nodes, executor, rc, exit_process=exit_process)
    else:
        _teardown(nodes, executor)
    return rc


#: Seconds a node process's rclpy teardown may take before the process ends without it.
TEARDOWN_TIMEOUT_S = 15.0


class _SigEvent(ctypes.Structure):
    """glibc's ``struct sigevent`` on 64-bit Linux (64 bytes)."""
    _fields_ = [("sigev_value", ctypes.c_long), ("sigev_signo", ctypes.c_int),
                ("sigev_notify", ctypes.c_int), ("function", ctypes.c_void_p),
                ("attribute", ctypes.c_void_p), ("_pad", ctypes.c_char * 32)]


class _ITimerSpec(ctypes.Structure):
    _fields_ = [("interval_s", ctypes.c_long), ("interval_ns", ctypes.c_long),
                ("value_s", ctypes.c_long), ("value_ns", ctypes.c_long)]


def _exit_timer(status: int, timeout_s: float) -> Optional[Callable[[], None]]:
    """Arm a one-shot POSIX timer that calls ``_exit(status)`` in a thread of its own.

    Native (``timer_create`` with ``SIGEV_THREAD``): it fires even while the main thread
    is stuck in C++ holding the GIL, where no Python watchdog could run. Returns the
    function that disarms it, or None where the timer cannot be armed (then the teardown
    is simply unbounded, as before).
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if ctypes.sizeof(_SigEvent) != 64 or ctypes.sizeof(ctypes.c_void_p) != 8:
            return None
        sev = _SigEvent(int(status), 0, 2,  # SIGEV_THREAD
                        ctypes.cast(libc._exit, ctypes.c_void_p).value, None)
        timer = ctypes.c_void_p()
        if libc.timer_create(1, ctypes.byref(sev), ctypes.byref(timer)) != 0:  # MONOTONIC
            return None
        whole = int(timeout_s)
        spec = _ITimerSpec(0, 0, whole, int((timeout_s - whole) * 1e9))
        if libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
            libc.timer_delete(timer)
            return None
    except (AttributeError, OSError, TypeError):
        return None
    return lambda: libc.timer_delete(timer)


def _bounded_teardown(nodes: Sequence[Node], executor, status: int,
                      exit_process: bool = False) -> None:
    """:func:`_teardown`, ended with ``_exit(status)`` after :data:`TEARDOWN_TIMEOUT_S`
    (with the threads' tracebacks on stderr a second before, to say where it hung).

    With ``exit_process`` the process ends here with ``_exit(status)`` after the teardown
    as well: the EventsExecutor's C++ destructor, which would run when the executor is
    released, aborts the process ("Destroying callback manager with callbacks remaining",
    SIGABRT) when a signal cut the start-up short; nothing is left that the OS does not
    release. For callers with nothing to do after :func:`run_nodes` (the node mains).
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()  # _exit does not flush
    disarm = _exit_timer(status, TEARDOWN_TIMEOUT_S)
    if disarm is not None:
        faulthandler.dump_traceback_later(TEARDOWN_TIMEOUT_S - 1.0, exit=False)
    try:
        _teardown(nodes, executor)
    finally:
        if disarm is not None:
            disarm()
            faulthandler.cancel_dump_traceback_later()
    if exit_process:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        os._exit(status)


def construction_error(exc: BaseException) -> Optional[str]:
    """The one-line parameter error of ``exc`` raised while building a node, else None.

    Configuration errors: ``ValueError`` (a bad parameter; :class:`ConfigError`, which
    every file-reading node raises through :meth:`IbevNode.config_file` and which names
    node, parameter and file, and ``json.JSONDecodeError`` included), ``OSError`` (a file
    that cannot be read) and ``yaml.YAMLError`` (a file that is not YAML). Anything else
    (None) is a bug and keeps its traceback.
    """
    yaml = sys.modules.get("yaml")
    if isinstance(exc, (OSError, json.JSONDecodeError)) or (
            yaml is not None and isinstance(exc, getattr(yaml, "YAMLError", ()))):
        return describe_file_error(exc)
    return str(exc) if isinstance(exc, ValueError) else None  # a bad value, or a bug


def print_input_summaries(nodes: Sequence[Node], stream=None) -> int:
    """Print one ``IBEV_INPUTS {json}`` line per node that has an input summary (flushed).

    Returns the number of lines printed. Errors of one node (e.g. a dead context) skip it.
    """
    stream = sys.stdout if stream is None else stream
    printed = 0
    for n in nodes:
        try:
            summary = n.input_summary() if hasattr(n, "input_summary") else None
            if summary is None:
                continue
            stream.write(INPUTS_PREFIX + json.dumps(summary, sort_keys=False) + "\n")
            stream.flush()
            printed += 1
        except (Exception, KeyboardInterrupt):  # noqa: BLE001 - never block the teardown
            pass
    return printed


def _teardown(nodes: Sequence[Node], executor) -> None:
    """Destroy nodes and executor and shut rclpy down, tolerating a dead context."""
    if executor is not None:
        try:
            executor.shutdown()
        except (Exception, KeyboardInterrupt):  # noqa: BLE001 - context may already be gone
            pass
    for n in nodes:
        try:
            n.destroy_node()
        except (Exception, KeyboardInterrupt):  # noqa: BLE001
            pass
    rclpy.try_shutdown()


def node_main(factory: Callable[[], IbevNode]) -> Callable[[Optional[List[str]]], None]:
    """The standard ``main(args=None)`` of a one-node process built by ``factory``."""
    def main(args: Optional[List[str]] = None) -> None:
        sys.exit(run_nodes([factory], args=args if args is not None else sys.argv,
                           process=True, exit_process=True))
    return main


def remaining_args(argv: Iterable[str]) -> List[str]:
    """Arguments before ``--ros-args`` (the node's own CLI, if any)."""
    out = []
    for a in argv:
        if a == "--ros-args":
            break
        out.append(a)
    return out
