"""Exposure: discovery range, domains and what a run opens to the network.

* Every script defaults to LOCALHOST discovery and its own domain: ``run_cycle.sh``
  started with neither ``ROS_AUTOMATIC_DISCOVERY_RANGE`` nor ``ROS_DOMAIN_ID`` set hands
  its node processes (read from ``/proc/<pid>/environ``) LOCALHOST and a domain id of its
  own (200..232, held with flock); ``run_nodes`` defaults to LOCALHOST for a node started
  by hand; ``test.sh`` defaults to LOCALHOST and every ROS test sets its own domain id.
* No node parameter lets a node write outside its run directory: the monitor's
  ``bag_name`` / ``report_name`` must be plain names; every path-like parameter of every
  node is classified (read-only input, or the monitor's run directory); only the monitor
  module writes files.
* ``docs/security.md`` says how to enable SROS2 on a full ROS 2 install.
"""

import dataclasses
import os
import re
import signal
import sys
import time
from pathlib import Path

import pytest

from ibev_msgs_py import procs

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "scripts" / "run_cycle.sh"
NODES = ("profile", "plant", "estimator", "controller", "energy_monitor")

#: Every path-like node parameter and what the node does with it. A new one must be added
#: here (and be read-only, or confined to the run directory like the monitor's).
PATH_PARAMS = {
    ("profile", "cycle"): "read",                     # cycle name or CSV file
    ("plant", "params_path"): "read",                 # vehicle parameter YAML
    ("estimator", "linear_model_path"): "read",       # ibev-linearize --json
    ("controller", "linear_model_path"): "read",
    ("energy_monitor", "vehicle_path"): "read",        # the plant's vehicle YAML (road load)
    ("energy_monitor", "run_dir"): "write: the run directory itself (must exist)",
    ("energy_monitor", "bag_name"): "write: a plain name inside run_dir",
    ("energy_monitor", "report_name"): "write: a plain name inside run_dir",
    ("energy_monitor", "progress_name"): "write: a plain name inside run_dir",
}
#: Matched by the heuristics below but not paths (names); listed so that the test stays strict.
NOT_PATHS = {
    ("controller", "model"): "design model name (its description mentions the model file)",
}
PATHY_NAME = re.compile(r"(_path|_dir|_file|_name|^path|^file|^dir)$")
PATHY_TEXT = re.compile(r"\b(file|path|directory|dir|csv|yaml|json)\b", re.I)


def node_classes():
    from ibev_energy.monitor.composed import node_params_classes
    return node_params_classes()


def environ_of(pid: int) -> dict:
    raw = Path(f"/proc/{pid}/environ").read_bytes()
    return dict(item.split("=", 1) for item in raw.decode().split("\0") if "=" in item)


def node_children(ppid: int) -> dict:
    """{node name: pid} of the processes started by ``ppid`` from ``.venv/bin/<node>``."""
    out = {}
    for proc in Path("/proc").iterdir():
        if not proc.name.isdigit():
            continue
        try:
            stat = (proc / "stat").read_text()
            cmd = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) != ppid:
            continue
        for arg in cmd[:2]:
            name = Path(arg.decode(errors="replace")).name
            if name in NODES and "/.venv/bin/" in arg.decode(errors="replace"):
                out[name] = int(proc.name)
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


# ------------------------------------------------------------------ discovery and domain


@pytest.mark.ros
@pytest.mark.slow
def test_run_cycle_gives_its_nodes_localhost_and_a_domain_of_its_own(tmp_path):
    env = {k: v for k, v in os.environ.items()
           if k not in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOCALHOST_ONLY",
                        "ROS_STATIC_PEERS")}
    env["MPLBACKEND"] = "Agg"
    out = tmp_path / "run"
    # wltc3b: 180000 steps, minutes of work: the nodes are alive while this test reads them
    run = procs.Child(["bash", SCRIPT, "--cycle", "wltc3b", "--mode", "processes",
                       "--no-plots", "--out", out], env=env, log_dir=tmp_path, name="run_cycle",
                      extra_logs=[out / "run.log"])
    try:
        t_end = time.monotonic() + 300
        children = {}
        while len(children) < len(NODES) and time.monotonic() < t_end and run.running():
            children = node_children(run.pid)
            time.sleep(0.05)
        assert sorted(children) == sorted(NODES), (children, run.describe())
        envs = {name: environ_of(pid) for name, pid in children.items()}
    finally:
        run.signal(signal.SIGTERM)  # run_cycle.sh stops its nodes by PID
        try:
            run.wait(120.0)
        finally:
            run.stop()
    assert run.returncode != 0, run.describe()  # interrupted on purpose
    domains = {e.get("ROS_DOMAIN_ID") for e in envs.values()}
    assert len(domains) == 1, envs
    domain = int(domains.pop())
    assert 200 <= domain <= 232
    for name, e in envs.items():
        assert e.get("ROS_AUTOMATIC_DISCOVERY_RANGE") == "LOCALHOST", name
    log = (out / "run.log").read_text()
    assert f"ROS_DOMAIN_ID={domain}, discovery LOCALHOST" in log
    assert Path(f"/tmp/ibev-domain-{domain}.lock").exists()
    assert not [n for n, pid in children.items() if alive(pid)]  # no node left behind


