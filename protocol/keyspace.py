"""The Zenoh key space of a swarm (docs/design.md, "Interfaces others rely on").

``vlswarm/<swarm>/state/<sysid>``   agent state, 10 Hz, best effort
``vlswarm/<swarm>/alive/<sysid>``   liveliness token (membership)
``vlswarm/<swarm>/cmd``             operator commands
``vlswarm/<swarm>/ack/<sysid>``     an agent's replies to commands
``vlswarm/<swarm>/event/<sysid>``   phase changes, warnings
``vlswarm/<swarm>/status/<sysid>``  health for the operator (mode, armed, rejections), ~1 Hz
"""

from __future__ import annotations

import re
from typing import Final

from .errors import KeyspaceError

ROOT: Final[str] = "vlswarm"
#: The one rule for a swarm (team) name, used by the mission loader, the GCS and the peer link.
#: Zenoh reserves '*', '$', '?', '#', '/' has structure and ':' / '@' / spaces are trouble in
#: selectors and shells: keep names to a safe ASCII alphabet. ``\Z``, not ``$``: ``$`` would
#: let a trailing newline through.
SWARM_RULE: Final[str] = "1-64 of A-Z a-z 0-9 _ . -"
_SWARM_RE = re.compile(r"[A-Za-z0-9_.-]{1,64}\Z")
SYSID_MIN: Final[int] = 1
SYSID_MAX: Final[int] = 255


def check_swarm(swarm: str) -> str:
    """Return ``swarm`` if it is a valid swarm name, else raise :class:`KeyspaceError`."""
    if not isinstance(swarm, str) or not _SWARM_RE.match(swarm):
        raise KeyspaceError(f"invalid swarm name {swarm!r} (use {SWARM_RULE})")
    return swarm


def _check_sysid(sysid: int) -> int:
    if not isinstance(sysid, int) or isinstance(sysid, bool) or not SYSID_MIN <= sysid <= SYSID_MAX:
        raise KeyspaceError(f"sysid must be an int in 1..255, got {sysid!r}")
    return sysid


def prefix(swarm: str) -> str:
    """``vlswarm/<swarm>``."""
    return f"{ROOT}/{check_swarm(swarm)}"


def state_key(swarm: str, sysid: int) -> str:
    """Key of one agent's state."""
    return f"{prefix(swarm)}/state/{_check_sysid(sysid)}"


def alive_key(swarm: str, sysid: int) -> str:
    """Key of one agent's liveliness token."""
    return f"{prefix(swarm)}/alive/{_check_sysid(sysid)}"


def cmd_key(swarm: str) -> str:
    """Key of operator commands."""
    return f"{prefix(swarm)}/cmd"


def ack_key(swarm: str, sysid: int) -> str:
    """Key of one agent's command acknowledgements."""
    return f"{prefix(swarm)}/ack/{_check_sysid(sysid)}"


def event_key(swarm: str, sysid: int) -> str:
    """Key of one agent's events."""
    return f"{prefix(swarm)}/event/{_check_sysid(sysid)}"


def status_key(swarm: str, sysid: int) -> str:
    """Key of one agent's status (health for the operator)."""
    return f"{prefix(swarm)}/status/{_check_sysid(sysid)}"


def status_all(swarm: str) -> str:
    """Selector of every agent's status."""
    return f"{prefix(swarm)}/status/*"


def state_all(swarm: str) -> str:
    """Selector of every agent's state."""
    return f"{prefix(swarm)}/state/*"


def alive_all(swarm: str) -> str:
    """Selector of every liveliness token."""
    return f"{prefix(swarm)}/alive/*"


def ack_all(swarm: str) -> str:
    """Selector of every agent's acks."""
    return f"{prefix(swarm)}/ack/*"


def event_all(swarm: str) -> str:
    """Selector of every agent's events."""
    return f"{prefix(swarm)}/event/*"


def parse_sysid(text: object) -> int | None:
    """``text`` as a sysid in its canonical form (``"7"``), or None; never raises.

    Key expressions arrive from anyone on the Zenoh network, so the parse is strict: ASCII
    digits only (``str.isdigit`` admits '²' and ``int`` reads '٢' as 2), no sign, no spaces,
    no leading zero (``"007"`` is not a key we publish: accepting it would give one sysid two
    names), and 1..255.
    """
    if not isinstance(text, str) or not 1 <= len(text) <= 3:
        return None
    if not (text.isascii() and text.isdigit()) or text[0] == "0":
        return None
    v = int(text)
    return v if SYSID_MIN <= v <= SYSID_MAX else None


def try_sysid_of(key: object) -> int | None:
    """The sysid that ends a per-agent key, or None: what a Zenoh callback should call."""
    try:
        tail = str(key).rsplit("/", 1)[-1]
    except Exception:  # a hostile object's __str__: not a key
        return None
    return parse_sysid(tail)


def sysid_of(key: str) -> int:
    """The sysid that ends a per-agent key (``.../state/7`` -> 7); :class:`KeyspaceError` only.

    See :func:`parse_sysid` for what is accepted; callbacks may prefer :func:`try_sysid_of`.
    """
    sysid = try_sysid_of(key)
    if sysid is None:
        raise KeyspaceError(f"no sysid at the end of key {key!r}")
    return sysid
