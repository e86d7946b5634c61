"""Zenoh session configuration shared by the onboard peer link and the GCS.

Two ways to configure a session:

* a JSON5 file (``--zenoh-config F``), passed through to Zenoh untouched: peer, client or
  router mode, endpoints, TLS/mTLS, user/password, ACL -- everything Zenoh supports, with
  Zenoh's own documentation. Explicit ``listen``/``connect``/``mode`` given beside the file
  override the file's (so one file can serve a whole team, each agent adding its listener).
* the default: loopback only, peer mode, **multicast scouting off** (it would leak the swarm
  onto every LAN the machine is on, and is unreliable in containers and CI), explicit TCP
  endpoints, fast connection retries so peers started in any order find each other within a
  fraction of a second, and a short transport lease so a crashed peer's liveliness token
  disappears within a few seconds rather than Zenoh's default ten.

The default endpoints follow :func:`loopback_endpoint`: agent ``k`` listens on
``tcp/127.0.0.1:<base+k>`` and connects to every team member's port.

Every session, from a file or not, has Zenoh's shared-memory transport off (see
:func:`make_config`) and a low-pass filter on ``vlswarm/**`` (unless its configuration has
filters of its own): a put larger than :data:`MAX_PAYLOAD` bytes is dropped
by Zenoh on ingress, before any Python code sees it. Our messages are at most 71 bytes; a flood
of 1 MB payloads otherwise cost a Python callback each. A Zenoh too old to have the filter
(before 1.3) runs without it, and the receivers' own size checks refuse (and count) them.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final

from protocol.errors import LinkError

if TYPE_CHECKING:  # zenoh is imported lazily: the codec must not need it
    import zenoh

log = logging.getLogger("vlswarm.zenoh")

DEFAULT_BASE_PORT: Final[int] = 17400
DEFAULT_LEASE_MS: Final[int] = 3000
#: Puts larger than this on ``vlswarm/**`` are dropped by Zenoh itself: well above our largest
#: message (protocol.messages.MAX_SIZE), so a newer version's message still reaches the codec
#: and is refused there, counted, as an unsupported version.
MAX_PAYLOAD: Final[int] = 1024
_LOW_PASS: Final[str] = json.dumps([{
    "id": "vlswarm-max-payload", "flows": ["ingress"], "messages": ["put"],
    "key_exprs": ["vlswarm/**"], "size_limit": MAX_PAYLOAD,
}])


@dataclass(frozen=True)
class ZenohSettings:
    """How to open a Zenoh session.

    ``config_file``: JSON5 Zenoh configuration, passed through (None: the loopback default).
    ``mode``: "peer", "client" or "router"; None keeps the file's (or "peer" by default).
    ``listen``/``connect``: endpoints such as ``tcp/127.0.0.1:17401``; empty keeps the file's.
    ``lease_ms``: transport lease for the default config (how soon a dead peer is dropped).
    ``rate_limits``: ``(key expression, Hz)``: on ingress, at most that many puts per second on
    that key from each transport (each peer session connected to us), the rest dropped by Zenoh
    before any Python code runs (Zenoh's downsampling). Applied in peer mode only: through a
    router every sender shares one transport, and a flood would then crowd out the genuine
    sender's messages instead of the attacker's.
    """

    config_file: str | None = None
    mode: str | None = None
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    lease_ms: int = DEFAULT_LEASE_MS
    rate_limits: tuple[tuple[str, float], ...] = ()


def loopback_endpoint(sysid: int, base_port: int = DEFAULT_BASE_PORT) -> str:
    """The default listening endpoint of agent ``sysid`` on loopback."""
    return f"tcp/127.0.0.1:{base_port + sysid}"


def loopback_settings(
    sysid: int | None, team: Iterable[int], base_port: int = DEFAULT_BASE_PORT
) -> ZenohSettings:
    """Default settings: listen on our own port (if we are an agent), connect to the team's."""
    listen = () if sysid is None else (loopback_endpoint(sysid, base_port),)
    connect = tuple(loopback_endpoint(k, base_port) for k in sorted(set(team)) if k != sysid)
    return ZenohSettings(listen=listen, connect=connect)


_RUST_LOCATION = re.compile(r"\s+at\s+[^\s\]]+\.rs:\d+\.?")
_JSON_ERROR = re.compile(
    r'^JSON error: Message \{ msg: "(?P<msg>.*)", location: Some\(Location \{ line: (?P<line>\d+), '
    r"column: (?P<col>\d+) \}\) \}$"
)
_PEST_AT = re.compile(r"^\s*-->\s*(?P<line>\d+):(?P<col>\d+)")


def zenoh_error_text(e: BaseException | str) -> str:
    """One line of what Zenoh meant: no Rust source path, no caret drawing.

    Zenoh's errors end in `` at /root/.cargo/.../lib.rs:1486.`` and a JSON5 syntax error is a
    six-line picture of the offending line; an operator needs the reason and where.
    """
    text = str(e).strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    where = ""
    reason = ""
    for ln in lines:
        m = _PEST_AT.match(ln)
        if m:
            where = f"line {m['line']}, column {m['col']}"
        elif ln.startswith("="):
            reason = ln.lstrip("= ").strip()
    if not reason:  # not the pest picture: the first line that says something
        reason = next((ln for ln in lines if not set(ln) <= set("|^- ")), text) if lines else text
    reason = _RUST_LOCATION.sub("", reason).strip()
    m = _JSON_ERROR.match(reason)
    if m:
        reason, where = m["msg"].replace('\\"', '"'), f"line {m['line']}, column {m['col']}"
    reason = reason.rstrip(".") or type(e).__name__
    return f"{reason} ({where})" if where else reason


def make_config(settings: ZenohSettings) -> zenoh.Config:
    """Build the ``zenoh.Config`` for ``settings``; :class:`LinkError` if it is unusable."""
    import zenoh

    try:
        if settings.config_file is not None:
            if not os.path.isfile(settings.config_file):
                raise LinkError(f"zenoh config {settings.config_file}: no such file")
            conf = zenoh.Config.from_file(settings.config_file)
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(settings.mode or "peer"))
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5(
                "connect/retry",
                '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}',
            )
            conf.insert_json5("transport/link/tx/lease", str(int(settings.lease_ms)))
        if settings.mode is not None and settings.config_file is not None:
            conf.insert_json5("mode", json.dumps(settings.mode))
        if settings.listen:
            conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
        if settings.connect:
            conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    except LinkError:
        raise
    except Exception as e:  # zenoh raises ZError for a bad file or value
        raise LinkError(f"invalid zenoh configuration: {zenoh_error_text(e)}") from None
    # Zenoh's shared memory between processes on one host: our messages are at most 71 bytes, so
    # it gains nothing, and a keyless local peer flooding 1 MB payloads made the receiver hold
    # 21.6 MB of shared-memory buffers for good (3.2 MB without it: bench/hostile.py).
    # Set over a configuration file's too: an agent's session carries only our messages.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    _add_low_pass(conf)
    if settings.rate_limits:
        _add_rate_limits(conf, settings.rate_limits)
    return conf