def test_a_node_started_by_hand_defaults_to_localhost(ros_domain):
    code = ("import os\n"
            "from ibev_msgs_py.ros import run_nodes\n"
            "def bad():\n"
            "    raise ValueError('parameter x: stop here')\n"
            "rc = run_nodes([bad], args=['node'])\n"
            "print(rc, os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE'))\n")
    base = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    base["ROS_DOMAIN_ID"] = str(ros_domain)
    res = procs.run([sys.executable, "-c", code], 300.0, env=base)
    assert res.stdout.split() == ["2", "LOCALHOST"], res.describe()
    res = procs.run([sys.executable, "-c", code], 300.0,
                    env=dict(base, ROS_AUTOMATIC_DISCOVERY_RANGE="SUBNET"))
    assert res.stdout.split() == ["2", "SUBNET"], res.describe()  # the caller's choice


def test_every_script_defaults_to_localhost():
    for script in sorted((ROOT / "scripts").glob("*.sh")):
        text = script.read_text()
        starts_ros = bool(re.search(r"pytest|/\.venv/bin/|\$BIN/|composed", text))
        if script.name == "setup.sh":
            assert not re.search(r"rclpy|\$BIN/(plant|profile|composed)", text)
            continue  # installs packages only; starts nothing that talks DDS
        assert starts_ros, script.name
        assert 'ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"' \
            in text, script.name


def test_the_suite_never_runs_on_the_default_domain():
    """Anything a test starts without naming a domain inherits the suite's own one, held
    under the lock scheme of run_cycle.sh, so it cannot meet another run on this machine."""
    import fcntl
    domain = int(os.environ["ROS_DOMAIN_ID"])
    assert domain != 0 and 1 <= domain < 200
    with open(f"/tmp/ibev-domain-{domain}.lock", "w") as lock:
        with pytest.raises(OSError):  # held by this pytest run
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)


# ------------------------------------------------------------------ paths


@pytest.mark.parametrize("field", ["bag_name", "report_name", "progress_name"])
@pytest.mark.parametrize("value", ["../x", "/tmp/x", "a/b", "..", ".", "", "a\\b"])
def test_monitor_names_cannot_leave_the_run_directory(tmp_path, field, value):
    from ibev_energy.monitor.monitor_node import MonitorNodeParams
    with pytest.raises(ValueError, match=rf"{field}: .* is not accepted; accepted: a plain "
                                         r"file name inside run_dir"):
        MonitorNodeParams(run_dir=str(tmp_path), **{field: value})


def test_monitor_accepts_plain_names_and_a_run_dir_it_may_create(tmp_path):
    from ibev_energy.monitor.monitor_node import MonitorNodeParams
    p = MonitorNodeParams(run_dir=str(tmp_path), bag_name="bag2", report_name="r.json")
    assert (p.bag_name, p.report_name) == ("bag2", "r.json")
    MonitorNodeParams(run_dir=str(tmp_path / "runs" / "car"))   # the node creates it
    (tmp_path / "file").write_text("x")
    with pytest.raises(ValueError, match="run_dir: .* exists and is not a directory"):
        MonitorNodeParams(run_dir=str(tmp_path / "file"))
    with pytest.raises(ValueError, match="run_dir: '' is not accepted"):
        MonitorNodeParams(run_dir="")


