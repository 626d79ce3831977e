"""What produced a result: code version, package versions and a hash of the resolved
parameters (pure, standard library only).

Every report and sweep row carries :func:`provenance`, so a figure can be traced back to the
commit, the installed versions and the exact parameter set behind it.
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any, Dict, Mapping, Optional

from ibev_msgs_py.jsonio import PLAIN_LEAF_TYPES

#: Distributions whose versions change results (ours and the numerical stack).
PACKAGES = ("ibev_msgs_py", "ibev_profiles", "ibev_plant", "ibev_estimator", "ibev_controller",
            "ibev_energy", "numpy", "scipy", "control", "filterpy", "numba")
#: git may be slow on a busy machine; a result is never held up by its provenance.
GIT_TIMEOUT_S = 10.0


@functools.lru_cache(maxsize=None)
def code_version(root: Optional[str] = None) -> Dict[str, Any]:
    """``{"commit": sha or None, "dirty": bool or None, "source": ...}`` of the checkout
    this package runs from (cached per process: the code does not change under a run).

    ``dirty`` counts tracked files with changes only (untracked run output does not make a
    checkout dirty). Outside a git checkout (an installed package) commit and dirty are
    None and ``source`` says why.
    """
    where = Path(root) if root else Path(__file__).resolve().parent
    try:
        top = _git(where, "rev-parse", "--show-toplevel")
        commit = _git(where, "rev-parse", "HEAD")
        status = _git(where, "status", "--porcelain", "--untracked-files=no")
    except (OSError, subprocess.SubprocessError, ValueError) as exc:
        return {"commit": None, "dirty": None, "source": f"not a git checkout ({exc})"}
    return {"commit": commit, "dirty": bool(status), "source": top}


def _git(where: Path, *args: str) -> str:
    out = subprocess.run(["git", "-C", str(where), *args], capture_output=True, text=True,
                         timeout=GIT_TIMEOUT_S, check=False)
    if out.returncode != 0:
        raise ValueError(out.stderr.strip().splitlines()[-1] if out.stderr.strip()
                         else f"git {args[0]} exited {out.returncode}")
    return out.stdout.strip()


@functools.lru_cache(maxsize=None)
def package_versions() -> Dict[str, Optional[str]]:
    """Installed version of each of :data:`PACKAGES` (None where it is not installed)."""
    out: Dict[str, Optional[str]] = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def canonical_json(obj: Any) -> str:
    """Deterministic JSON of ``obj``: sorted keys, floats by ``repr`` (exact round trip),
    numpy scalars and arrays as plain numbers and lists, non-finite floats as strings."""
    return json.dumps(_plain(obj), sort_keys=True, separators=(",", ":"), allow_nan=False)


def _plain(obj: Any) -> Any:
    kind = type(obj)
    if kind is float:
        return obj if math.isfinite(obj) else repr(obj)
    if kind in PLAIN_LEAF_TYPES:  # hasattr on a leaf is the slow part
        return obj
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _plain(obj.tolist())
    if hasattr(obj, "__dataclass_fields__"):
        return {f: _plain(getattr(obj, f)) for f in obj.__dataclass_fields__}
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    return str(obj)


def params_sha256(resolved: Any) -> str:
    """SHA-256 (hex) of :func:`canonical_json` of the resolved parameters of a run."""
    return hashlib.sha256(canonical_json(resolved).encode()).hexdigest()


def provenance(resolved: Any) -> Dict[str, Any]:
    """The provenance block of a report: code version, package versions and the hash of
    ``resolved`` (everything that fixes the run: scenario, vehicle, weights)."""
    code = code_version()
    return {"commit": code["commit"], "dirty": code["dirty"],
            "packages": package_versions(), "params_sha256": params_sha256(resolved)}


#: Flat provenance keys of a report or sweep row (strings and a bool: CSV-safe).
KEYS = ("code_commit", "code_dirty", "package_versions", "params_sha256")


def report_fields(resolved: Any) -> Dict[str, Any]:
    """:func:`provenance` as the flat :data:`KEYS` of a report row: ``package_versions`` is
    one ``name=version`` string (space separated, ``-`` where not installed)."""
    prov = provenance(resolved)
    versions = " ".join(f"{k}={v or '-'}" for k, v in prov["packages"].items())
    return {"code_commit": prov["commit"] or "", "code_dirty": prov["dirty"],
            "package_versions": versions, "params_sha256": prov["params_sha256"]}
