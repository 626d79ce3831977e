"""``composed``: every node of a run in one process on one executor, and the run planner.

Two uses (the ``composed`` console script):

``composed plan --model M --cycle C ... [--plant sim|external] --linear-model FILE --out DIR``
    :func:`plan`: resolve the scenario as the offline runner does and validate every node's
    parameters (``--defaults``, then ``--params``, then the run's own values, each node's
    dataclass) before any node starts; write ``DIR/params.yaml`` and print the shell
    assignments (``NODES=...``) for ``scripts/run_cycle.sh``. Errors name the file (and
    line), node, parameter, value and what is accepted; exit 2. In-process users (tests)
    take the :class:`RunPlan` and :func:`build_nodes`.

``composed [--nodes profile,plant,estimator,controller,energy_monitor] --ros-args ...``
    Build those nodes in this process (parameters from the ``--params-file`` given to ROS)
    and spin them on one ``rclpy.experimental.EventsExecutor`` until the cycle ends
    (MultiThreadedExecutor stalls the lock-step loop; it is not offered).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import shlex
import sys
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

from ibev_msgs_py import catalogue, contract, provenance
from ibev_msgs_py.errors import ConfigError

NODE_ORDER = ("energy_monitor", "profile", "controller", "estimator", "plant")
ESTIMATORS = catalogue.RUN_ESTIMATORS
CONTROLLERS = catalogue.CONTROLLERS
MODES = ("processes", "composed")
#: Where the plant's topics come from: the simulated plant, or a vehicle driver.
PLANT_SOURCES = ("sim", "external")
#: The plant's flow-control window (``ack_window_steps``) in sim runs with the energy
#: monitor: half the loop QoS depth, so a reader history never holds more than half full.
ACK_WINDOW_STEPS = contract.LOOP_QOS.depth // 2

#: Topics each node subscribes to (sim mode), per estimator and controller choice. Used to count the matched
#: subscribers a publisher waits for: the plant must not publish step 0 before everybody
#: listens. The energy monitor subscribes to every loop topic and the end.
MONITOR_TOPICS = tuple(t.name for t in contract.loop_topics()) + (contract.PROFILE_END,)


def subscribes(node: str, estimator: str, time_mode: str = "sim",
               controller: str = catalogue.DEFAULT_CONTROLLER) -> Sequence[str]:
    """Contract topics ``node`` subscribes to in a run with ``estimator`` and ``controller``.

    The applied-input estimators (``catalogue.APPLIED_INPUT_ESTIMATORS``: ``kalman``,
    ``kalman_im``) read ``plant/motor`` instead of ``control/command``; the applied-input
    laws (``APPLIED_INPUT_CONTROLLERS``: ``lqi``, ``lqi_ff``) read ``plant/motor`` too.
    """
    if node == "energy_monitor":
        return MONITOR_TOPICS
    if node == "profile":
        if time_mode == "sim":
            return (contract.CLOCK,)
        return (contract.JOINT_STATES, contract.VEHICLE_SPEED)  # the first until the start
    if node == "plant":
        return (contract.COMMAND, contract.PROFILE_END)
    if node == "estimator":
        inp = (contract.MOTOR if estimator in catalogue.APPLIED_INPUT_ESTIMATORS
               else contract.COMMAND)
        return (contract.JOINT_STATES, inp, contract.PROFILE_END, contract.PLANT_STATE)
    if node == "controller":
        state = contract.PLANT_STATE if estimator == "none" else contract.ESTIMATE
        extra = ((contract.MOTOR,) if controller in catalogue.APPLIED_INPUT_CONTROLLERS
                 else ())
        return (state, contract.SPEED_REFERENCE, contract.PROFILE_END) + extra
    raise ValueError(f"node: {node!r} is not accepted; accepted: {', '.join(NODE_ORDER)}")


def _awaited(started: Sequence[str], time_mode: str, has_grade: bool) -> List[str]:
    """Sim: the loop topics the started nodes publish, whose writers the energy monitor
    matches before it offers ``energy/ack`` (and so before the plant starts)."""
    if time_mode != "sim":
        return []
    out = []
    for t in contract.loop_topics():
        if t.name == contract.GRADE_REFERENCE and not has_grade:
            continue
        if t.publisher.split()[0] in started:
            out.append(t.name)
    return out


def nodes_for(estimator: str, monitor: bool = True) -> List[str]:
    nodes = [n for n in NODE_ORDER if not (n == "estimator" and estimator == "none")]
    return [n for n in nodes if monitor or n != "energy_monitor"]


def subscriber_count(topic: str, nodes: Sequence[str], estimator: str,
                     time_mode: str = "sim", controller: str = catalogue.DEFAULT_CONTROLLER) -> int:
    return sum(topic in subscribes(n, estimator, time_mode, controller) for n in nodes)


def _load_yaml(path: Path, what: str = "YAML file") -> Dict:
    """Parse ``path``; a malformed file raises :class:`ConfigError` naming file and line."""
    import yaml
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{what} {str(path)!r}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{what} {str(path)!r}: cannot be read ({exc})") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        def at(mark):
            return f"line {mark.line + 1}, column {mark.column + 1}"
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        msg = f"{what} {path}: malformed YAML at {at(mark) if mark else '?'}: {problem}"
        context, cmark = getattr(exc, "context", None), getattr(exc, "context_mark", None)
        if context and cmark is not None:
            msg += f" ({context} at {at(cmark)})"
        raise ConfigError(msg + "; accepted: a YAML mapping") from None
    if doc is None:
        return {}
    if not isinstance(doc, dict):
        raise ConfigError(f"{what} {path}: top level is a {type(doc).__name__}; accepted: a "
                          "mapping of '/**/<node>: {ros__parameters: {...}}' blocks")
    return doc


def node_params_classes() -> Dict[str, type]:
    """The parameter dataclass of every node (their ``__post_init__`` validates)."""
    from ibev_controller.node import ControllerNodeParams
    from ibev_energy.monitor.monitor_node import MonitorNodeParams
    from ibev_estimator.node import EstimatorNodeParams
    from ibev_plant.node import PlantNodeParams
    from ibev_profiles.node import ProfileParams
    return {"profile": ProfileParams, "plant": PlantNodeParams,
            "estimator": EstimatorNodeParams, "controller": ControllerNodeParams,
            "energy_monitor": MonitorNodeParams}


def _kind(default) -> str:
    if isinstance(default, bool):
        return "bool"
    if isinstance(default, int):
        return "integer"
    if isinstance(default, float):
        return "number"
    return "string"


def _coerce(where: str, default, value):
    """``value`` as the ROS parameter type of ``default`` (ints are accepted for doubles)."""
    kind = _kind(default)
    ok = {"bool": isinstance(value, bool),
          "integer": isinstance(value, int) and not isinstance(value, bool),
          "number": isinstance(value, (int, float)) and not isinstance(value, bool),
          "string": isinstance(value, str)}[kind]
    if not ok:
        article = "an" if kind[0] in "aeiou" else "a"
        raise ConfigError(f"{where}: {value!r} is a {type(value).__name__}; accepted: "
                          f"{article} {kind}")
    return float(value) if kind == "number" else value


def node_blocks(doc: Dict, source: str, classes: Dict[str, type],
                reserved: Optional[Dict[str, Sequence[str]]] = None) -> Dict[str, Dict]:
    """Check a ``ros__parameters`` document; return ``{node: {parameter: value}}``.

    Keys are ``/**/<node>`` (any namespace) or ``<node>``; every parameter must be a field
    of the node's dataclass, have its type and not be one of ``reserved[node]`` (values the
    planner derives from the run's options).
    """
    out: Dict[str, Dict] = {}
    accepted_keys = ", ".join(_node_key(n) for n in classes)
    for key, block in doc.items():
        name = key[len("/**/"):] if isinstance(key, str) and key.startswith("/**/") else key
        if name not in classes:
            raise ConfigError(f"{source}: node key {key!r} is not accepted; accepted: "
                              f"{accepted_keys} (or the bare node name)")
        if not isinstance(block, dict) or set(block) != {"ros__parameters"} \
                or not isinstance(block["ros__parameters"], (dict, type(None))):
            raise ConfigError(f"{source}: {key}: {block!r} is not accepted; accepted: "
                              "{ros__parameters: {name: value, ...}}")
        fields = {f.name: f.default for f in dataclasses.fields(classes[name])}
        taken = set((reserved or {}).get(name, ()))
        values = {}
        for pname, value in (block["ros__parameters"] or {}).items():
            where = f"{source}: {name}.{pname}"
            if pname not in fields:
                raise ConfigError(f"{where}: unknown parameter; accepted: "
                                  f"{', '.join(f for f in fields if f not in taken)}")
            if pname in taken:
                raise ConfigError(f"{where}: set by run_cycle.sh from its options and the "
                                  "scenario, not accepted here; accepted: "
                                  f"{', '.join(f for f in fields if f not in taken)}")
            values[pname] = _coerce(where, fields[pname], value)
        out.setdefault(name, {}).update(values)
    return out


def validate_node_params(name: str, values: Dict, classes: Dict[str, type]):
    """Build node ``name``'s parameter dataclass from ``values`` (its validation runs)."""
    try:
        return classes[name](**values)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"node {name}: {exc}") from None


