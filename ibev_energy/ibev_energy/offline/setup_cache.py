"""A disk cache of built run set-ups: a repeated ``ibev-sim`` run skips linearization and
design (with an observer, the import of scipy.signal too).

:func:`ibev_energy.offline.scenario.build` is a pure function of the resolved scenario, the
two resolved parameter sets, a cycle file's bytes and the code. :func:`key` hashes all of
them; the code enters as the path, size and modification time of every file in the six
packages (the rule Python uses for its own bytecode cache, so an edit, committed or not,
misses at once) and the versions of Python, numpy, scipy and numba. The value is the
:class:`~ibev_energy.offline.scenario.Setup` as ``build`` returned it, pickled, before any
step ran; a hit unpickles a fresh copy, so no two runs share an object.

Where: ``$IBEV_CACHE_DIR``, else ``$XDG_CACHE_HOME/ibev``, else ``~/.cache/ibev``; the set-ups
go to its ``setups/`` folder (created with mode 0700; a folder another user owns, or that
others may write, is not read: a pickle runs code when it is loaded). At most
:data:`MAX_ENTRIES` files are kept, the least recently used go first.
``IBEV_SETUP_CACHE=0`` turns the cache off. A cache that cannot be written, or a file that
cannot be read back (cut short, from another version), costs a build and nothing else.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pickle
import platform
import tempfile
import time
from pathlib import Path
from typing import Any, Dict, Tuple

from ibev_msgs_py import provenance

#: The packages whose files make up the code part of the key.
PACKAGES = ("ibev_msgs_py", "ibev_profiles", "ibev_plant", "ibev_estimator", "ibev_controller",
            "ibev_energy")
#: Libraries whose version can change a built set-up (numerics, numba's kernels).
LIBRARIES = ("numpy", "scipy", "numba")
#: Set-ups kept (a WLTC set-up is about 50 kB).
MAX_ENTRIES = 64
#: Bump when the file format changes.
FORMAT = 1


def enabled() -> bool:
    """False when ``IBEV_SETUP_CACHE=0``."""
    return os.environ.get("IBEV_SETUP_CACHE", "1") != "0"


def cache_dir() -> Path:
    """The folder of the cached set-ups (not created here)."""
    root = os.environ.get("IBEV_CACHE_DIR")
    if not root:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = os.path.join(xdg, "ibev") if xdg else os.path.join(Path.home(), ".cache", "ibev")
    return Path(root) / "setups"


def code_fingerprint() -> Dict[str, Any]:
    """Path, size and mtime (ns) of every file of :data:`PACKAGES` (caches left out), with the
    interpreter and :data:`LIBRARIES` versions."""
    h = hashlib.sha256()
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)
        roots = list(spec.submodule_search_locations or []) if spec else []
        for root in roots:
            for dirpath, dirnames, filenames in os.walk(root):
                dirnames[:] = sorted(d for d in dirnames if d != "__pycache__")
                for fname in sorted(filenames):
                    path = os.path.join(dirpath, fname)
                    st = os.stat(path)
                    h.update(f"{os.path.relpath(path, root)}\0{st.st_size}\0"
                             f"{st.st_mtime_ns}\n".encode())
    versions = provenance.package_versions()
    return {"files_sha256": h.hexdigest(), "python": platform.python_version(),
            "libraries": {name: versions.get(name) for name in LIBRARIES},
            "no_numba": os.environ.get("IBEV_NO_NUMBA", "") == "1", "format": FORMAT}


def key(scenario) -> str:
    """SHA-256 of everything a built set-up depends on (see the module docstring)."""
    from ibev_energy.offline.scenario import scenario_identity
    doc = {"run": scenario_identity(scenario), "code": code_fingerprint()}
    return hashlib.sha256(provenance.canonical_json(doc).encode()).hexdigest()


def trusted(folder: Path) -> bool:
    """True when ``folder`` belongs to this user and no one else may write in it: a pickle
    runs code when it is loaded, so only this user's own files are loaded."""
    try:
        st = folder.stat()
    except OSError:
        return False
    return st.st_uid == os.getuid() and not st.st_mode & 0o022


def load(k: str):
    """The set-up stored under ``k``, or None (a miss, an unreadable or foreign file, a
    folder that is not :func:`trusted`)."""
    folder = cache_dir()
    if not trusted(folder):
        return None
    path = folder / f"{k}.pickle"
    try:
        with open(path, "rb") as fh:
            setup = pickle.load(fh)
    except FileNotFoundError:
        return None
    except Exception:  # cut short, written by other code: rebuild and overwrite
        return None
    try:
        os.utime(path)  # least recently used goes first
    except OSError:
        pass
    return setup


def store(k: str, setup) -> bool:
    """Write ``setup`` under ``k`` (atomically); False when the cache cannot be written."""
    folder = cache_dir()
    try:
        folder.mkdir(parents=True, exist_ok=True, mode=0o700)
        fd, tmp = tempfile.mkstemp(dir=folder, suffix=".tmp")
        try:
            with os.fdopen(fd, "wb") as fh:
                pickle.dump(setup, fh, protocol=pickle.HIGHEST_PROTOCOL)
            os.replace(tmp, folder / f"{k}.pickle")
        except BaseException:
            os.unlink(tmp)
            raise
        _prune(folder)
    except (OSError, pickle.PicklingError, TypeError, AttributeError):
        return False
    return True


def _prune(folder: Path) -> None:
    files = sorted(folder.glob("*.pickle"), key=lambda p: p.stat().st_mtime_ns)
    for old in files[:max(0, len(files) - MAX_ENTRIES)]:
        try:
            old.unlink()
        except OSError:
            pass


def timed_setup(scenario, use_cache: bool = True) -> Tuple[Any, float, bool]:
    """``(setup, seconds, hit)``: the set-up of ``scenario`` and what getting it cost.

    A hit costs the key and the unpickling. A miss imports the cores first (not counted,
    like every import before a run's clock), builds (counted) and stores the result (not
    counted). With ``use_cache`` False or the cache off (:func:`enabled`) it only builds.
    """
    from ibev_energy.offline.scenario import build, import_cores
    use = use_cache and enabled()
    if use:
        t0 = time.perf_counter()
        k = key(scenario)
        setup = load(k)
        if setup is not None:
            setup.scenario = scenario  # the key leaves a vehicle file's path out
            return setup, time.perf_counter() - t0, True
    import_cores()
    t0 = time.perf_counter()
    setup = build(scenario)
    seconds = time.perf_counter() - t0
    if use:
        store(k, setup)
    return setup, seconds, False
