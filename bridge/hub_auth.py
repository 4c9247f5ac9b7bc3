"""Who may join the embedded hub: a per-hub secret in a file only its user can read.

A hub makes a secret of 256 random bits when it starts and writes it to
:func:`secret_path` (``hub-<port>.secret`` in a folder of mode 0700, the file of mode 0600); it
removes the file when it stops. A client of the same user reads it there (it never travels on
a command line, in the environment or in a log) and proves that it knows it at the WebSocket
handshake: its request carries a fresh random nonce (:data:`NONCE_HEADER`) and
HMAC-SHA256(secret, nonce) (:data:`PROOF_HEADER`). The hub refuses, logs and counts a handshake
without a valid proof, with a nonce it has seen before (a replayed handshake), or with an
``Origin`` header (browsers send one; our clients do not), and serves nothing but the bus (no
HTTP files). The hub proves itself in turn: its 101 response carries HMAC-SHA256(secret, "hub "
+ nonce) (:data:`HUB_PROOF_HEADER`), and a client refuses a hub without it (another process
that took the port first: an impostor).

The folder is ``$TIVA_HIL_STATE_DIR``, else ``$XDG_RUNTIME_DIR/tiva-hil``, else
``~/.local/state/tiva-hil``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from pathlib import Path
from typing import Final

from protocols.errors import TivaHilError

__all__ = [
    "HUB_PROOF_HEADER",
    "NONCE_HEADER",
    "PROOF_HEADER",
    "HubAuthError",
    "client_headers",
    "create_secret",
    "hub_proof",
    "proof",
    "read_secret",
    "read_secret_file",
    "remove_secret",
    "secret_path",
    "state_folder",
    "write_secret_file",
]

NONCE_HEADER: Final = "X-Tiva-Hil-Nonce"
PROOF_HEADER: Final = "X-Tiva-Hil-Proof"
#: the hub's answer in its 101 response: HMAC-SHA256(secret, "hub " + the client's nonce)
HUB_PROOF_HEADER: Final = "X-Tiva-Hil-Hub-Proof"
SECRET_BYTES: Final = 32


class HubAuthError(TivaHilError, PermissionError):
    """A secret file that is missing, or that others could read or write (names the file)."""


def state_folder() -> Path:
    """The folder of this user's secret files (see the module docstring)."""
    if "TIVA_HIL_STATE_DIR" in os.environ:
        return Path(os.environ["TIVA_HIL_STATE_DIR"])
    if "XDG_RUNTIME_DIR" in os.environ:
        return Path(os.environ["XDG_RUNTIME_DIR"]) / "tiva-hil"
    return Path.home() / ".local" / "state" / "tiva-hil"


def secret_path(port: int) -> Path:
    """Where the secret of the hub on ``port`` lives."""
    return state_folder() / f"hub-{port}.secret"


def create_secret(port: int) -> bytes:
    """A new secret for the hub on ``port``, written to :func:`secret_path` (mode 0600)."""
    secret = secrets.token_bytes(SECRET_BYTES)
    write_secret_file(secret_path(port), secret)
    return secret


def write_secret_file(path: Path, secret: bytes) -> None:
    """Write ``secret`` (hex) to a new file ``path`` of mode 0600, its folder made 0700 if it
    is new; a stale file there is replaced."""
    folder = path.parent
    if not folder.exists():
        folder.mkdir(mode=0o700, parents=True)
    elif folder == state_folder() and stat.S_IMODE(folder.stat().st_mode) & 0o077:
        os.chmod(folder, 0o700)
    path.unlink(missing_ok=True)  # a stale file of a process that was killed
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as f:
        f.write(secret.hex() + "\n")


def read_secret_file(path: Path, what: str, missing: str = "") -> bytes:
    """The secret in file ``path`` (hex, as :func:`write_secret_file` writes it).

    Raises
    ------
    HubAuthError
        No such file (``missing`` says what that means), a file that others may read or write
        or that is not the user's, or one that holds no hex secret; the message names ``what``
        and the file.
    """
    try:
        info = path.lstat()
    except FileNotFoundError:
        raise HubAuthError(f"{what}: {path} does not exist{missing}") from None
    if not stat.S_ISREG(info.st_mode) or info.st_uid != os.getuid():
        raise HubAuthError(f"{what}: {path} is not a file of this user")
    if stat.S_IMODE(info.st_mode) & 0o077:
        raise HubAuthError(
            f"{what}: {path} has mode {stat.S_IMODE(info.st_mode):04o}, must be 0600"
        )
    try:
        return bytes.fromhex(path.read_text(encoding="ascii").strip())
    except (ValueError, UnicodeDecodeError):
        raise HubAuthError(f"{what}: {path} does not hold a hex secret") from None


def read_secret(port: int) -> bytes:
    """The secret of the hub on ``port`` (:func:`read_secret_file`: no such file means no hub
    of this user on that port)."""
    return read_secret_file(
        secret_path(port), "hub secret", f" (no hub of this user on port {port})"
    )


def remove_secret(port: int) -> None:
    secret_path(port).unlink(missing_ok=True)


def proof(secret: bytes, nonce: str) -> str:
    """HMAC-SHA256 of the nonce under the secret, hex."""
    return hmac.new(secret, nonce.encode("ascii"), hashlib.sha256).hexdigest()


def hub_proof(secret: bytes, nonce: str) -> str:
    """The hub's proof to a client that sent ``nonce``: that it is the hub of the secret file,
    not a process that took the port first (keyed apart from the client's own proof)."""
    return proof(secret, "hub " + nonce)


def client_headers(port: int) -> dict[str, str]:
    """The handshake headers of a client of the hub on ``port`` (a fresh nonce each time)."""
    nonce = secrets.token_hex(16)
    return {NONCE_HEADER: nonce, PROOF_HEADER: proof(read_secret(port), nonce)}