def check_vehicle_params(path: str):
    """Load and validate the plant's vehicle parameter file (``params_path``)."""
    from ibev_plant.params import params_from_dict
    doc = _load_yaml(Path(path), "plant.params_path")
    try:
        return params_from_dict(doc)
    except (ValueError, TypeError) as exc:
        raise ConfigError(f"plant.params_path {path}: {exc}") from None


def _node_key(name: str) -> str:
    # "/**/name" matches the node in any namespace (-r __ns:=/car1)
    return f"/**/{name}"


@dataclasses.dataclass(frozen=True)
class RunPlan:
    """A validated run: the nodes to start and every planned node's ROS parameters.

    Attributes
    ----------
    nodes : tuple of str
        The nodes to start, in :data:`NODE_ORDER` (without the plant when a vehicle driver
        takes its place).
    params : dict
        ``{node: {parameter: value}}`` of every planned node (the plant's too when it is
        external: the design model is linearized on its vehicle), each validated by the
        node's parameter dataclass.
    n_steps : int
        Steps of the cycle.
    vehicle : str
        The plant's vehicle parameter file (empty: the plant model's default set).
    design_model, plant_model : str
        The models the scenario resolves to.
    duration_s : float
        Simulated time of the cycle (exact ns, one rounding).
    """

    nodes: Tuple[str, ...]
    params: Mapping[str, Mapping[str, object]]
    n_steps: int
    vehicle: str
    design_model: str
    plant_model: str
    duration_s: float

    def facts(self) -> Dict[str, object]:
        """The shell assignments ``scripts/run_cycle.sh`` evaluates."""
        return {"NODES": ",".join(self.nodes), "N_STEPS": self.n_steps,
                "VEHICLE": self.vehicle, "DESIGN_MODEL": self.design_model,
                "PLANT_MODEL": self.plant_model, "DURATION_S": self.duration_s}

    def yaml_doc(self) -> Dict[str, Dict]:
        """The ROS parameter file: one ``/**/<node>`` block per planned node."""
        return {_node_key(name): {"ros__parameters": dict(block)}
                for name, block in self.params.items()}

    def write(self, out: Path) -> Path:
        """Write :meth:`yaml_doc` to ``out/params.yaml``; return its path."""
        import yaml
        path = Path(out) / "params.yaml"
        path.write_text(yaml.safe_dump(self.yaml_doc(), sort_keys=False))
        return path


