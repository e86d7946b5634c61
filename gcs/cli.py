"""``vl-gcs``: the operator's console -- status, watch, go (the phase-2 trigger), abort, report.

Exit status: 0 success; 1 no agent of the swarm heard; 2 usage or set-up error (bad flag,
key, Zenoh config, swarm name; one line on stderr, never a traceback); 3 ``go`` refused
because a live member is not ready (``--force`` overrides); 4 a command was not acked
ACCEPTED by every target (the missing and refusing sysids are named).

The GCS joins the swarm as a Zenoh peer without a listener. By default it connects to the
loopback ports the daemons listen on by default (:func:`protocol.shared.zenoh_session.loopback_settings`,
sysids 1..:data:`DEFAULT_MAX_SYSID`); anything else -- another host, TLS, a router -- is a
``--zenoh-config`` file, such as the ``zenoh.json5`` that ``vl-sitl demo`` writes.

Every timestamp the GCS writes or judges is on the swarm's clock (:class:`SwarmClock`), learnt
from the agents' authenticated states: under ``vl-sitl --speedup`` it runs faster than ours.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, NoReturn

from protocol import keyspace
from protocol.commander import DEFAULT_OPERATOR_ID, Commander, CommandResult
from protocol.epochs import fresh_epoch
from protocol.errors import REASONS, ProtocolError
from protocol.flags import Flag, condition_bits, waypoint_index
from protocol.keys import resolve_key
from protocol.messages import AckResult, CommandCode, Health
from protocol.readiness import mode_name
from protocol.readiness import not_ready_reason as not_ready_reason_of
from protocol.shared.cliargs import OneLineParser, positive, sysid
from protocol.shared.zenoh_session import ZenohSettings, loopback_settings, open_session

from .teamview import team_cells, team_warnings
from .view import AgentView, SwarmView

DEFAULT_SWARM: Final[str] = "paper"  # examples/paper.toml [team] name
DEFAULT_MAX_SYSID: Final[int] = 10  # default endpoints: the loopback ports of sysids 1..10
DEFAULT_WAIT_S: Final[float] = 3.0
SETTLE_S: Final[float] = 0.5  # listen at least this long: links to the agents come up one by one

EXIT_OK, EXIT_NONE_HEARD, EXIT_USAGE, EXIT_NOT_READY, EXIT_NOT_ACKED = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class GcsConfig:
    """Everything a subcommand needs to join the swarm."""

    swarm: str
    key: bytes
    zenoh: ZenohSettings
    operator_id: int = DEFAULT_OPERATOR_ID


# ---------------------------------------------------------------------- readiness
def not_ready_reason(agent: AgentView | None) -> str | None:
    """Why ``agent`` is not ready for ``go`` (None: ready).

    The rule is protocol/readiness.py's; here only what was heard, and how long ago.
    """
    if agent is None or agent.state is None:
        return "no state heard"
    if not agent.fresh:  # a token alone proves nothing: its last word may be long out of date
        return f"no state heard for {agent.heard_s or 0:.1f} s"
    st, status = agent.state, agent.status
    if status is None:
        return not_ready_reason_of(st.phase, st.flags)
    return not_ready_reason_of(st.phase, st.flags, status.mode, status.health)


def readiness(view: SwarmView, sysids: Sequence[int]) -> dict[int, str | None]:
    """sysid -> reason it is not ready (None: ready)."""
    agents = view.agents()
    return {k: not_ready_reason(agents.get(k)) for k in sorted(sysids)}


# ---------------------------------------------------------------------- table
def _flags_text(flags: int, phase: int) -> str:
    names = [f.name.lower() for f in Flag if f in condition_bits(flags) and f.name]
    if phase == 4:
        names.append(f"wp{waypoint_index(flags)}")
    return " ".join(names) or "-"


def _counts_text(counts: dict[str, int]) -> str:
    return " ".join(f"{r} {n}" for r, n in counts.items() if n) or "-"


def render(view: SwarmView) -> Any:
    """The status table of every known agent, and a line of what the GCS itself rejected.

    ``clock s``: the agent's autopilot clock minus the team's median clock (``ref`` marks the
    agent whose clock the console's ages follow);
    ``peer clock s``: the largest offset the agent measured among its peers, and which peer.
    Offsets past the warning threshold (1 s) are yellow.
    """
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    table = Table(title=f"swarm {view.swarm}", title_justify="left")
    for col in ("sysid", "phase", "mode", "armed", "airspeed m/s", "alt m", "slot m", "age s", "clock s",
                "peer clock s", "ready", "flags", "rejected", "team", "hears"):  # fmt: skip
        table.add_column(col, justify="right" if col not in ("mode", "ready", "flags", "rejected") else "left")
    warn = view.config.clocks.warn_offset_ms * 1e-3
    ref = view.clock_reference
    offsets = view.clock_offsets()
    agents = view.agents()
    # The team each agent flies and whom it hears (gcs/teamview.py), from those heard lately.
    fresh = {k: a.state for k, a in agents.items() if a.state is not None and a.fresh}
    cells = team_cells(fresh)
    for k, a in agents.items():
        st, status = a.state, a.status
        age = view.link_age(k)
        age_text = "-" if age is None else f"{age:.1f}"
        reason = not_ready_reason(a)
        if st is not None and not a.fresh:  # silent (token or not): kept on screen, marked
            age_text, ready = f"[red]lost ({age_text})[/red]", "[red]lost[/red]"
        elif st is None and a.alive:  # anyone can declare a token: shown, never a member
            ready = "[yellow]token only[/yellow]"
        else:
            ready = "[green]ready[/green]" if reason is None else f"[yellow]{reason}[/yellow]"
        agent_counts = dict(status.rejected_by_reason()) if status else {}
        if status and status.nacks:
            agent_counts["nack"] = status.nacks
        table.add_row(
            str(k),
            "-" if st is None else str(st.phase),
            "?" if status is None else mode_name(status.mode),
            "?" if status is None else ("yes" if status.health & Health.ARMED else "no"),
            "?" if status is None else f"{status.airspeed:.1f}",
            "-" if st is None else f"{st.alt:.1f}",
            "-" if status is None or status.slot_distance is None else f"{status.slot_distance:.1f}",
            age_text,
            _offset_text(offsets.get(k), warn) + (" ref" if k == ref else ""),
            "-" if status is None or status.clock_offset is None
            else f"{_offset_text(status.clock_offset, warn)} ({status.clock_peer})",
            ready,
            "-" if st is None else _flags_text(st.flags, st.phase),
            _counts_text(agent_counts) if status else "?",
            *cells.get(k, ("-", "-")),
        )
    own = view.rejected()
    line = Text(f"GCS rejected: {_counts_text({r: own[r] for r in REASONS})}")
    if view.bad_keys or view.oversize:
        line.append(f"; keys without a sysid {view.bad_keys}, oversize payloads {view.oversize}")
    for warning in team_warnings(fresh):
        line.append("\n" + warning, style="yellow")
    refused = view.clock_refused()
    if refused:
        limit = view.config.clocks.max_offset_ms * 1e-3
        line.append("\n" + "; ".join(f"sysid {k}: clock {x:+.1f} s from the swarm's, beyond {limit:g} s: refused"
                                     for k, x in sorted(refused.items())), style="red")
    return Group(table, line)


def _offset_text(offset: float | None, warn: float) -> str:
    """A clock offset (s), yellow past the warning threshold: rejections follow near the limit."""
    if offset is None:
        return "-"
    text = f"{offset:+.2f}"
    return f"[yellow]{text}[/yellow]" if abs(offset) > warn else text


def _console() -> Any:
    from rich.console import Console

    # Not a terminal (a pipe, a test, a log): wide enough that no reason wraps mid-phrase.
    return Console(width=None if sys.stdout.isatty() else 200)


# ---------------------------------------------------------------------- waiting
def _heard(view: SwarmView) -> bool:
    return any(a.state is not None or a.status is not None for a in view.agents().values())


def _discovered(t0: float, *, need_status: bool) -> Callable[[SwarmView], bool]:
    """Predicate: listened SETTLE_S, the clock is fitted, every member has a state (and status),
    and no token is without a state.

    Tokens say whom to wait for (the links to the agents come up one by one: without them the
    first agent heard would be the whole team), never who is a member: a token whose state does
    not come (a keyless peer's) only makes the wait last ``--wait``, and is then shown as such.
    """

    def pred(view: SwarmView) -> bool:
        if time.monotonic() - t0 < SETTLE_S or not view.clock.synced:
            return False
        members = view.members()
        agents = view.agents()
        if not members or view.token_only():
            return False
        return all(
            k in agents and agents[k].state is not None and (agents[k].status is not None or not need_status)
            for k in members
        )

    return pred


def _discover(view: SwarmView, wait_s: float, *, need_status: bool) -> None:
    t0 = time.monotonic()
    # Messages arrive at 10 Hz per agent and each re-checks the predicate; the timer only makes
    # sure the settle time is noticed even if the swarm is silent.
    timer = threading.Timer(SETTLE_S, view.notify)
    timer.daemon = True
    timer.start()
    try:
        view.wait_for(_discovered(t0, need_status=need_status), wait_s)
    finally:
        timer.cancel()


def _none_heard(conf: GcsConfig, wait_s: float) -> int:
    print(f"no agent of swarm {conf.swarm} heard in {wait_s:g} s", file=sys.stderr)
    return EXIT_NONE_HEARD


# ---------------------------------------------------------------------- subcommands
def cmd_status(conf: GcsConfig, args: argparse.Namespace) -> int:
    """Print one table once every member has a state and a status (or after ``--wait``)."""
    with open_session(conf.zenoh) as session, SwarmView(session, conf.swarm, conf.key) as view:
        _discover(view, args.wait, need_status=True)
        if not _heard(view):
            return _none_heard(conf, args.wait)
        _console().print(render(view))
    return EXIT_OK


def cmd_watch(conf: GcsConfig, args: argparse.Namespace) -> int:
    """The table, refreshed about twice a second until Ctrl-C."""
    from rich.live import Live

    stop = threading.Event()
    try:
        with (
            open_session(conf.zenoh) as session,
            SwarmView(session, conf.swarm, conf.key) as view,
            Live(render(view), console=_console(), refresh_per_second=4) as live,
        ):
            while not stop.wait(args.period):
                live.update(render(view))
    except KeyboardInterrupt:
        pass  # the operator's way out, at any moment: not an error
    return EXIT_OK


def _send(conf: GcsConfig, session: Any, view: SwarmView, code: CommandCode, targets: frozenset[int],
          timeout: float) -> CommandResult:  # fmt: skip
    with Commander(session, conf.swarm, conf.key, sender=conf.operator_id, clock=view.clock.now) as commander:
        # The view has followed the states from the start: no need for the commander to learn epochs.
        epoch = fresh_epoch(view.max_epoch(), commander.current_epoch())
        return commander.send(code, targets, timeout=timeout, epoch=epoch)


def _report_acks(res: CommandResult, targets: frozenset[int]) -> int:
    for k in sorted(res.acks):
        a = res.acks[k]
        print(f"sysid {k}: {AckResult(a.result).name} (phase {a.phase}, agent epoch {a.agent_epoch})")
    refused = sorted(k for k, a in res.acks.items() if a.result != AckResult.ACCEPTED)
    missing = sorted(res.missing)
    if not missing and not refused:
        print(f"{res.code.name} epoch {res.epoch}: accepted by all {len(targets)}")
        return EXIT_OK
    parts = []
    if missing:
        parts.append("no ack from sysid " + ", ".join(map(str, missing)))
    if refused:
        parts.append("refused by sysid " + ", ".join(map(str, refused)))
    print(f"{res.code.name} epoch {res.epoch}: " + "; ".join(parts), file=sys.stderr)
    return EXIT_NOT_ACKED


def cmd_go(conf: GcsConfig, args: argparse.Namespace) -> int:
    """Send GO (start phase 2) once every live member is ready (or ``--force``)."""
    with open_session(conf.zenoh) as session, SwarmView(session, conf.swarm, conf.key) as view:
        _discover(view, args.wait, need_status=True)
        members = view.members()
        if not members:
            return _none_heard(conf, args.wait)
        token_only = sorted(view.token_only())
        if token_only:  # unauthenticated: shown, never waited for nor addressed
            print("token only (no authenticated state, not members): sysid " + ", ".join(map(str, token_only)))
        reasons = readiness(view, sorted(members))
        not_ready = {k: r for k, r in reasons.items() if r is not None}
        for k, r in reasons.items():
            print(f"sysid {k}: {'ready' if r is None else 'NOT READY: ' + r}")
        if not_ready and not args.force:
            lines = "\n".join(f"  sysid {k}: {r}" for k, r in not_ready.items())
            print(f"go refused: not every member is ready (--force sends anyway):\n{lines}", file=sys.stderr)
            return EXIT_NOT_READY
        res = _send(conf, session, view, CommandCode.GO, members, args.timeout)
        return _report_acks(res, members)


def cmd_abort(conf: GcsConfig, args: argparse.Namespace) -> int:
    """Send ABORT (back to phase 1) or, with ``--rtl``, ABORT_RTL to every live member."""
    with open_session(conf.zenoh) as session, SwarmView(session, conf.swarm, conf.key) as view:
        _discover(view, args.wait, need_status=False)  # urgent: statuses are not needed
        members = view.members()
        if not members:
            return _none_heard(conf, args.wait)
        code = CommandCode.ABORT_RTL if args.rtl else CommandCode.ABORT
        res = _send(conf, session, view, code, members, args.timeout)
        return _report_acks(res, members)


def cmd_report(args: argparse.Namespace) -> int:
    """Delegate to :mod:`gcs.report`, imported only now: the other commands need none of it."""
    report = importlib.import_module("gcs.report")
    parser = OneLineParser(prog="vl-gcs report", description="write the plots and summary of a run")
    report.add_arguments(parser)
    return int(report.main(parser.parse_args(args.report_argv)))


# ---------------------------------------------------------------------- parsing
def _command_options(p: argparse.ArgumentParser) -> None:
    """What every command that is sent and acked takes: how long to listen first, and to wait."""
    p.add_argument("--timeout", type=positive, default=5.0, metavar="S", help="wait S s for the acks (default 5)")
    p.add_argument("--wait", type=positive, default=DEFAULT_WAIT_S, metavar="S",
                   help="listen up to S s for the members first (default 3)")  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    """The ``vl-gcs`` parser."""
    p = OneLineParser(prog="vl-gcs", description="vlswarm operator console")
    p.add_argument("--zenoh-config", metavar="F", help="JSON5 Zenoh configuration (default: loopback, "
                   f"the daemons' default ports of sysids 1..{DEFAULT_MAX_SYSID})")  # fmt: skip
    p.add_argument("--key-file", metavar="F", help="the swarm key (default: $VLSWARM_KEY)")
    p.add_argument("--insecure", action="store_true", help="no key: use the public development key")
    p.add_argument("--swarm", default=DEFAULT_SWARM, help=f"swarm name (default {DEFAULT_SWARM})")
    p.add_argument("--operator-id", type=sysid, default=DEFAULT_OPERATOR_ID, metavar="ID",
                   help=f"our sender id in commands (default {DEFAULT_OPERATOR_ID})")  # fmt: skip
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=OneLineParser)
    sub.required = True

    s = sub.add_parser("status", help="print the swarm's table once")
    s.add_argument("--wait", type=positive, default=DEFAULT_WAIT_S, metavar="S",
                   help="listen up to S seconds for every member (default 3)")  # fmt: skip
    s.set_defaults(_main=cmd_status)

    w = sub.add_parser("watch", help="the table, live, until Ctrl-C")
    w.add_argument("--period", type=positive, default=0.5, metavar="S", help=argparse.SUPPRESS)
    w.set_defaults(_main=cmd_watch)

    g = sub.add_parser("go", help="start phase 2 (transition) once every member is ready")
    g.add_argument("--force", action="store_true", help="send even if some member is not ready")
    _command_options(g)
    g.set_defaults(_main=cmd_go)

    a = sub.add_parser("abort", help="back to the waiting circle (phase 1), or --rtl")
    a.add_argument("--rtl", action="store_true", help="every aircraft returns to launch")
    _command_options(a)
    a.set_defaults(_main=cmd_abort)

    # The report's own parser is built by gcs.report, only when asked for: take its words raw
    # (no prefix character matches, so even "-h" and its options land here untouched).
    r = sub.add_parser("report", help="plots and summary of a run's output directory (report DIR)",
                       prefix_chars="\x00", add_help=False)  # fmt: skip
    r.add_argument("report_argv", nargs="*", metavar="DIR [OPTIONS]")
    r.set_defaults(_main=None)
    return p


def make_config(args: argparse.Namespace) -> GcsConfig:
    """Swarm name, key and Zenoh settings from the global options; ProtocolError/OSError if bad."""
    swarm = keyspace.check_swarm(args.swarm)
    key = resolve_key(args.key_file, insecure=args.insecure)
    if args.zenoh_config is not None:
        # A GCS never listens: it reaches out to the swarm (the file's connect endpoints).
        zenoh = ZenohSettings(config_file=args.zenoh_config)
    else:
        zenoh = loopback_settings(None, range(1, DEFAULT_MAX_SYSID + 1))
    return GcsConfig(swarm=swarm, key=key, zenoh=zenoh, operator_id=args.operator_id)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` and run the subcommand; the exit status (argparse exits 2 by itself)."""
    args = build_parser().parse_args(argv)
    if args._main is None:
        return cmd_report(args)
    try:
        conf = make_config(args)
        return int(args._main(conf, args))
    except (ProtocolError, OSError) as e:
        print(f"vl-gcs {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return EXIT_USAGE


def _one_line(e: BaseException) -> str:
    return " ".join(str(e).split()) or type(e).__name__


def run(argv: Sequence[str] | None = None) -> NoReturn:
    """Console-script entry point (``vl-gcs``): exits with :func:`main`'s status."""
    try:
        code = main(argv)
    except KeyboardInterrupt:
        code = 130
    sys.exit(code)


if __name__ == "__main__":
    run()
