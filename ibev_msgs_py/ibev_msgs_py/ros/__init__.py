"""The ROS side of ibev: the only rclpy-importing package of ``ibev_msgs_py``.

Modules, by job:

* :mod:`~ibev_msgs_py.ros.params`: node parameters declared from a frozen dataclass, with
  descriptors, validated by the dataclass' ``__post_init__``;
* :mod:`~ibev_msgs_py.ros.qos`: the contract's QoS as rclpy profiles, matched-endpoint checks;
* :mod:`~ibev_msgs_py.ros.node`: :class:`IbevNode`, the base of every node (contract QoS,
  guarded callbacks, readiness wait on the steady clock, the realtime start gate,
  ``finish`` / ``fail``), and :func:`publish_start` for a driver;
* :mod:`~ibev_msgs_py.ros.run`: :func:`run_nodes` / :func:`node_main`, the standard
  ``main(args=None)`` (exit 0 on success or signal, 1 if a node failed, 2 for a parameter
  error);
* :mod:`~ibev_msgs_py.ros.teardown`: the end of a node process, bounded in time.

Configuration errors (:class:`~ibev_msgs_py.errors.ConfigError`) are rclpy-free and live in
:mod:`ibev_msgs_py.errors`. docs/ros_runtime.md describes the runtime these pieces make.
"""

from ibev_msgs_py.errors import ConfigError, describe_file_error
from ibev_msgs_py.ros.node import (LINEAR_MODEL_ACCEPTED, TIME_MODES, IbevNode,
                                   NodeFailed, publish_start, read_linear_model)
from ibev_msgs_py.ros.params import (check_choice, check_range, declare_dataclass,
                                     param, validate_fields)
from ibev_msgs_py.ros.qos import matched_pubs, matched_subs, qos_profile, topic_qos
from ibev_msgs_py.ros.run import (EXECUTORS, FLUSH_TIMEOUT_S, INPUTS_PREFIX,
                                  default_environment, flush_publishers, make_executor,
                                  node_main, print_input_summaries, remaining_args,
                                  run_nodes, spin_nodes)
from ibev_msgs_py.ros.teardown import TEARDOWN_TIMEOUT_S

__all__ = [
    "ConfigError",
    "EXECUTORS",
    "FLUSH_TIMEOUT_S",
    "INPUTS_PREFIX",
    "IbevNode",
    "LINEAR_MODEL_ACCEPTED",
    "NodeFailed",
    "TEARDOWN_TIMEOUT_S",
    "TIME_MODES",
    "check_choice",
    "check_range",
    "declare_dataclass",
    "default_environment",
    "describe_file_error",
    "flush_publishers",
    "make_executor",
    "matched_pubs",
    "matched_subs",
    "node_main",
    "param",
    "print_input_summaries",
    "publish_start",
    "qos_profile",
    "read_linear_model",
    "remaining_args",
    "run_nodes",
    "spin_nodes",
    "topic_qos",
    "validate_fields",
]