def build_nodes(run: RunPlan, names: Optional[Sequence[str]] = None,
                overrides: Optional[Mapping[str, Mapping[str, object]]] = None,
                **node_kwargs) -> Dict[str, object]:
    """Construct the nodes of ``run`` (all of ``run.nodes``, or ``names``) from its parameters.

    ``overrides`` ``{node: {parameter: value}}`` are applied over the plan's values (tests);
    ``node_kwargs`` go to every node (``context``, ``namespace``). If one node cannot be
    built, those built before it are destroyed and the error is raised.
    """
    classes = node_params_classes()
    names = list(run.nodes if names is None else names)
    ctors = dict(zip(names, factories(names)))
    built: Dict[str, object] = {}
    try:
        for name in names:
            block = {**run.params[name], **(overrides or {}).get(name, {})}
            built[name] = ctors[name](params=classes[name](**block), **node_kwargs)
    except BaseException:
        for node in built.values():
            node.destroy_node()
        raise
    return built


def plan(model: str, cycle: str, estimator: str, rate_hz: float, noise: bool, seed: int,
         linear_model: Path, out: Path, defaults: Optional[Path] = None,
         time_mode: str = "sim", monitor: bool = True,
         overrides: Optional[Path] = None,
         controller: str = catalogue.DEFAULT_CONTROLLER,
         plant_source: str = "sim") -> RunPlan:
    """Validate a run's configuration and return it as a :class:`RunPlan`.

    Parameters
    ----------
    model, cycle, estimator, rate_hz, noise, seed, controller
        The scenario (as ``ibev-sim``).
    linear_model : Path
        The design model's ``ibev-linearize --json`` file. When it does not exist, the plan
        writes it: the design model linearized on the run's vehicle (the plant's
        ``params_path`` from ``overrides``/``defaults``, else the default set), so plant,
        design and the controller's current limit use one parameter set.
    out : Path
        Run directory (created; the monitor's ``run_dir``).
    defaults : Path, optional
        Node parameters that do not depend on the scenario (``config/run_defaults.yaml``).
    time_mode : str
        ``sim`` or ``realtime``.
    monitor : bool
        Include the energy monitor.
    overrides : Path, optional
        The user's node parameters (``run_cycle.sh --params``), same form, merged over
        ``defaults``; the values the planner derives from the options are not accepted.
    plant_source : str
        ``sim`` (the simulated plant) or ``external`` (a vehicle driver takes its place: the
        plant's parameters are still planned, for the design model, but ``NODES`` and the
        monitor's awaited input counters leave it out).

    Raises
    ------
    ConfigError
        A malformed file (names file and line), an unknown node or parameter, a wrong type,
        a value out of range (the node's dataclass validation) or a bad vehicle file.

    Notes
    -----
    With the energy monitor in a ``sim`` run the plant gets flow control,
    ``ack_window_steps`` = :data:`ACK_WINDOW_STEPS` (the monitor's ``ack_period_steps``
    must not exceed it); without the monitor, or in ``realtime``, it is 0 (off).
    """
    from ibev_energy.offline.runner import Scenario
    from ibev_plant.models import default_params_for
    from ibev_msgs_py.linear_model import LinearModel
    from ibev_profiles.cycles import load_cycle
    from ibev_profiles.reference import Reference

    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator: {estimator!r} is not accepted; accepted: "
                         f"{', '.join(ESTIMATORS)}")
    catalogue.accepted("controller", controller, CONTROLLERS)
    catalogue.accepted("plant_source", plant_source, PLANT_SOURCES)
    sc = Scenario(model=model, cycle=cycle, estimator=estimator, controller=controller,
                  noise=noise, seed=seed, rate_hz=rate_hz)
    design_model, plant_model = sc.resolved()
    dt_ns = contract.dt_ns_from_rate(rate_hz)
    cyc = load_cycle(cycle)
    ref = Reference(cyc, dt_ns * 1e-9, grade=sc.grade_frac)
    has_grade = getattr(cyc, "grade_frac", None) is not None
    nodes = nodes_for(estimator, monitor)
    started = [n for n in nodes if not (n == "plant" and plant_source == "external")]

    def count(topic):
        return subscriber_count(topic, nodes, estimator, time_mode, controller)

    expect = {t: count(t) for t in (contract.CLOCK, contract.JOINT_STATES, contract.BATTERY,
                                    contract.MOTOR, contract.VEHICLE_SPEED,
                                    contract.PLANT_STATE, contract.PLANT_ENERGY)}
    common = {"rate_hz": float(rate_hz), "time_mode": time_mode}
    lin_path = str(Path(linear_model).resolve())
    params: Dict[str, Dict] = {
        "profile": dict(common, cycle=cycle, publish_grade=has_grade,
                        expected_subscribers=count(contract.SPEED_REFERENCE),
                        expected_end_subscribers=count(contract.PROFILE_END)),
        "plant": dict(common, model=plant_model, chemistry="auto",
                      noise=bool(noise), r_vv=float(sc.r_vv), seed=int(seed),
                      use_grade=has_grade, state_labels="",  # the design labels, below
                      expect=",".join(f"{t}={c}" for t, c in expect.items()),
                      # flow control: the monitor is outside the lock-step ring
                      ack_window_steps=(ACK_WINDOW_STEPS if monitor and time_mode == "sim"
                                        else 0)),
        "controller": dict(common, linear_model_path=lin_path, model=design_model,
                           controller=sc.controller,
                           i_max_a=math.nan,  # the vehicle's drive current limit, below
                           state_topic=(contract.PLANT_STATE if estimator == "none"
                                        else contract.ESTIMATE),
                           expected_subscribers=count(contract.COMMAND)),
        "energy_monitor": dict(common, run_dir=str(Path(out).resolve()), model=model,
                               design_model=design_model, plant=plant_model,
                               cycle=cycle, estimator=estimator, controller=sc.controller,
                               noise=bool(noise), seed=int(seed),
                               input_nodes=",".join(n for n in started
                                                    if n != "energy_monitor"),
                               await_publishers=",".join(_awaited(started, time_mode,
                                                                  has_grade))),
    }
    if estimator != "none":
        params["estimator"] = dict(common, kind=estimator, linear_model_path=lin_path,
                                   model=design_model, r_ww=float(sc.r_ww),
                                   r_vv=float(sc.r_vv),
                                   expected_subscribers=count(contract.ESTIMATE))
    # the drive's voltage ratio of the applied duty (placeholders: set from the vehicle below)
    if controller in catalogue.APPLIED_INPUT_CONTROLLERS:
        params["controller"]["k_c"] = math.nan
    if estimator in catalogue.APPLIED_INPUT_ESTIMATORS:
        params["estimator"]["k_c"] = math.nan
    if not monitor:
        params.pop("energy_monitor")
    # defaults (config/run_defaults.yaml), then the user's --params, then the run's values;
    # every node's parameters validated by its dataclass before any node starts
    classes = node_params_classes()
    reserved = {name: tuple(block) for name, block in params.items()}
    merged: Dict[str, Dict] = {}
    if defaults is not None and Path(defaults).exists():
        for name, block in node_blocks(_load_yaml(Path(defaults), "defaults file"),
                                       f"defaults file {defaults}", classes, reserved).items():
            merged.setdefault(name, {}).update(block)
    if overrides is not None:
        for name, block in node_blocks(_load_yaml(Path(overrides), "--params file"),
                                       f"--params file {overrides}", classes,
                                       reserved).items():
            merged.setdefault(name, {}).update(block)
    vehicle = merged.get("plant", {}).get("params_path", "")
    if vehicle:
        # a relative path would depend on each node's working directory: make it absolute
        merged["plant"]["params_path"] = str(Path(vehicle).resolve())
    vehicle_params = (check_vehicle_params(merged["plant"]["params_path"]) if vehicle
                      else None)
    if not Path(linear_model).exists():
        from ibev_plant.linearize import linearize
        Path(linear_model).parent.mkdir(parents=True, exist_ok=True)
        linearize(design_model, vehicle_params).save(linear_model)
    lin = LinearModel.load(linear_model)
    params["plant"]["state_labels"] = ",".join(lin.state_names)
    # the runner's anti-windup (and lqi_ff's feedforward limit): the plant's drive current
    # limit; the applied duty V_m / (K_c V_b): the plant's drive voltage ratio
    motor = (vehicle_params or default_params_for(plant_model)).motor
    params["controller"]["i_max_a"] = float(motor.i_max_a)
    if controller in catalogue.APPLIED_INPUT_CONTROLLERS:
        params["controller"]["k_c"] = float(motor.k_c)
        if math.isfinite(motor.p_max_w):  # the governor's power limit (lqi_ff)
            params["controller"]["p_max_w"] = float(motor.p_max_w)
            params["controller"]["k_e_vs_per_rad"] = float(motor.k_e_vs_per_rad)
    if estimator in catalogue.APPLIED_INPUT_ESTIMATORS:
        params["estimator"]["k_c"] = float(motor.k_c)
    if monitor:
        if vehicle:  # the drive-quality ratings use the road load of the plant's vehicle
            params["energy_monitor"]["vehicle_path"] = merged["plant"]["params_path"]
        params["energy_monitor"].update(_provenance_params(
            nodes, merged, params, vehicle_params or default_params_for(plant_model), lin))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)  # before the monitor's check that run_dir exists
    resolved: Dict[str, Dict] = {}
    built = {}
    for name in nodes:
        p = dict(merged.get(name, {}))
        p.update(params[name])
        built[name] = validate_node_params(name, p, classes)
        resolved[name] = p
    window = built["plant"].ack_window_steps
    if window and built["energy_monitor"].ack_period_steps > window:
        raise ConfigError(f"node energy_monitor: ack_period_steps "
                          f"{built['energy_monitor'].ack_period_steps} exceeds the plant's "
                          f"flow-control window ack_window_steps {window}; accepted: 1 to "
                          f"{window}")
    return RunPlan(nodes=tuple(started), params=resolved, n_steps=int(ref.n_steps),
                   vehicle=merged.get("plant", {}).get("params_path", ""),
                   design_model=design_model, plant_model=plant_model,
                   duration_s=int(ref.n_steps) * dt_ns / 1e9)  # exact ns, one rounding


