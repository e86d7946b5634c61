"""The Zenoh key space of a swarm (DESIGN.md, "Zenoh key space and messages").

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
# Zenoh reserves '*', '$', '?', '#' and '/' has structure: keep swarm names to a safe alphabet.
_SWARM_RE = re.compile(r"^[A-Za-z0-9_.-]{1,64}$")


def check_swarm(swarm: str) -> str:
    """Return ``swarm`` if it is a valid swarm name, else raise :class:`KeyspaceError`."""
    if not isinstance(swarm, str) or not _SWARM_RE.match(swarm):
        raise KeyspaceError(f"invalid swarm name {swarm!r} (use 1-64 of A-Z a-z 0-9 _ . -)")
    return swarm


def _check_sysid(sysid: int) -> int:
    if not isinstance(sysid, int) or not 1 <= sysid <= 255:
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


def sysid_of(key: str) -> int:
    """The sysid that ends a per-agent key (``.../state/7`` -> 7); :class:`KeyspaceError`."""
    tail = str(key).rsplit("/", 1)[-1]
    if not tail.isdigit() or not 1 <= int(tail) <= 255:
        raise KeyspaceError(f"no sysid at the end of key {key!r}")
    return int(tail)
