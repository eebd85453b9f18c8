"""svll's error types.

Every error a user can cause (a bad config, a bad record, a missing file) is one of these, so the
CLI can print one clear line and exit with status 2 instead of a traceback.
"""

from __future__ import annotations


class SvllError(Exception):
    """Base class of every error svll raises on purpose."""


class ConfigError(SvllError):
    """A configuration file or override is invalid (the message names the key)."""


class DataError(SvllError):
    """A data record is invalid.

    Args:
        reason: what is wrong.
        file: the file the record came from, if known.
        record: the 0-based index of the record in that file, if known.
        field: the offending field (dotted path such as ``messages.3.content``), if known.
    """

    def __init__(
        self,
        reason: str,
        *,
        file: str | None = None,
        record: int | None = None,
        field: str | None = None,
    ) -> None:
        self.reason = reason
        self.file = file
        self.record = record
        self.field = field
        where = []
        if file is not None:
            where.append(str(file))
        if record is not None:
            where.append(f"record {record}")
        if field is not None:
            where.append(f"field {field!r}")
        prefix = ": ".join([", ".join(where)]) + ": " if where else ""
        super().__init__(f"{prefix}{reason}")


class ActionParseError(SvllError, ValueError):
    """A text could not be parsed as an action (strict entry point only)."""


class ActionTypeError(SvllError, TypeError):
    """A value given as action text is not a string (e.g. a policy's output): an error, never an invalid action."""


class PolicyApiError(SvllError):
    """A policy's backend failed a request after its retries (an HTTP error, a reply that is not a chat
    completion with a message); the message names the request (model, endpoint, episode and step) and the reply."""


class ModelLoadError(SvllError):
    """A model or processor could not be loaded from the given path or hub id."""


class OutputError(SvllError, OSError):
    """An output cannot be written (an unwritable place, a full disk); the message names the path.

    An :class:`OSError` too, so code that catches the writer's own errors keeps catching them.
    """
