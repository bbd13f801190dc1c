"""One root for every error a command reports, each class mapped to its exit code once.

Library modules raise these; :mod:`flatcloud.commands` prints the message and
exits with ``exit_code`` (the README's table: 1 failure, 2 bad input, 3 could
not connect or refused by the server, 4 could not listen).
"""

from __future__ import annotations

EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_BAD_INPUT = 2
EXIT_UNREACHABLE = 3
EXIT_CANNOT_LISTEN = 4
EXIT_INTERRUPTED = 130


class FlatcloudError(Exception):
    """Something went wrong that the message explains; no traceback is shown."""

    exit_code = EXIT_FAILURE


class Failure(FlatcloudError):
    """The run failed (a replica that ended invalid, a GL error, ...)."""

    exit_code = EXIT_FAILURE


class BadInput(FlatcloudError, ValueError):
    """Something the user gave (a flag, a file) cannot be used; nothing has started."""

    exit_code = EXIT_BAD_INPUT


class Unreachable(FlatcloudError):
    """A server could not be reached (closed port, name that does not resolve, timeout)."""

    exit_code = EXIT_UNREACHABLE


class Refused(FlatcloudError):
    """A server answered but refused (UNAUTHORIZED, a version it does not speak, full, a change it will not apply)."""

    exit_code = EXIT_UNREACHABLE


class CannotListen(FlatcloudError):
    """The server could not listen (the address is in use or cannot be bound)."""

    exit_code = EXIT_CANNOT_LISTEN


class MissingExtra(FlatcloudError):
    """An optional dependency is not installed; the message names the extra that brings it."""

    exit_code = EXIT_FAILURE


def require_extra(extra: str, *modules: str) -> None:
    """Raise :class:`MissingExtra` naming ``pip install 'flatcloud[extra]'`` unless every module can be imported."""
    from importlib.util import find_spec

    missing = [m for m in modules if find_spec(m) is None]
    if missing:
        raise MissingExtra(f"{', '.join(missing)} is not installed; install the {extra!r} extra: pip install 'flatcloud[{extra}]'")