def test_every_path_like_node_parameter_is_classified():
    found = set()
    for node, cls in node_classes().items():
        for f in dataclasses.fields(cls):
            if not isinstance(f.default, str):
                continue
            desc = (f.metadata.get("ros") or {}).get("description", "")
            if PATHY_NAME.search(f.name) or PATHY_TEXT.search(desc):
                found.add((node, f.name))
    unknown = sorted(found - set(PATH_PARAMS) - set(NOT_PATHS))
    assert not unknown, f"unclassified path-like parameters: {unknown}"
    assert sorted((set(PATH_PARAMS) | set(NOT_PATHS)) - found) == []  # the tables are current
    for key, use in PATH_PARAMS.items():
        if use != "read":
            assert key[0] == "energy_monitor", key  # the only node that writes
        fields = {f.name: f for f in dataclasses.fields(node_classes()[key[0]])}
        assert fields[key[1]].metadata["ros"]["read_only"] is True, key  # fixed at start


def test_only_the_monitor_writes_files():
    writes = re.compile(r"write_text|write_bytes|\.mkdir\(|open\([^)]*['\"][wax+]|"
                        r"BagRecorder\(|shutil\.|os\.(remove|unlink|rename|replace)|"
                        r"\.unlink\(|\.rename\(|\.replace\(")
    node_files = [ROOT / "ibev_profiles/ibev_profiles/node.py",
                  ROOT / "ibev_plant/ibev_plant/node.py",
                  ROOT / "ibev_estimator/ibev_estimator/node.py",
                  ROOT / "ibev_controller/ibev_controller/node.py",
                  ROOT / "ibev_plant/ibev_plant/flow_control.py",
                  ROOT / "ibev_plant/ibev_plant/watchdog.py",
                  *sorted((ROOT / "ibev_msgs_py/ibev_msgs_py/ros").glob("*.py"))]
    assert len(node_files) >= 11  # the shared helper's modules are all read
    for path in node_files:
        hits = [line.strip() for line in path.read_text().splitlines()
                if writes.search(line) and not line.strip().startswith("#")
                and ".replace(\"" not in line and ".replace('" not in line]
        assert not hits, (path.name, hits)
    monitor = (ROOT / "ibev_energy/ibev_energy/monitor/monitor_node.py").read_text()
    assert "self.run_dir / p.bag_name" in monitor and "self.run_dir / p.report_name" in monitor
    assert "is outside run_dir" in monitor  # the resolved targets are checked as well


# ------------------------------------------------------------------ SROS2 documentation


def test_security_doc_says_how_to_enable_sros2():
    text = (ROOT / "docs" / "security.md").read_text()
    for item in ("ros2 security create_keystore", "ros2 security create_enclave",
                 "ROS_SECURITY_KEYSTORE=", "ROS_SECURITY_ENABLE=true",
                 "ROS_SECURITY_STRATEGY=Enforce", "--enclave /ibev/plant",
                 "ros2 security create_permission", "<topic>control/command</topic>",
                 "not tested"):
        assert item in text, item


def test_params_file_cannot_move_the_run_directory(tmp_path, capsys, imk1_linear_model):
    """``run_cycle.sh --params`` cannot set ``run_dir``: ``composed plan`` owns it."""
    from ibev_energy.monitor.composed import plan
    from ibev_msgs_py.errors import ConfigError
    lin = imk1_linear_model
    p = tmp_path / "p.yaml"
    p.write_text("/**/energy_monitor:\n  ros__parameters:\n    run_dir: /tmp\n")
    with pytest.raises(ConfigError, match="energy_monitor.run_dir: set by run_cycle.sh"):
        plan("IMK-1", "flat", "kalman", 100.0, False, 0, lin, tmp_path / "run",
             overrides=p)
    # the command line: exit 2, one message, and no parameter file for any node to read
    from ibev_energy.monitor.composed import _plan_main
    assert _plan_main(["--linear-model", str(lin), "--params", str(p),
                       "--out", str(tmp_path / "cli")]) == 2
    assert "energy_monitor.run_dir: set by run_cycle.sh" in capsys.readouterr().err
    assert not (tmp_path / "cli" / "params.yaml").exists()
    assert _plan_main(["--linear-model", str(lin), "--out", str(tmp_path / "cli")]) == 0
    assert "NODES=" in capsys.readouterr().out
    assert (tmp_path / "cli" / "params.yaml").exists()  # the check above can fail
