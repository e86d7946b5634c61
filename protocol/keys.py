"""The swarm key: loading it safely and generating it.

Sources, in this order of preference (never the command line: argv is visible to every user
of the machine through ``ps`` and /proc):

1. a key file, refused if its permissions let the group or others read or write it
   (like ssh refuses a private key of mode 0644);
2. the environment variable :data:`ENV_VAR` (``VLSWARM_KEY``).

Both hold the key as text, hex or base64 (standard or URL-safe, padding optional); a file
may also hold the raw 32 bytes. Keys shorter than 16 bytes are refused, and so are keys
that are plainly not random (:func:`check_key_strength`: one byte repeated, such as the
all-zero key a template or ``head -c32 /dev/zero`` leaves behind, a short repeated pattern,
or a handful of distinct byte values): the HMAC would accept them, and anyone could guess them.

``--insecure`` runs use :func:`insecure_key`: a fixed, public key that authenticates
nothing. It exists so a demo can run without set-up, and its use is logged at WARNING.
"""

from __future__ import annotations

import base64
import binascii
import logging
import os
import secrets
import stat
from collections.abc import Mapping
from pathlib import Path
from typing import Final

from .errors import SwarmKeyError
from .signing import MIN_KEY_SIZE

ENV_VAR: Final[str] = "VLSWARM_KEY"
KEY_SIZE: Final[int] = 32
_INSECURE: Final[bytes] = b"vlswarm-INSECURE-public-demo-key"

log = logging.getLogger("vlswarm.keys")

# 16 random bytes have fewer than 8 distinct values with probability 6e-13 (32 random bytes:
# 1e-37): below that, the key was typed or patterned, not drawn.
_MIN_DISTINCT: Final[int] = 8
_MAX_PERIOD: Final[int] = 8  # a key made of one 1..8-byte pattern repeated


def check_key_strength(key: bytes) -> bytes:
    """Return ``key`` if it can be a random key; :class:`SwarmKeyError` saying why not."""
    if len(key) < MIN_KEY_SIZE:
        raise SwarmKeyError(f"key has {len(key)} bytes, at least {MIN_KEY_SIZE} are required")
    if len(set(key)) == 1:
        raise SwarmKeyError(f"weak key: every byte is 0x{key[0]:02x}; use a random key "
                            "(head -c32 /dev/urandom | xxd -p -c64)")
    for period in range(2, _MAX_PERIOD + 1):
        if len(key) >= 2 * period and key == (key[:period] * (len(key) // period + 1))[: len(key)]:
            raise SwarmKeyError(f"weak key: a {period}-byte pattern repeated; use a random key")
    if len(set(key)) < _MIN_DISTINCT:
        raise SwarmKeyError(f"weak key: only {len(set(key))} distinct byte values; use a random key")
    return key


def parse_key(text: str | bytes) -> bytes:
    """Decode a key given as hex or base64 text; :class:`SwarmKeyError` if neither fits or it is weak."""
    key = _decode_text(text)
    if key is None:
        raise SwarmKeyError("key is neither hex nor base64")
    return check_key_strength(key)


def _decode_text(text: str | bytes) -> bytes | None:
    """The key that hex or base64 ``text`` spells, unchecked; None if it is neither."""
    if isinstance(text, bytes):
        try:
            text = text.decode("ascii")
        except UnicodeDecodeError:
            return None
    s = "".join(text.split())
    if not s:
        return None
    # Hex first: every hex string is also valid base64, and hex is what generate_key writes.
    if len(s) % 2 == 0 and all(c in "0123456789abcdefABCDEF" for c in s):
        return bytes.fromhex(s)
    # URL-safe base64 is the standard alphabet with "-_" for "+/".
    padded = (s + "=" * (-len(s) % 4)).replace("-", "+").replace("_", "/")
    try:
        return base64.b64decode(padded.encode("ascii"), validate=True) or None
    except (binascii.Error, ValueError):
        return None


def load_key_file(path: str | os.PathLike[str]) -> bytes:
    """Read a key file; refuse it unless only its owner can read or write it, or if the key is weak."""
    p = Path(path)
    try:
        # Open first and fstat the open file, so the checked file is the one read (no TOCTOU).
        with open(p, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise SwarmKeyError(f"{p}: not a regular file")
            if st.st_mode & (stat.S_IRWXG | stat.S_IRWXO):
                raise SwarmKeyError(
                    f"{p}: permissions {stat.filemode(st.st_mode)} are too open; "
                    f"the key must be readable by its owner only (chmod 600 {p})"
                )
            raw = f.read(4096)
    except OSError as e:
        raise SwarmKeyError(f"{p}: {e.strerror or e}") from e
    key = _decode_text(raw)
    if key is None:
        if len(raw) != KEY_SIZE:  # else a raw binary key, as `head -c32 /dev/urandom` makes
            what = "empty" if not raw.strip() else "neither hex nor base64 nor 32 raw bytes"
            raise SwarmKeyError(f"{p}: key is {what}")
        key = raw
    try:
        return check_key_strength(key)
    except SwarmKeyError as e:
        raise SwarmKeyError(f"{p}: {e}") from None


def load_key(
    key_file: str | os.PathLike[str] | None = None,
    *,
    env: Mapping[str, str] | None = None,
) -> bytes:
    """The swarm key from ``key_file`` if given, else from ``$VLSWARM_KEY``.

    Raises :class:`SwarmKeyError` if neither yields a usable key: a daemon must then refuse
    to start (unless it was given ``--insecure``, see :func:`insecure_key`).
    """
    if key_file is not None:
        return load_key_file(key_file)
    env = os.environ if env is None else env
    value = env.get(ENV_VAR)
    if value:
        return parse_key(value)
    raise SwarmKeyError(f"no swarm key: give a key file or set {ENV_VAR} (hex or base64)")


def generate_key() -> bytes:
    """32 bytes from the OS's CSPRNG."""
    return secrets.token_bytes(KEY_SIZE)


def write_key_file(path: str | os.PathLike[str], key: bytes | None = None) -> bytes:
    """Create ``path`` with mode 0600 holding ``key`` (new if None) as hex; return the key.

    Refuses to overwrite an existing file (O_EXCL), so a running swarm's key is never lost.
    """
    key = generate_key() if key is None else check_key_strength(key)
    try:
        # The mode is given to open(2) so the file is never, even briefly, readable by others.
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as e:
        raise SwarmKeyError(f"{path}: {e.strerror or e}") from e
    with os.fdopen(fd, "w") as f:
        os.fchmod(f.fileno(), 0o600)  # in case the umask was stricter than needed, or odd
        f.write(key.hex() + "\n")
    return key


def insecure_key() -> bytes:
    """The well-known demo key; logs a warning, because it authenticates nothing."""
    log.warning(
        "INSECURE: using the public demo key; anyone can forge states and commands. "
        "Do not fly like this."
    )
    return _INSECURE


def resolve_key(
    key_file: str | os.PathLike[str] | None = None,
    *,
    insecure: bool = False,
    env: Mapping[str, str] | None = None,
) -> bytes:
    """What a daemon or the GCS does at start-up.

    A key file or ``$VLSWARM_KEY`` if there is one (a bad one is an error even with
    ``insecure``: a typo must not silently downgrade a swarm); with neither, raise
    :class:`SwarmKeyError` -- so the program refuses to start -- unless ``insecure``, in
    which case the public demo key is returned and a warning logged.
    """
    env = os.environ if env is None else env
    if key_file is None and not env.get(ENV_VAR) and insecure:
        return insecure_key()
    return load_key(key_file, env=env)
