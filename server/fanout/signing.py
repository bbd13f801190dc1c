"""Origin signatures on NATS: a relay serves only what its weather's origin published.

Theory of operation
-------------------
Anyone who may publish on ``flatcloud.<weather>.>`` could otherwise feed
every relay viewer: a keyframe of their own (with a correct atlas hash), a
meta whose epoch starves viewers, an ``Error`` frame.  So the origin signs
each message with Ed25519 (PyCA ``cryptography``) and a relay holds only the
public key: it can check, never forge.  One key pair per weather:

* the origin: ``serve --nats URL --nats-signing-key FILE`` (a PEM PKCS#8
  private key, mode 600);
* each relay: ``relay --nats-verify-key FILE`` (the PEM public key).

Make a pair with ``openssl genpkey -algorithm ed25519 -out W.key && chmod 600
W.key && openssl pkey -in W.key -pubout -out W.pub``.

The signature (header ``Flatcloud-Signature``, base64) covers a domain tag,
the subject, the headers ``Flatcloud-Epoch``, ``-Tick``, ``-Base`` and
``-Weather`` and the payload (:func:`signed_bytes`), so a message cannot be
moved to another subject, tick or epoch.  What a signature cannot stop is
the replay of an authentic old message (JetStream retains them, and anyone
who may publish can send one again).  Epochs order those away: the origin's
epoch only grows (a counter kept with its checkpoints, see
``CheckpointWriter.next_epoch``), and a relay ignores every message of an
epoch older than the one it serves.  Inside one epoch, a replayed delta or
keyframe is older than what the relay holds and is dropped by the ring.
"""

from __future__ import annotations

import base64
import binascii
import os
import stat
from pathlib import Path
from typing import Mapping

from flatcloud.core.errors import BadInput

H_SIGNATURE = "Flatcloud-Signature"
_SIGNED_HEADERS = ("Flatcloud-Epoch", "Flatcloud-Tick", "Flatcloud-Base", "Flatcloud-Weather")
_DOMAIN = b"flatcloud-nats-v1\n"
MAX_KEY_FILE_BYTES = 16 << 10


class SigningKeyError(BadInput):
    """A signing or verifying key file cannot be used; the message names the file and why."""


def signed_bytes(subject: str, headers: Mapping[str, str], data: bytes) -> bytes:
    """What the signature covers: the domain tag, the subject, the routing headers (absent: empty), the payload."""
    fields = [subject] + [headers.get(h, "") for h in _SIGNED_HEADERS]
    return _DOMAIN + "\n".join(fields).encode() + b"\n" + bytes(data)


def _read_key_file(path: str | Path, private: bool) -> bytes:
    path = Path(path)
    what = "signing" if private else "verify"
    try:
        st = path.stat()
        if not stat.S_ISREG(st.st_mode):
            raise SigningKeyError(f"{path}: a {what} key must be a regular file")
        if private and st.st_mode & 0o077:
            raise SigningKeyError(f"{path}: the signing key is readable or writable by others (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
        if st.st_size > MAX_KEY_FILE_BYTES:
            raise SigningKeyError(f"{path}: {st.st_size} bytes is no {what} key (a PEM key is a few hundred bytes)")
        return path.read_bytes()
    except FileNotFoundError:
        raise SigningKeyError(f"{path}: no such {what} key file") from None
    except OSError as exc:
        raise SigningKeyError(f"{path}: cannot read the {what} key: {exc.strerror}") from None


def write_key_pair(folder: str | Path, name: str = "weather", private=None) -> tuple[Path, Path]:
    """A new signing key ``folder/NAME.key`` (PEM PKCS#8, created mode 600 before the key is in it) and its public
    key ``folder/NAME.pub`` (PEM SubjectPublicKeyInfo); ``private``: that key instead of a new Ed25519 one."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    private = private if private is not None else Ed25519PrivateKey.generate()
    key, pub = Path(folder) / f"{name}.key", Path(folder) / f"{name}.pub"
    fd = os.open(key, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        os.fchmod(f.fileno(), 0o600)             # an existing file keeps its mode under O_CREAT
        f.write(private.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()))
    pub.write_bytes(private.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    return key, pub


class Signer:
    """The origin's private key: signs each message it publishes."""

    def __init__(self, path: str | Path) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
        from cryptography.hazmat.primitives.serialization import load_pem_private_key

        try:
            key = load_pem_private_key(_read_key_file(path, True), password=None)
        except (ValueError, TypeError) as exc:
            raise SigningKeyError(f"{path}: not an unencrypted PEM private key ({exc})") from None
        if not isinstance(key, Ed25519PrivateKey):
            raise SigningKeyError(f"{path}: a {type(key).__name__.removesuffix('PrivateKey') or 'other'} key; the signing key is Ed25519 "
                            "(openssl genpkey -algorithm ed25519)")
        self._key = key

    def headers(self, subject: str, headers: dict[str, str], data: bytes) -> dict[str, str]:
        """``headers`` with the signature of the message added."""
        sig = self._key.sign(signed_bytes(subject, headers, data))
        return {**headers, H_SIGNATURE: base64.b64encode(sig).decode()}


class Verifier:
    """A relay's public key: tells the origin's messages from anyone else's."""

    def __init__(self, path: str | Path) -> None:
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
        from cryptography.hazmat.primitives.serialization import load_pem_public_key

        try:
            key = load_pem_public_key(_read_key_file(path, False))
        except (ValueError, TypeError) as exc:
            raise SigningKeyError(f"{path}: not a PEM public key ({exc})") from None
        if not isinstance(key, Ed25519PublicKey):
            raise SigningKeyError(f"{path}: not an Ed25519 public key (openssl pkey -in W.key -pubout -out W.pub)")
        self._key = key

    def why_not(self, subject: str, headers: Mapping[str, str], data: bytes) -> str | None:
        """None when the origin signed this message; else why it is refused (for the log)."""
        from cryptography.exceptions import InvalidSignature

        text = headers.get(H_SIGNATURE)
        if text is None:
            return "no signature"
        try:
            sig = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            return "a signature that is not base64"
        if len(sig) != 64:
            return f"a signature of {len(sig)} bytes, not 64"
        try:
            self._key.verify(sig, signed_bytes(subject, headers, data))
        except InvalidSignature:
            return "a signature that does not verify"
        return None
