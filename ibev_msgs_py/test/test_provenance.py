"""Provenance: code version of a checkout, package versions, hash of resolved parameters."""

import math
import subprocess
from dataclasses import dataclass

import numpy as np
import pytest

from ibev_msgs_py import provenance as pv


def _git(cwd, *args):
    subprocess.run(["git", "-C", str(cwd), *args], check=True, capture_output=True,
                   timeout=60)


@pytest.fixture
def repo(tmp_path):
    _git(tmp_path, "init", "-q")
    _git(tmp_path, "config", "user.email", "t@example.org")
    _git(tmp_path, "config", "user.name", "t")
    (tmp_path / "a.txt").write_text("one\n")
    _git(tmp_path, "add", "a.txt")
    _git(tmp_path, "commit", "-qm", "first")
    return tmp_path


def test_clean_checkout_names_its_commit(repo):
    head = subprocess.run(["git", "-C", str(repo), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    v = pv.code_version.__wrapped__(str(repo))
    assert v["commit"] == head and v["dirty"] is False


def test_a_changed_tracked_file_is_dirty_an_untracked_one_is_not(repo):
    (repo / "run_output.csv").write_text("x\n")
    assert pv.code_version.__wrapped__(str(repo))["dirty"] is False
    (repo / "a.txt").write_text("two\n")
    assert pv.code_version.__wrapped__(str(repo))["dirty"] is True


def test_outside_a_checkout_the_commit_is_unknown_and_says_why(tmp_path):
    v = pv.code_version.__wrapped__(str(tmp_path))
    assert v["commit"] is None and v["dirty"] is None
    assert "not a git checkout" in v["source"]


def test_package_versions_name_ours_and_the_numerical_stack():
    versions = pv.package_versions()
    assert versions["numpy"] == np.__version__
    assert versions["ibev_msgs_py"] is not None


@dataclass(frozen=True)
class _Vehicle:
    m_v_kg: float
    names: tuple


def test_hash_ignores_key_order_and_sees_one_ulp():
    a = {"scenario": {"seed": 0, "model": "IMK-1"}, "vehicle": _Vehicle(700.0, ("a", "b"))}
    b = {"vehicle": _Vehicle(700.0, ("a", "b")), "scenario": {"model": "IMK-1", "seed": 0}}
    assert pv.params_sha256(a) == pv.params_sha256(b)
    c = {"scenario": {"seed": 0, "model": "IMK-1"},
         "vehicle": _Vehicle(math.nextafter(700.0, 1e9), ("a", "b"))}
    assert pv.params_sha256(a) != pv.params_sha256(c)


def test_hash_reads_arrays_and_non_finite_values():
    base = {"A": np.eye(2), "u_op": math.nan}
    assert pv.params_sha256(base) == pv.params_sha256({"A": [[1.0, 0.0], [0.0, 1.0]],
                                                       "u_op": math.nan})
    assert pv.params_sha256(base) != pv.params_sha256({"A": np.eye(2), "u_op": math.inf})


def test_report_fields_are_flat_and_csv_safe():
    f = pv.report_fields({"x": 1})
    assert tuple(f) == pv.KEYS
    assert all(isinstance(f[k], str) for k in ("code_commit", "package_versions",
                                                "params_sha256"))
    assert "numpy=" + np.__version__ in f["package_versions"].split()
