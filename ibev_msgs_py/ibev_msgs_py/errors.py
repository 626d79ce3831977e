"""Configuration errors, rclpy-free: one :class:`ConfigError` for every node and CLI, and
the one-line description of a malformed configuration file."""

from __future__ import annotations

import json
import sys
from typing import Any, Optional, Tuple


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