def _provenance_params(nodes, merged, params, vehicle, lin) -> Dict[str, str]:
    """The monitor's provenance parameters: this process's code and package versions and the
    hash of every node's resolved parameters, the vehicle and the linear model (the run
    directory left out: where a run is written does not change its result)."""
    resolved = {name: {k: v for k, v in {**merged.get(name, {}), **params[name]}.items()
                       if k != "run_dir"} for name in nodes}
    resolved.update(vehicle=vehicle, linear_model=lin)
    pf = provenance.report_fields(resolved)
    return {"code_commit": pf["code_commit"],
            "code_dirty": {True: "true", False: "false"}.get(pf["code_dirty"], ""),
            "package_versions": pf["package_versions"], "params_sha256": pf["params_sha256"]}


def _plan_main(argv: Sequence[str]) -> int:
    ap = argparse.ArgumentParser(prog="composed plan",
                                 description="write the ROS parameters of one run")
    ap.add_argument("--model", default="IMK-1")
    ap.add_argument("--cycle", default="flat")
    ap.add_argument("--estimator", default=catalogue.DEFAULT_ESTIMATOR, choices=ESTIMATORS)
    ap.add_argument("--controller", default=catalogue.DEFAULT_CONTROLLER, choices=CONTROLLERS)
    ap.add_argument("--rate-hz", type=float, default=100.0)
    ap.add_argument("--noise", action="store_true")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--time-mode", default="sim", choices=("sim", "realtime"))
    ap.add_argument("--linear-model", required=True, type=Path)
    ap.add_argument("--defaults", type=Path, default=None,
                    help="node parameters that do not depend on the scenario")
    ap.add_argument("--params", type=Path, default=None, metavar="FILE",
                    help="node parameter overrides ('/**/<node>: {ros__parameters: ...}'), "
                         "merged over --defaults")
    ap.add_argument("--no-monitor", action="store_true")
    ap.add_argument("--plant", default="sim", choices=PLANT_SOURCES,
                    help="external: a vehicle driver takes the plant's place (NODES without it)")
    ap.add_argument("--out", required=True, type=Path)
    a = ap.parse_args(argv)
    try:
        run = plan(a.model, a.cycle, a.estimator, a.rate_hz, a.noise, a.seed,
                   a.linear_model, a.out, a.defaults, a.time_mode, not a.no_monitor,
                   overrides=a.params, controller=a.controller, plant_source=a.plant)
        run.write(a.out)
    except (ValueError, TypeError, KeyError, OSError) as exc:
        # ConfigError and the cores' ValueError name the item; no traceback for bad input
        msg = exc.args[0] if exc.args and isinstance(exc.args[0], str) else str(exc)
        if isinstance(exc, OSError) and exc.filename:
            msg = f"{exc.filename}: {exc.strerror}"
        print(f"composed plan: error: {msg}", file=sys.stderr)
        return 2
    for k, v in run.facts().items():
        print(f"{k}={shlex.quote(str(v))}")
    return 0


