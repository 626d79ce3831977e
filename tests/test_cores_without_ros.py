"""Every core module imports with rclpy made unimportable (the cores have no ROS dependency).

ROS-side modules are recognised by name only: ``node.py``, ``*_node.py``, ``composed.py`` and
anything inside a ``ros`` subpackage. Everything else is core and must import without rclpy.
"""

import json
import pathlib
import sys

from ibev_msgs_py import procs

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ["ibev_msgs_py", "ibev_profiles", "ibev_plant", "ibev_estimator",
            "ibev_controller", "ibev_energy"]


def _is_ros_module(rel: pathlib.PurePath) -> bool:
    name = rel.stem
    return name == "node" or name.endswith("_node") or name == "composed" or "ros" in rel.parts[:-1]


def core_modules():
    mods = []
    for pkg in PACKAGES:
        base = ROOT / pkg
        for path in sorted((base / pkg).rglob("*.py")):
            rel = path.relative_to(base)
            if _is_ros_module(rel):
                continue
            parts = list(rel.with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods.append(".".join(parts))
    return mods


BLOCKER = r"""
import importlib.abc, importlib.util, json, sys, traceback
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "rclpy" or name.startswith("rclpy."):
            raise ImportError("rclpy is blocked: core modules must not import it")
        return None
sys.meta_path.insert(0, Block())
failed = {}
for mod in json.loads(sys.argv[1]):
    try:
        __import__(mod)
    except Exception:
        failed[mod] = traceback.format_exc(limit=3)
print(json.dumps({"failed": failed, "rclpy_loaded": "rclpy" in sys.modules}))
"""


def test_there_are_core_modules_in_every_package():
    mods = core_modules()
    for pkg in PACKAGES:
        assert pkg in mods, f"{pkg} has no importable core package"
    assert "ibev_msgs_py.contract" in mods


def test_every_core_module_imports_without_rclpy():
    mods = core_modules()
    out = procs.run([sys.executable, "-c", BLOCKER, json.dumps(mods)], 900.0, cwd="/")
    assert out.returncode == 0, out.describe()
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["failed"] == {}, "core modules need rclpy or fail to import:\n" + "\n".join(
        f"{m}:\n{tb}" for m, tb in result["failed"].items())
    assert result["rclpy_loaded"] is False


def test_the_blocker_really_blocks_rclpy():
    # guard against a blocker that silently lets rclpy through (the test above would then prove nothing)
    out = procs.run([sys.executable, "-c", BLOCKER, json.dumps(["rclpy"])], 600.0, cwd="/")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert "rclpy" in result["failed"]
    assert "blocked" in result["failed"]["rclpy"]
