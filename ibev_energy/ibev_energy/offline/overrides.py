"""Vehicle parameters of one run: a vehicle file, and single values replaced by name.

A parameter is named as in the vehicle file, ``section.field`` (``vehicle.m_v_kg``,
``motor.i_max_a``, ``battery.charge.i_charge_max_a``). A run may replace any number that the
file tags ``printed`` or ``assumed``; the file's ``derived`` values (computed from other
numbers, e.g. ``motor.k_e_vs_per_rad = k_t``) and the computed properties (``vehicle.k_d``,
``gear.n``) are refused: change what they are derived from. Every replacement goes through
``dataclasses.replace`` on the loaded, frozen :class:`ibev_plant.params.PlantParams`, so the
section's validation runs again (range and cross-field checks, errors naming the field).

One relation is kept by this module: ``motor.k_e_vs_per_rad`` follows an override of
``motor.k_t_nm_per_a`` (the two are one constant in SI units, and the motor's validation
requires them equal).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
from pathlib import Path
from typing import Any, Dict, Mapping, Sequence, Tuple

#: Computed properties of the parameter sections (derived; never a field of the file).
PROPERTIES = {"vehicle.k_d": "rho_air_kgpm3, c_d and a_f_m2", "gear.n": "n_g and n_t"}
#: Derived value -> the parameter whose override it follows.
FOLLOWS = {"motor.k_e_vs_per_rad": "motor.k_t_nm_per_a"}

Overrides = Tuple[Tuple[str, float], ...]


def accepted_names(params) -> Tuple[str, ...]:
    """Parameter names a run may override on ``params`` (file order)."""
    return tuple(name for name, tag in params.tags.items()
                 if tag != "derived" and not name.startswith("top."))


def check_name(name: str, params, where: str = "parameter") -> None:
    """Raise ``ValueError`` unless ``name`` may be overridden on ``params``.

    The message names ``where``, the name, why it is refused and the accepted names.
    """
    ok = accepted_names(params)
    if name in ok:
        return
    listing = ", ".join(ok)
    if params.tags.get(name) == "derived":
        why = (f"is derived in vehicle {params.name!r} ({params.notes.get(name, '')}); "
               f"override what it is derived from")
    elif name in PROPERTIES:
        why = f"is computed from {PROPERTIES[name]}; override those"
    else:
        why = f"is not a parameter of vehicle {params.name!r}"
    raise ValueError(f"{where}: {name!r} {why}; accepted: {listing}")


def normalise(overrides: Any, where: str = "overrides") -> Overrides:
    """``overrides`` (a mapping or pairs of name and number) as sorted ``(name, float)``
    pairs: one canonical form, so equal overrides hash equal."""
    items = overrides.items() if isinstance(overrides, Mapping) else overrides
    out: Dict[str, float] = {}
    for pair in items:
        try:
            name, value = pair
        except (TypeError, ValueError):
            raise ValueError(f"{where}: {pair!r}, accepted (name, number) pairs") from None
        if not isinstance(name, str) or "." not in name:
            raise ValueError(f"{where}: name {name!r}, accepted 'section.field' "
                             f"(e.g. vehicle.m_v_kg)")
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or not math.isfinite(float(value)):
            raise ValueError(f"{where}: {name} = {value!r}, accepted a finite number")
        if name in out:
            raise ValueError(f"{where}: {name} given twice")
        out[name] = float(value)
    return tuple(sorted(out.items()))


def apply(params, overrides: Overrides, where: str = "overrides"):
    """A copy of ``params`` with ``overrides`` replaced and validated again.

    Parameters
    ----------
    params : ibev_plant.params.PlantParams
    overrides : sequence of (str, float)
        As :func:`normalise` returns them.
    where : str
        Prefix of error messages (the option or spec key that gave the overrides).

    Returns
    -------
    PlantParams
        ``params`` itself when there is nothing to override (the nominal set unchanged).
    """
    if not overrides:
        return params
    changes: Dict[str, float] = {}
    for name, value in overrides:
        check_name(name, params, where)
        changes[name] = float(value)
        follower = next((d for d, src in FOLLOWS.items() if src == name), None)
        if follower is not None and follower not in changes:
            changes[follower] = float(value)
    tags, notes = dict(params.tags), dict(params.notes)
    out = params
    for name, value in changes.items():
        notes[name] = f"override (file value {_get(params, name)!r})"
        tags[name] = "assumed"
    grouped: Dict[Tuple[str, ...], Dict[str, float]] = {}
    for name, value in changes.items():
        *path, fld = name.split(".")
        grouped.setdefault(tuple(path), {})[fld] = value
    try:
        for path, fields in grouped.items():
            out = _replace_at(out, path, fields)
        return dataclasses.replace(out, tags=tags, notes=notes)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from None


def _get(params, name: str) -> Any:
    obj = params
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def _replace_at(obj, path: Sequence[str], fields: Mapping[str, float]):
    if not path:
        return dataclasses.replace(obj, **fields)
    head, rest = path[0], path[1:]
    return dataclasses.replace(obj, **{head: _replace_at(getattr(obj, head), rest, fields)})


@functools.lru_cache(maxsize=64)
def _load_cached(path: str, mtime_ns: int, size: int):
    from ibev_plant.params import load_params
    return load_params(path)


def load_vehicle(path: str):
    """The vehicle file ``path`` loaded and validated (cached while the file is unchanged).

    Raises ``FileNotFoundError`` naming the path, ``ValueError`` naming the bad field.
    """
    real = os.path.realpath(os.fspath(path))
    try:
        st = os.stat(real)
    except OSError:
        raise FileNotFoundError(f"vehicle: file {str(path)!r} does not exist") from None
    try:
        return _load_cached(real, st.st_mtime_ns, st.st_size)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"vehicle: {path}: {exc}") from None


def file_sha256(path: str) -> str:
    """SHA-256 of a file's bytes (what a vehicle or cycle file contributed to a run)."""
    import hashlib
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
