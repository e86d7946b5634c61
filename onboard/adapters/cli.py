"""``vl-onboard``: the companion daemon beside one autopilot.

Everything the operator can get wrong (mission file, URL, key, Zenoh config, sysid) is
checked before a byte goes to the autopilot, and refused with one line naming the problem
(exit status 2). The daemon opens Zenoh only once it has heard its autopilot, so a Zenoh config
file is checked here first (:func:`protocol.shared.zenoh_session.preflight`: parsed, its endpoints and
listening ports checked, a session opened and closed on an ephemeral loopback port): a bad
endpoint or a taken port must not surface after HEARTBEATs and PARAM_SETs went out.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from pathlib import Path

from onboard.adapters.mavlink_link import LinkConfig, MavlinkUrlError, check_url
from onboard.mission import MissionError, load
from protocol.errors import LinkError, ProtocolError, SwarmKeyError
from protocol.keys import resolve_key
from protocol.shared.cliargs import OneLineParser, positive, sysid
from protocol.shared.zenoh_session import ZenohSettings, preflight

log = logging.getLogger("vlswarm.onboard")


def _url(text: str) -> str:
    try:
        return check_url(text)
    except MavlinkUrlError as e:
        raise argparse.ArgumentTypeError(str(e).removeprefix(f"--mavlink {text!r}: ")) from None


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog="vl-onboard", description="vlswarm companion daemon: flies one aircraft of the team")
    p.add_argument("--mission", required=True, metavar="FILE", help="mission file (TOML)")
    p.add_argument("--mavlink", required=True, type=_url, metavar="URL",
                   help="the autopilot, as pymavlink takes it: tcp:127.0.0.1:5760, udp:0.0.0.0:14550, "
                        "udpout:HOST:PORT, /dev/ttyUSB0,57600")
    p.add_argument("--sysid", type=sysid, default=None, help="the autopilot's sysid (default: its heartbeat's)")
    p.add_argument("--key-file", default=None, metavar="F", help="swarm key file (or $VLSWARM_KEY)")
    p.add_argument("--insecure", action="store_true", help="no key: use the public demo key (never in flight)")
    p.add_argument("--zenoh-config", default=None, metavar="F", help="Zenoh JSON5 config (default: loopback)")
    p.add_argument("--log-dir", default=None, metavar="D", help="tick log, events, MAVLink tlog and summary")
    p.add_argument("--gcs-sysid", type=sysid, default=255,
                   help="source sysid of our MAVLink (the autopilot's MAV_GCS_SYSID, for its GCS failsafe)")
    p.add_argument("--allow-no-failsafe", action="store_true",
                   help="fly even if the autopilot's GCS failsafe would not act when vl-onboard dies "
                        "(FS_GCS_ENABL 0, FS_LONG_ACTN 0, ...): loud warnings instead of a refusal")
    p.add_argument("--connect-timeout", type=positive, default=60.0, metavar="S",
                   help="give up if the autopilot is not heard within S seconds")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def main(args: argparse.Namespace) -> int:
    """Check everything, then fly until SIGINT/SIGTERM."""
    from onboard.adapters.daemon import EXIT_BOUND_S, Daemon, DaemonConfig, DaemonError, PreflightError

    prog = "vl-onboard"
    try:
        mission = load(args.mission)
    except MissionError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    if args.sysid is not None and args.sysid not in mission.team.sysids:
        print(f"{prog}: --sysid {args.sysid} is not in the mission's team.sysids {list(mission.team.sysids)}",
              file=sys.stderr)
        return 2
    try:
        key = resolve_key(args.key_file, insecure=args.insecure)
    except SwarmKeyError as e:
        print(f"{prog}: {e} (give --key-file F, set VLSWARM_KEY, or --insecure for a bench test)", file=sys.stderr)
        return 2
    zenoh = None
    if args.zenoh_config is not None:
        if not Path(args.zenoh_config).is_file():
            print(f"{prog}: --zenoh-config {args.zenoh_config}: no such file", file=sys.stderr)
            return 2
        zenoh = ZenohSettings(config_file=args.zenoh_config)
        try:
            preflight(zenoh)
        except LinkError as e:
            print(f"{prog}: --zenoh-config {args.zenoh_config}: {e}", file=sys.stderr)
            return 2
    log_dir = Path(args.log_dir) if args.log_dir else None
    tlog = None
    if log_dir is not None:
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            print(f"{prog}: --log-dir {log_dir}: {e.strerror}", file=sys.stderr)
            return 2
        tlog = log_dir / f"flight-{args.sysid or 'auto'}.tlog"
    cfg = DaemonConfig(
        mission=mission, link=LinkConfig(args.mavlink, source_system=args.gcs_sysid, tlog=tlog), key=key,
        sysid=args.sysid, zenoh=zenoh, log_dir=log_dir, connect_timeout=args.connect_timeout,
        allow_no_failsafe=args.allow_no_failsafe,
    )
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        if stop.is_set():  # the operator insists: out now, the aircraft already asked for its stop mode
            log.error("second %s: exiting now", signal.Signals(signum).name)
            _exit_now(130)
        stop.set()
        _watchdog(EXIT_BOUND_S)

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    daemon = Daemon(cfg, stop)
    try:
        code = daemon.run()
        if daemon.hung:
            _exit_now(code)
        return code
    except PreflightError as e:  # the aircraft's parameters: the operator's to fix, like bad input
        print(f"{prog}: {e}", file=sys.stderr)
        return 2
    except DaemonError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    except (LinkError, ProtocolError) as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # the daemon has logged it and left the aircraft in its stop mode
        print(f"{prog}: stopped on an internal error ({type(e).__name__}: {e}); the aircraft was handed to "
              f"{mission.safety.on_stop.name}; the log has the details", file=sys.stderr)
        if daemon.hung:
            _exit_now(3)
        return 3


def _exit_now(code: int) -> None:
    """End the process without waiting for threads (a hung Zenoh session's): logs flushed first."""
    logging.shutdown()
    sys.stderr.flush()
    os._exit(code)


def _watchdog(seconds: float) -> None:
    """From the stop on, the process ends within ``seconds`` whatever hangs (a log write on a
    dead disk, a Zenoh session that never closes): an aircraft is never left with a process
    that neither controls it nor lets its autopilot's failsafe see it gone."""

    def bark() -> None:
        log.error("still running %g s after the stop: exiting now", seconds)
        _exit_now(4)

    t = threading.Timer(seconds, bark)
    t.daemon = True
    t.start()


def run(argv: list[str] | None = None) -> None:
    """Console-script entry point (``vl-onboard``)."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(args))


if __name__ == "__main__":
    run()
