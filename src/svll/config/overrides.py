"""Reading configs: YAML files, dotted ``key=value`` overrides, nested merges and the error text.

Every config in svll is a :class:`Section` (a pydantic model that forbids unknown keys). A YAML file
is read with :func:`read_yaml`, command-line overrides are applied with :func:`apply_overrides`, a
mapping of dotted keys (a pipeline's ``stage2.overrides``) is expanded with :func:`expand_dotted` and
merged over a file with :func:`merge`; :func:`validate` turns pydantic's errors into one
:class:`~svll.errors.ConfigError` line per problem, naming the file and the key.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from svll.errors import ConfigError

__all__ = [
    "Section",
    "apply_overrides",
    "expand_dotted",
    "format_errors",
    "has_dotted",
    "merge",
    "parse_override",
    "read_yaml",
    "set_dotted",
    "validate",
]

S = TypeVar("S", bound=BaseModel)


class Section(BaseModel):
    """Base of every config section: unknown keys are errors; assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def parse_override(item: str) -> tuple[list[str], Any]:
    """``"train.learning_rate=1e-4"`` → ``(["train", "learning_rate"], 1e-4)`` (value parsed as YAML)."""
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form key=value")
    key, raw = item.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ConfigError(f"override {item!r} has an empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        value = raw
    # YAML 1.1 reads 1e-4 as a string; pydantic turns such strings into floats where a float is due.
    return parts, value


def set_dotted(tree: dict[str, Any], parts: list[str], value: Any, *, what: str) -> None:
    """Set ``tree[parts[0]][parts[1]]... = value``, making missing sections; ``what`` names the setting in errors."""
    node = tree
    for part in parts[:-1]:
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        if not isinstance(child, dict):
            raise ConfigError(f"{what}: {part!r} is not a section")
        node = child
    node[parts[-1]] = value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply dotted ``key=value`` overrides to a nested dict (in place) and return it."""
    for item in overrides:
        parts, value = parse_override(item)
        set_dotted(data, parts, value, what=f"override {item!r}")
    return data


def merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``extra`` merged in, recursively (mappings merge, anything else replaces)."""
    out = copy.deepcopy(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def expand_dotted(overrides: dict[str, Any], where: str) -> dict[str, Any]:
    """Dotted keys into nested mappings: ``{"train.max_steps": 3}`` -> ``{"train": {"max_steps": 3}}``.

    ``where`` is the mapping's own key (``stage2.overrides``), for the error text.
    """
    out: dict[str, Any] = {}
    for key, value in overrides.items():
        parts = str(key).split(".")
        if not all(parts):
            raise ConfigError(f"key {where}.{key!r}: empty part in a dotted key")
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"key '{where}.{key}': {part!r} is not a section")
        leaf = expand_dotted(value, f"{where}.{key}") if isinstance(value, dict) else value
        if isinstance(leaf, dict) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = merge(node[parts[-1]], leaf)
        else:
            node[parts[-1]] = leaf
    return out


def has_dotted(tree: dict[str, Any], dotted: str) -> bool:
    """Whether the nested mapping ``tree`` holds the dotted key ``dotted``."""
    node: Any = tree
    for part in dotted.split("."):
        if not isinstance(node, dict) or part not in node:
            return False
        node = node[part]
    return True


def format_errors(source: str, exc: ValidationError) -> str:
    """One ``SOURCE: key 'a.b': problem`` line per error of ``exc``."""
    problems: dict[tuple[Any, ...], list[str]] = {}
    for err in exc.errors():
        loc = tuple(err["loc"])
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling)"
        elif err["type"] == "missing":
            msg = "required key is missing"
        # A value that fits no member of a union gets one error per member, its loc ending in the member's
        # type ('int', 'tuple[int, int]'): one key, one line, the members' messages joined.
        member = len(loc) > 1 and isinstance(loc[-1], str) and _is_type_tag(loc[-1])
        where = (loc[:-1], id(err.get("input"))) if member else (loc, None)
        problems.setdefault(where, []).append(msg)
    lines = []
    for (loc, _), msgs in problems.items():
        key = ".".join(str(p) for p in loc) or "(top level)"
        lines.append(f"{source}: key {key!r}: {', or '.join(dict.fromkeys(msgs))}")
    return "\n".join(lines)


def _is_type_tag(part: str) -> bool:
    return "[" in part or part in {"int", "float", "str", "bool", "none", "list", "dict", "tuple"} or \
        part.startswith(("function-", "literal"))


def validate(cls: type[S], data: dict[str, Any], source: str) -> S:
    """``cls.model_validate(data)``, its errors as one :class:`ConfigError` naming ``source`` and each key."""
    try:
        return cls.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(format_errors(source, exc)) from None


def read_yaml(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read a YAML mapping with ``safe_load``; errors name the file."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {' '.join(str(exc).split())}") from exc
    except UnicodeDecodeError:
        raise ConfigError(f"{p}: not a YAML text file (it is not UTF-8 text)") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if data is None:
        raise ConfigError(f"{p}: the file is empty; expected a YAML mapping of keys")
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: the top level must be a mapping of keys, got {type(data).__name__}")
    return data