def factories(names: Sequence[str]):
    """Node constructors by name (imports each package only when its node runs)."""
    out = []
    for name in names:
        if name == "profile":
            from ibev_profiles.node import ProfileNode as cls
        elif name == "plant":
            from ibev_plant.node import PlantNode as cls
        elif name == "estimator":
            from ibev_estimator.node import EstimatorNode as cls
        elif name == "controller":
            from ibev_controller.node import ControllerNode as cls
        elif name == "energy_monitor":
            from ibev_energy.monitor.monitor_node import EnergyMonitor as cls
        else:
            raise ValueError(f"--nodes: {name!r} is not accepted; accepted: "
                             f"{', '.join(NODE_ORDER)}")
        out.append(cls)
    return out


def main(args: Optional[List[str]] = None) -> None:
    argv = list(sys.argv if args is None else args)
    own, ros = argv[1:], []
    if "--ros-args" in own:
        i = own.index("--ros-args")
        own, ros = own[:i], own[i:]
    if own and own[0] == "plan":
        sys.exit(_plan_main(own[1:]))
    ap = argparse.ArgumentParser(prog="composed",
                                 description="run ibev nodes in one process on one executor")
    ap.add_argument("--nodes", default=",".join(NODE_ORDER),
                    help=f"comma-separated subset of {', '.join(NODE_ORDER)}")
    a = ap.parse_args(own)
    names = [n.strip() for n in a.nodes.split(",") if n.strip()]
    from ibev_msgs_py.ros import run_nodes
    try:
        facs = factories(names)
    except ValueError as exc:
        print(f"composed: error: {exc}", file=sys.stderr)
        sys.exit(2)
    sys.exit(run_nodes(facs, args=[argv[0]] + ros, executor_kind="events", process=True,
                       exit_process=True))


if __name__ == "__main__":
    main()
