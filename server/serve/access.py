"""Who may connect and who may change the weather.

A token file is TOML::

    viewer = ["a-long-random-string", "another"]   # may watch
    admin  = ["a-different-long-string"]           # may watch and change the weather

Tokens are compared in constant time against every configured token (no early
exit, so timing tells nothing about how much of a guess was right).
"""

from __future__ import annotations

import hmac
import tomllib
from dataclasses import dataclass
from pathlib import Path

from flatcloud.core.errors import BadInput
from flatcloud.proto import limits


class AccessError(BadInput):
    """A token file is unusable; the message names the file and the problem."""


def _matches(candidate: str, tokens: tuple[bytes, ...]) -> bool:
    given = candidate.encode()
    found = False
    for t in tokens:
        found |= hmac.compare_digest(given, t)
    return found


@dataclass(frozen=True)
class Tokens:
    viewer: tuple[bytes, ...] = ()
    admin: tuple[bytes, ...] = ()

    @classmethod
    def of(cls, viewer=(), admin=()) -> "Tokens":
        return cls(tuple(t.encode() for t in viewer), tuple(t.encode() for t in admin))

    @classmethod
    def load(cls, path: str | Path) -> "Tokens":
        path = Path(path)
        try:
            doc = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise AccessError(f"{path}: no such token file") from None
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise AccessError(f"{path}: not a readable TOML token file ({exc})") from None
        unknown = set(doc) - {"viewer", "admin"}
        if unknown:
            raise AccessError(f"{path}: unknown key(s) {', '.join(sorted(unknown))} (known: viewer, admin)")
        lists = {}
        for key in ("viewer", "admin"):
            values = doc.get(key, [])
            if not isinstance(values, list) or not all(isinstance(v, str) for v in values):
                raise AccessError(f"{path}: {key} must be a list of strings")
            for v in values:
                if len(v) < 16:
                    raise AccessError(f"{path}: a {key} token is shorter than 16 characters; use long random tokens")
                if len(v.encode()) > limits.MAX_TOKEN_BYTES:
                    raise AccessError(f"{path}: a {key} token is longer than {limits.MAX_TOKEN_BYTES} bytes")
            lists[key] = values
        if set(lists["viewer"]) & set(lists["admin"]):
            raise AccessError(f"{path}: a token is both a viewer and an admin token; admin tokens must be distinct")
        if not lists["viewer"] and not lists["admin"]:
            raise AccessError(f"{path}: no tokens at all (nobody could connect)")
        return cls.of(lists["viewer"], lists["admin"])

    def may_view(self, token: str) -> bool:
        return _matches(token, self.viewer + self.admin)

    def may_change(self, token: str) -> bool:
        return bool(self.admin) and _matches(token, self.admin)
