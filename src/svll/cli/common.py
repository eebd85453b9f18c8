"""What every ``svll`` command shares: ``--debug``, ``key=value`` overrides, schema-backed flags, errors as one line."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Callable
from typing import Any, TypeVar

from pydantic import BaseModel

from svll.atomic import DISK_ERRNOS, write_failed
from svll.config.overrides import validate
from svll.errors import SvllError

__all__ = ["DEBUG", "add_field", "config_from_args", "guarded", "image_size", "leaf", "parse_args_with_overrides"]

M = TypeVar("M", bound=BaseModel)

DEBUG = argparse.ArgumentParser(add_help=False)
"""The parent parser of every leaf command: ``--debug`` (show tracebacks), defined once."""
DEBUG.add_argument("--debug", action="store_true", help="show tracebacks")


def leaf(sub: argparse._SubParsersAction, name: str, **kwargs: Any) -> argparse.ArgumentParser:
    """A subcommand that runs something: takes ``--debug`` (from :data:`DEBUG`)."""
    return sub.add_parser(name, parents=[DEBUG], **kwargs)


def add_field(parser: argparse.ArgumentParser, flag: str, schema: type[BaseModel], name: str | None = None,
              **kwargs: Any) -> None:
    """A flag whose default and help are the schema field's (one set of defaults, one description).

    ``name`` is the field (default: the flag without dashes, ``-`` as ``_``); ``kwargs`` go to
    ``add_argument`` (``type``, ``choices``, ``action``, or a ``help`` of the flag's own).
    """
    field = name or flag.lstrip("-").replace("-", "_")
    info = schema.model_fields[field]
    if not info.is_required():
        kwargs.setdefault("default", info.get_default(call_default_factory=True))
    kwargs.setdefault("help", (info.description or "").rstrip("."))
    parser.add_argument(flag, dest=field, **kwargs)


def config_from_args(schema: type[M], args: argparse.Namespace, source: str, **values: Any) -> M:
    """``schema`` from the parsed flags named like its fields (plus ``values``); errors as ConfigError."""
    data = {k: getattr(args, k) for k in schema.model_fields if hasattr(args, k)}
    data.update(values)
    return validate(schema, data, source)


def image_size(text: str) -> int | tuple[int, int]:
    """``112`` or ``448x252``."""
    w, sep, h = text.lower().partition("x")
    if w.isdigit() and (not sep or h.isdigit()):
        return (int(w), int(h)) if sep else int(w)
    raise argparse.ArgumentTypeError(f"expected PX or WxH (e.g. 112 or 448x252), got {text!r}")


def parse_args_with_overrides(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``, accepting ``key=value`` overrides anywhere after the stage (even after flags)."""
    args, extra = parser.parse_known_args(argv)
    bad = [a for a in extra if a.startswith("-") or "=" not in a]
    if bad:
        parser.error(f"unrecognized arguments: {' '.join(bad)}")
    if extra:
        if not hasattr(args, "overrides"):
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        args.overrides = list(args.overrides) + extra
    return args


def guarded(fn: Callable[[argparse.Namespace], int], args: argparse.Namespace) -> int:
    """Run ``fn``; svll's own errors become one line on stderr and exit status 2."""
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    try:
        return fn(args)
    except SvllError as exc:
        if getattr(args, "debug", False):
            raise
        print(f"svll: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        # A full or read-only disk under a writer that is not svll's own (a library's save): one line too.
        if getattr(args, "debug", False) or exc.errno not in DISK_ERRNOS:
            raise
        print(f"svll: error: {write_failed(exc.filename or 'an output', exc)}", file=sys.stderr)
        return 2
    finally:
        _end_process_group()


def _end_process_group() -> None:
    # Under torchrun / accelerate launch, leaving the process group to interpreter shutdown made
    # about one 2-process run in ten abort after training; end it explicitly on every exit path.
    if "torch" not in sys.modules:
        return
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()
