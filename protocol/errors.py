"""Exceptions of the protocol layer.

The codec raises exactly one exception class, :class:`CodecError`, whose ``reason`` says why
a payload was refused. Receivers count rejections per reason, so the set of reasons is
closed and small (see :data:`REASONS`); the daemon's status and the report's ``rejected``
section are keyed by them.
"""

from __future__ import annotations

from typing import Final

#: Why a payload was refused, in the order the checks run.
#: - ``decode``: not a well-formed message of a known version/type/size/field range.
#: - ``auth``: the HMAC tag does not verify under the swarm key (forged, corrupted, wrong key).
#: - ``foreign``: authenticated, but its sender is not a member of the configured team.
#: - ``future``: its timestamp is ahead of the receiver's clock by more than the allowed skew.
#: - ``stale``: its timestamp is older than the staleness limit.
#: - ``replay``: not newer than the last message accepted from the same sender and stream.
REASONS: Final[tuple[str, ...]] = ("decode", "auth", "foreign", "future", "stale", "replay")

#: The count the daemon adds to its Status next to the peer link's: fields of its autopilot's
#: telemetry refused as impossible (NaN/inf, sentinels, beyond the airframe, jumps;
#: onboard/adapters/telemetry.py). Not a codec reason: no CodecError carries it.
TELEMETRY: Final[str] = "telemetry"
#: What a Status's ``rejected`` counts, in its wire order.
STATUS_REASONS: Final[tuple[str, ...]] = (*REASONS, TELEMETRY)


class VlswarmError(Exception):
    """The root of every error vlswarm raises of its own (here because every package may import
    :mod:`protocol`): ``except VlswarmError`` catches ours and nothing else's."""


class ProtocolError(VlswarmError):
    """Base class of every error raised by :mod:`protocol`."""


class CodecError(ProtocolError):
    """A payload was refused; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        if reason not in REASONS:
            # A typo here would silently create a new counter; fail loudly in development.
            raise ValueError(f"unknown CodecError reason {reason!r}")
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


class SwarmKeyError(ProtocolError):
    """The swarm key could not be loaded (missing, unsafe permissions, malformed, too short)."""


class KeyspaceError(ProtocolError, ValueError):
    """A swarm name or Zenoh key does not follow the vlswarm key space."""


class LinkError(ProtocolError):
    """A Zenoh session could not be configured or opened."""
