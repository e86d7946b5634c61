"""vlswarm wire protocol: signed compact messages, the Zenoh key space, swarm keys.

Depends on nothing else of vlswarm. The codec (:mod:`protocol.messages`,
:mod:`protocol.freshness`) is pure; only :mod:`protocol.shared.zenoh_session` and
:mod:`protocol.commander` touch Zenoh, and import it lazily.
"""

from .errors import REASONS, CodecError, KeyspaceError, LinkError, ProtocolError, SwarmKeyError, VlswarmError
from .freshness import Freshness, FreshnessConfig, Receiver
from .messages import (
    STATE_SIZE,
    STATUS_SIZE,
    VERSION,
    Ack,
    AckResult,
    AgentState,
    CommandCode,
    Event,
    EventCode,
    Health,
    Message,
    MsgType,
    OperatorCommand,
    Status,
    decode,
    encode,
)
from .signing import TAG_SIZE, Signer

__all__ = [
    "REASONS",
    "STATE_SIZE",
    "STATUS_SIZE",
    "TAG_SIZE",
    "VERSION",
    "Ack",
    "AckResult",
    "AgentState",
    "CodecError",
    "CommandCode",
    "Event",
    "EventCode",
    "Freshness",
    "FreshnessConfig",
    "Health",
    "KeyspaceError",
    "LinkError",
    "Message",
    "MsgType",
    "OperatorCommand",
    "ProtocolError",
    "Receiver",
    "Signer",
    "Status",
    "SwarmKeyError",
    "VlswarmError",
    "decode",
    "encode",
]
