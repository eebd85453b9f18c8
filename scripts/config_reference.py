"""Print the configuration reference (markdown) from the pydantic field descriptions.

For each config class: one table of its keys, nested sections flattened to dotted keys, each with its
type, default and description. ``--write`` replaces the generated block of docs/configuration.md;
``tests/test_docs.py`` fails when that block differs from this script's output.

Usage: ``PYTHONPATH=src python scripts/config_reference.py [--write]``
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import types
import typing
from pathlib import Path
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined


def config_classes() -> list[type[BaseModel]]:
    """The documented config classes, in page order (the only place that imports them)."""
    from svll.config import EvalConfig, PipelineConfig, PrefsConfig, Stage1Config, Stage2Config, Stage3Config

    return [PipelineConfig, Stage1Config, Stage2Config, Stage3Config, EvalConfig, PrefsConfig]


REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "configuration.md"
BEGIN = "<!-- generated -->"
END = "<!-- /generated -->"
REGENERATE = "PYTHONPATH=src python scripts/config_reference.py --write"
REQUIRED = "required"


def type_name(annotation: Any) -> str:
    """A short, stable spelling of a field's type: ``int | None``, ``list[str]``, ``"fp32" | "bf16"``."""
    if annotation is type(None) or annotation is None:
        return "None"
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Literal:
        return " | ".join(json.dumps(a) for a in args)
    if origin is typing.Union or origin is types.UnionType:
        return " | ".join(type_name(a) for a in args)
    if origin is not None:
        name = getattr(origin, "__name__", str(origin))
        return f"{name}[{', '.join(type_name(a) for a in args)}]" if args else name
    return getattr(annotation, "__name__", str(annotation))


def default_text(value: Any) -> str:
    """A default as it would be written in YAML."""
    if value is PydanticUndefined:
        return REQUIRED
    if isinstance(value, float) and math.isinf(value):
        return ".inf" if value > 0 else "-.inf"
    if isinstance(value, BaseModel):
        value = value.model_dump()
    if isinstance(value, tuple):
        value = list(value)
    return json.dumps(value, ensure_ascii=False) if not isinstance(value, str) else value


def _field_default(field: FieldInfo) -> Any:
    return field.get_default(call_default_factory=True)


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def rows(model: type[BaseModel], prefix: str = "", defaults: BaseModel | None = None) -> list[tuple[str, str, str, str]]:
    """(dotted key, type, default, description) for every leaf field, nested sections flattened.

    ``defaults`` is the parent's default instance of this section, whose values win over the
    section class's own defaults (``stage1.config`` is set by ``PipelineConfig``, not by the class).
    """
    out: list[tuple[str, str, str, str]] = []
    for name, field in model.model_fields.items():
        key = f"{prefix}{name}"
        default = getattr(defaults, name) if defaults is not None else _field_default(field)
        if _is_section(field.annotation):
            nested = default if isinstance(default, BaseModel) else None
            out.extend(rows(field.annotation, f"{key}.", nested))
            continue
        out.append((key, type_name(field.annotation), default_text(default), field.description or ""))
    return out


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def class_section(model: type[BaseModel]) -> str:
    """One heading, the class's docstring summary and the table of its keys."""
    doc = (model.__doc__ or "").strip().split("\n\n")[0]
    lines = [f"### `{model.__name__}`", ""]
    if doc:
        lines += [" ".join(doc.split()), ""]
    lines += ["| key | type | default | description |", "|---|---|---|---|"]
    for key, typ, default, description in rows(model):
        default_cell = default if default == REQUIRED else f"`{default}`"
        lines.append(f"| `{key}` | `{_cell(typ)}` | {_cell(default_cell)} | {_cell(description)} |")
    return "\n".join(lines)


def reference() -> str:
    """The whole generated block's content."""
    return "\n\n".join(class_section(model) for model in config_classes()) + "\n"


def replace_block(page: str, body: str) -> str:
    """``page`` with the text between the generated markers replaced by ``body``."""
    start, end = page.index(BEGIN) + len(BEGIN), page.index(END)
    return page[:start] + "\n" + body + page[end:]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--write", action="store_true", help=f"update the generated block of {PAGE.relative_to(REPO)}")
    args = parser.parse_args(argv)
    body = reference()
    if args.write:
        PAGE.write_text(replace_block(PAGE.read_text(encoding="utf-8"), body), encoding="utf-8")
        print(f"wrote {PAGE.relative_to(REPO)}")
    else:
        sys.stdout.write(body)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
