"""The base of every ibev node (:class:`IbevNode`) and the driver's start message."""

from __future__ import annotations

import contextlib
import time
import traceback
import weakref
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from rclpy.task import Future

try:
    from rclpy._rclpy_pybind11 import RCLError as _RCLError
except ImportError:  # pragma: no cover - every rclpy of Jazzy has it
    _RCLError = RuntimeError

from ibev_msgs_py import contract, convert
from ibev_msgs_py.errors import ConfigError, _file_error_types, config_file_error
from ibev_msgs_py.linear_model import LinearModel
from ibev_msgs_py.ros.params import declare_dataclass
from ibev_msgs_py.ros.qos import topic_qos
from ibev_msgs_py.start_gate import StartGate
from ibev_msgs_py.validate import InputGuard, Rejected, decode
from ibev_msgs_py.wire import WireDecoder

#: Weak reference to the node whose constructor runs (set by ``IbevNode.__init__``, read by
#: :func:`run_nodes` to destroy a node whose construction failed).
_BUILDING: list = []

TIME_MODES = ("sim", "realtime")


class NodeFailed(RuntimeError):
    """Raised inside a callback to stop the node with an error message."""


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
        self._wire: Optional[WireDecoder] = None  # the input topics' decoder (sub_input)
        self._pub_input_counts = None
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
        self._pub_input_counts = self.pub(DiagnosticArray, contract.INPUT_COUNTS)
        return self.inputs

    def publish_input_counts(self) -> None:
        """Publish the input counters on ``run/input_counts`` (latched); :meth:`finish`
        calls it once. A node stopped by a signal sends nothing: the signal has shut its
        context down."""
        summary = self.input_summary() if self._pub_input_counts is not None else None
        if summary is None:
            return
        try:
            self._pub_input_counts.publish(convert.input_counts_to_msg(summary))
        except Exception:  # noqa: BLE001 - the context may be shutting down
            pass

    def input_summary(self) -> Optional[Dict[str, Any]]:
        """``{"node", "rejected", "rejected_total"}`` of ``self.inputs`` (None without one).

        :meth:`publish_input_counts` sends it on ``run/input_counts`` when the node finishes;
        :func:`run_nodes` also prints it as one ``IBEV_INPUTS {json}`` log line (for a human
        reader; nothing reads it back). Override to add to it.
        """
        if self.inputs is None:
            return None
        out = self.inputs.summary(self.get_fully_qualified_name())
        gate = self.start_gate
        if gate is not None and gate.dropped:
            out.setdefault("dropped", {})[f"held before {contract.PLANT_START}"] = gate.dropped
        waiting = self.waiting()
        if waiting is not None:
            out["waiting"] = waiting
        return out

    def waiting(self) -> Optional[Dict[str, Any]]:
        """Where a node that has not reached the run's end stands: the oldest step it holds
        an input of but has not answered, which inputs it has and which it waits for
        (:func:`ibev_msgs_py.validate.oldest_unanswered`). None here; the loop nodes override it."""
        return None

    def warm_up(self, what: str, steps: Callable[[], None]) -> None:
        """Run ``steps`` (a few steps of a copy of this node's core) now, before the node is
        ready: a process's first call of a compiled kernel loads it (0.2-0.3 s), which in
        the first callback of a realtime run answers the first samples up to a second late."""
        t0 = time.perf_counter()
        steps()
        # info, not debug: rclpy's logger finds its caller's module by scanning the modules
        # imported since its last call (inspect.getmodule), and the warm-up imports ~1000
        # (numba): the first info line after it took 50-130 ms, at the start of the run
        self.get_logger().info(f"{what}: warmed up in {(time.perf_counter() - t0) * 1e3:.0f} ms")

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

    def sub(self, msg_type, name: str, callback: Callable[[Any], None], raw: bool = False):
        """Subscription on contract topic ``name``; an exception in ``callback`` fails the node.

        ``raw=True``: ``callback`` gets the serialized bytes.
        """
        return self.create_subscription(msg_type, name, self.guard(self.gated(callback)),
                                        topic_qos(name), raw=raw)

    def sub_input(self, msg_type, name: str, callback: Callable[[int, Dict[str, float]], None],
                  rejected: Optional[Callable[[Rejected], None]] = None):
        """Subscription on the loop topic ``name`` whose ``callback`` gets each message
        checked, never the message itself.

        The bytes are read by this node's :class:`ibev_msgs_py.wire.WireDecoder` (the
        nodes' strict rules); those it declines are deserialized by rclpy and checked by
        :func:`ibev_msgs_py.validate.decode`, with the same result.

        Parameters
        ----------
        msg_type : rosidl message class
            The contract type of ``name``.
        name : str
            Contract (relative) topic name.
        callback : callable(stamp_ns, values)
            Gets what ``validate.decode`` returns for an accepted message.
        rejected : callable(Rejected), optional
            Gets a rejected message's :class:`~ibev_msgs_py.validate.Rejected` (its
            ``stamp_ns`` is the message's stamp); default: counted by ``self.inputs``
            (one warning per burst).
        """
        if self._wire is None:
            self._wire = WireDecoder(strict=True)
        wire = self._wire.decode
        on_rejected = rejected or (lambda rej: self.inputs.reject(name, rej))

        def on_raw(data) -> None:
            try:
                got = wire(name, data)
                if got is None:
                    got = decode(name, deserialize_message(data, msg_type))
            except Rejected as rej:
                on_rejected(rej)
                return
            callback(*got)

        return self.sub(msg_type, name, on_raw, raw=True)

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
        """Publish the input counters and mark this node done (its main loop returns)."""
        if not self.done.done():
            self.publish_input_counts()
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
