"""Message authentication: HMAC-SHA256 truncated to 128 bits (HMAC-SHA256-128).

Why truncated: an agent state must fit in 64 bytes *including* its tag (docs/design.md: narrow
radio links; the paper's XBee carried 8.5 Hz). A full 32-byte HMAC-SHA256 tag would take half
of that. RFC 2104 section 5 allows truncating an HMAC output to its leftmost bits (no fewer
than half the hash length and no fewer than 80 bits); RFC 4868 standardises exactly this
HMAC-SHA-256-128 for IPsec. A 128-bit tag leaves a forger a 2^-128 chance per attempt, and
verification is constant-time (:func:`hmac.compare_digest`).

What is authenticated: a fixed domain-separation prefix followed by the whole message body
(version, type, sender, every field). The prefix keeps these tags from ever being valid for
another use of the same key material.

Key: the swarm key, at least 16 bytes (32 recommended, as :func:`protocol.keys.generate_key`
makes). Everyone holding it can speak for any sysid: it authenticates membership of the
swarm, not individual agents.
"""

from __future__ import annotations

import hashlib
import hmac
from typing import Final

from .errors import SwarmKeyError

TAG_SIZE: Final[int] = 16
MIN_KEY_SIZE: Final[int] = 16
_DOMAIN: Final[bytes] = b"vlswarm-hmac-v1\x00"


class Signer:
    """Computes and checks HMAC-SHA256-128 tags under one key.

    Keeps an HMAC object already keyed and fed with the domain prefix, and copies it per
    message: this saves re-deriving the inner/outer pads at every one of the thousands of
    messages per second a swarm exchanges.
    """

    __slots__ = ("_base",)

    def __init__(self, key: bytes) -> None:
        if not isinstance(key, bytes | bytearray) or len(key) < MIN_KEY_SIZE:
            raise SwarmKeyError(f"swarm key must be at least {MIN_KEY_SIZE} bytes")
        self._base = hmac.new(bytes(key), _DOMAIN, hashlib.sha256)

    def tag(self, body: bytes) -> bytes:
        """The 16-byte tag of ``body``."""
        h = self._base.copy()
        h.update(body)
        return h.digest()[:TAG_SIZE]

    def verify(self, body: bytes, tag: bytes) -> bool:
        """True if ``tag`` is the tag of ``body`` (constant-time comparison)."""
        return hmac.compare_digest(self.tag(body), tag)


KeyLike = bytes | Signer


def as_signer(key: KeyLike) -> Signer:
    """A :class:`Signer` for ``key`` (raw key bytes or an existing signer)."""
    return key if isinstance(key, Signer) else Signer(key)