def _add_rate_limits(conf: zenoh.Config, limits: tuple[tuple[str, float], ...]) -> None:
    """Zenoh downsampling rules (per transport and key) beside the configuration's own."""
    try:
        if json.loads(conf.get_json("mode")) != "peer":
            return
        rules = json.loads(conf.get_json("downsampling")) or []
        rules.append({"id": "vlswarm-rate-limits", "flows": ["ingress"], "messages": ["put"],
                      "rules": [{"key_expr": k, "freq": float(hz)} for k, hz in limits]})
        conf.insert_json5("downsampling", json.dumps(rules))
    except Exception as e:  # a Zenoh without downsampling: every put reaches the callbacks
        log.debug("no zenoh rate limits: %s", zenoh_error_text(e))


def _add_low_pass(conf: zenoh.Config) -> None:
    """Zenoh's own size filter on our keys, unless the configuration has its own filters."""
    try:
        if json.loads(conf.get_json("low_pass_filter")):
            return
        conf.insert_json5("low_pass_filter", _LOW_PASS)
    except Exception as e:  # a Zenoh without the filter: the receivers' size checks remain
        log.debug("no zenoh low-pass filter: %s", zenoh_error_text(e))


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Open a Zenoh session (use it as a context manager); :class:`LinkError` on failure."""
    import zenoh

    conf = make_config(settings)
    try:
        return zenoh.open(conf)
    except Exception as e:
        raise LinkError(f"cannot open zenoh session: {zenoh_error_text(e)}") from None


_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe", "serial", "vsock"})
_IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})


def preflight(settings: ZenohSettings) -> None:
    """Check ``settings`` as far as can be done without being seen on the network.

    What a program that talks to something else first (the autopilot) calls, so that a bad
    Zenoh config is refused before anything was sent: the JSON5 and its values (parsed), every
    endpoint (a protocol Zenoh has, an IP endpoint's port in 0..65535), each TCP listening
    port free (bound and released, never listened on), and a session opened and closed on the
    configuration with its endpoints replaced by an ephemeral loopback listener. Opening the
    real endpoints would not do: peers and ground stations connect to the pre-flight session
    as if it were the daemon, and lose it a moment later. :class:`LinkError` (one line).
    """
    import zenoh

    conf = make_config(settings)
    try:
        mode = json.loads(conf.get_json("mode"))
        listen = _endpoints(json.loads(conf.get_json("listen/endpoints")), mode)
        connect = _endpoints(json.loads(conf.get_json("connect/endpoints")), mode)
    except Exception as e:
        raise LinkError(f"invalid zenoh configuration: {zenoh_error_text(e)}") from None
    for ep in connect:
        _check_endpoint(ep, listening=False)
    for ep in listen:
        _check_endpoint(ep, listening=True)
    try:
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
        conf.insert_json5("connect/endpoints", "[]")
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        session = zenoh.open(conf)
    except Exception as e:
        raise LinkError(f"cannot open zenoh session: {zenoh_error_text(e)}") from None
    try:
        session.close()
    except Exception as e:  # nothing was declared; a failing close changes nothing
        log.debug("preflight close: %s", e)


def _endpoints(value: object, mode: str) -> list[str]:
    """A config's endpoint list: a list, or a per-mode table {router: [...], peer: [...]}."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(v) for v in value] if isinstance(value, list) else []


def _check_endpoint(ep: str, *, listening: bool) -> None:
    """LinkError naming ``ep`` if Zenoh would refuse it, or (listening) its TCP port is taken."""
    import socket

    locator = ep.split("#", 1)[0].split("?", 1)[0]
    proto, sep, address = locator.partition("/")
    if not sep or proto not in _PROTOCOLS:
        raise LinkError(f"endpoint {ep!r}: unknown protocol {proto!r} (tcp, udp, tls, quic, ws, ...)")
    if proto not in _IP_PROTOCOLS:
        return
    host, colon, port_text = address.rpartition(":")
    if not colon or not host or not (port_text.isascii() and port_text.isdigit()) or int(port_text) > 65535:
        raise LinkError(f"endpoint {ep!r}: invalid port {port_text!r} (0..65535)")
    if not listening or proto not in ("tcp", "tls", "ws") or int(port_text) == 0:
        return
    host = host.strip("[]")
    try:
        infos = socket.getaddrinfo(host, int(port_text), type=socket.SOCK_STREAM)
    except OSError as e:
        raise LinkError(f"endpoint {ep!r}: {e.strerror or e}") from None
    family, kind, _, _, addr = infos[0]
    with socket.socket(family, kind) as probe:
        # Bound, never listened on: nobody can connect to it in the meantime.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(addr)
        except OSError as e:
            raise LinkError(f"endpoint {ep!r}: {e.strerror or e}") from None


def loopback_config_text(
    listen: Iterable[str] = (), connect: Iterable[str] = (), mode: str = "peer", lease_ms: int = DEFAULT_LEASE_MS
) -> str:
    """A Zenoh JSON5 config with the loopback defaults and these endpoints, for ``--zenoh-config``.

    What the demo writes for each daemon and for operators who join it (``zenoh.json5``):
    multicast scouting off, fast connection retries, a short lease, explicit endpoints.
    """
    conf = {
        "mode": mode,
        "listen": {"endpoints": list(listen)},
        "connect": {
            "endpoints": list(connect),
            "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5},
        },
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": int(lease_ms)}}},
    }
    return json.dumps(conf, indent=2) + "\n"


def undeclare_all(entities: list) -> None:
    """Undeclare Zenoh publishers, subscribers and tokens, newest first, and empty the list.

    Errors are ignored: at shut-down the session may already be closed, and then there is
    nothing left to release.
    """
    while entities:
        ent = entities.pop()
        try:
            ent.undeclare()
        except Exception as e:  # already closed with its session
            log.debug("undeclare: %s", e)
