"""``station drive``: keyboard teleop in the terminal, with the robot's live telemetry.

The terminal shell around ``station.teleop_keys`` (which holds the key map and
the held-key logic): raw input via termios, one ``select`` loop that reads
keys, sends what the state machine asks for, drains replies and telemetry and
redraws a rich ``Live`` view at ``REDRAW_HZ``.

Requests are pipelined (``send`` now, replies drained later) rather than
``call``-ed, so a slow or dead link never freezes the keyboard: Esc still
quits at once. If the robot stops answering for ``STALL_S``, drive commands
are held back (stops and e-stops still go) and a ``status`` probe goes out
every ``STALL_S`` instead; so at most ``STALL_S`` worth of stale drive
commands can queue in the socket to arrive in a burst when the link comes
back, and a release queued after them stops the robot again. The robot
answers the drive ops in the order sent, so the answer to a later one means
every earlier one was answered or lost: that is how a probe's answer clears
the stall after the robot restarted.

A gap in the loop's own running (the process was stopped, SIGSTOP / Ctrl-Z
from another terminal, or the laptop slept) drops the key state and the keys
typed meanwhile: the robot's deadman has stopped it by then, and motion
resumes only on a fresh key press, which sends a stop first (the robot
refuses drive commands after a deadman stop until a stop starts a new
sequence). A "deadman" refusal does the same.

The terminal is restored on every way out: the end, an exception, SIGTERM or
SIGHUP (``SignalGuard``); only SIGKILL cannot be caught, and then the
robot's deadman stops the motors.
"""

from __future__ import annotations

import os
import select
import sys
import termios
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

from rich.console import Console, Group, RenderableType
from rich.live import Live
from rich.table import Table
from rich.text import Text

from shared.errors import UserError
from shared.protocol import ErrorCode, SessionSummary, Telemetry
from station.client import RobotClient, RobotError, RobotTimeout
from station.drive_run import SignalGuard, Terminated, robot_limits, safe_call
from station.telemetry_view import telemetry_table
from station.teleop_keys import KEY_HELP, MOTIONS, Command, KeyDecoder, TeleopMachine

#: Redraws per second (telemetry itself comes at the robot's telemetry_hz, 10 by default).
REDRAW_HZ = 10.0
#: No telemetry for this long: the view says "no telemetry" (the robot sends >= 5 Hz).
NO_TELEMETRY_S = 1.0
#: A request unanswered this long: the link is stalled; drive commands are held back.
STALL_S = 0.5
#: Unanswered requests are forgotten after this long (the socket may never answer them).
FORGET_S = 10.0
#: After a session reply, telemetry older than it may still arrive for this long.
SESSION_SETTLE_S = 0.5
#: Ops the robot answers at once and in order (robot.server.INLINE_OPS, the ones we send).
IN_ORDER_OPS = {"drive", "stop", "estop", "release", "status"}
#: The longest the loop sleeps in select (keeps the link state and redraws fresh).
MAX_WAIT_S = 0.05
#: The loop ran late by more than this: it was stopped or starved; the key state is stale.
GAP_S = 0.25


class TeleopError(UserError, ValueError):
    """Teleop cannot start (e.g. no terminal): a one-line error, exit status 2."""


@contextmanager
def raw_terminal(fd: int) -> Iterator[None]:
    """Raw input on ``fd`` for the duration, restored on every way out.

    Input is fully raw (no line buffering, no echo, no signals from Ctrl-C or
    Ctrl-Z, no Ctrl-S flow control): Ctrl-C arrives as a key, so it quits
    through the same path as Esc, sending the stop first. Output keeps its
    post-processing (newline -> CR LF), which rich's Live view relies on; this
    is what ``tty.setraw`` would do minus the output part. The restore uses
    TCSAFLUSH, so auto-repeats still in the queue do not spill into the shell.
    """
    old = termios.tcgetattr(fd)
    new = termios.tcgetattr(fd)
    new[0] &= ~(
        termios.BRKINT | termios.ICRNL | termios.INPCK | termios.ISTRIP | termios.IXON
    )  # iflag
    new[2] = (new[2] & ~(termios.CSIZE | termios.PARENB)) | termios.CS8  # cflag
    new[3] &= ~(termios.ECHO | termios.ICANON | termios.IEXTEN | termios.ISIG)  # lflag
    new[6][termios.VMIN] = 1
    new[6][termios.VTIME] = 0
    termios.tcsetattr(fd, termios.TCSAFLUSH, new)
    try:
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSAFLUSH, old)


@dataclass
class LinkState:
    """What the view says about the link, and whether drive commands may go out."""

    pending: dict[int, tuple[str, float]] = field(default_factory=dict)  # id -> (op, sent at)
    telemetry: Telemetry | None = None
    telemetry_t: float | None = None
    started_t: float = 0.0

    def stalled(self, now: float) -> bool:
        """An in-order op has been unanswered too long (session ops may be slow, by design)."""
        return any(
            op in IN_ORDER_OPS and now - sent > STALL_S for op, sent in self.pending.values()
        )

    def answered(self, rid: int) -> str:
        """The op that reply ``rid`` answers; earlier in-order ops it proves lost are dropped."""
        op, _sent = self.pending.pop(rid, ("?", 0.0))
        if op in IN_ORDER_OPS:
            for r in [r for r, (o, _s) in self.pending.items() if r < rid and o in IN_ORDER_OPS]:
                del self.pending[r]
        return op

    def forget_old(self, now: float) -> None:
        for rid in [r for r, (_op, sent) in self.pending.items() if now - sent > FORGET_S]:
            del self.pending[rid]

    def describe(self, now: float) -> Text:
        problems = []
        since = self.telemetry_t if self.telemetry_t is not None else self.started_t
        if now - since > NO_TELEMETRY_S:
            problems.append(f"no telemetry for {now - since:.1f} s")
        if self.stalled(now):
            oldest = min(sent for op, sent in self.pending.values() if op in IN_ORDER_OPS)
            problems.append(f"no reply for {now - oldest:.1f} s (drive commands held back)")
        if problems:
            return Text("; ".join(problems), style="bold red")
        return Text("ok", style="green")


@dataclass
class Teleop:
    """One teleop run's state besides the key machine: link, recording, messages."""

    client: RobotClient
    machine: TeleopMachine
    link: LinkState
    recording: bool = False
    session_pending: bool = False
    session_settle_until: float = 0.0
    last_probe: float = 0.0
    our_session: str | None = None  # the session this run started (stopped on quit)
    rearm: bool = False  # the next drive starts a new sequence: a stop goes first
    message: str = ""
    message_style: str = ""

    def say(self, text: str, style: str = "") -> None:
        self.message, self.message_style = text, style

    def send(self, op: str, now: float, **args: Any) -> None:
        rid = self.client.send(op, **args)
        self.link.pending[rid] = (op, now)

    def do(self, cmd: Command | None, now: float) -> bool:
        """Carry out one command; False when it is the quit."""
        if cmd is None:
            return True
        if cmd.op == "quit":
            return False
        if cmd.op == "drive":
            if not self.link.stalled(now):
                if self.rearm:
                    self.send("stop", now)
                    self.rearm = False
                self.send("drive", now, linear=cmd.linear, angular=cmd.angular)
        elif cmd.op == "record":
            if self.session_pending:
                self.say("a session request is on its way; wait for it")
            elif self.recording:
                self.send("session_stop", now)
                self.session_pending = True
            else:
                self.send("session_start", now, label=time.strftime("teleop-%Y%m%d-%H%M%S"))
                self.session_pending = True
        else:
            self.send(cmd.op, now)  # stop, estop, release
            if cmd.op == "estop":
                self.say("E-STOP sent: press g to release", "bold red")
            elif cmd.op == "release":
                self.say("e-stop release sent")
        return True

    def stale(self, why: str) -> None:
        """The key state no longer reflects the operator: forget it; a fresh press drives."""
        self.machine.held = None
        self.rearm = True
        self.say(f"{why}: press a motion key again to drive", "bold yellow")

    def probe(self, now: float) -> None:
        """While stalled, a status request every STALL_S: its answer tells the link is back."""
        if self.link.stalled(now) and now - self.last_probe >= STALL_S:
            self.send("status", now)
            self.last_probe = now

    def drain_replies(self, now: float) -> None:
        while True:
            try:
                reply, _extra = self.client.recv(timeout_s=0.0)
            except RobotTimeout:
                break
            op = self.link.answered(reply.id)
            if op in ("session_start", "session_stop"):
                self.session_pending = False
                self.session_settle_until = now + SESSION_SETTLE_S
            if not reply.ok:
                assert reply.error is not None
                if reply.error.code == ErrorCode.ESTOPPED:
                    self.machine.note_estopped()
                    self.say("the robot is e-stopped: press g to release", "bold red")
                elif reply.error.code == ErrorCode.DEADMAN:
                    self.stale("the deadman stopped the robot")
                else:
                    self.say(f"{op}: {reply.error.code}: {reply.error.message}", "red")
                continue
            if op not in ("session_start", "session_stop"):
                continue
            try:
                r = self.client.result_as(op, reply.result, SessionSummary)
            except RobotError as e:  # a broken reply is said, the keyboard stays live
                self.say(str(e), "red")
                continue
            if op == "session_start":
                self.recording, self.our_session = True, r.id
                self.say(f"recording session {self.our_session}", "bold red")
            else:
                self.recording = False
                if r.id == self.our_session:
                    self.our_session = None
                self.say(f"stopped session {r.id} ({r.records} records)")
        self.link.forget_old(now)

    def drain_telemetry(self, now: float) -> None:
        try:
            t = self.client.telemetry(timeout_s=0.0)
        except RobotTimeout:
            return
        self.link.telemetry, self.link.telemetry_t = t, now
        # The e-stop is not taken from telemetry: a message published just before our
        # release would latch it again here. A drive refused with "estopped" (see
        # drain_replies) is the race-free sign, since replies come in request order.
        # Recording state is, once our own session request has settled: a telemetry
        # message may predate the reply we just had.
        if not self.session_pending and now >= self.session_settle_until:
            self.recording = t.session.state == "recording"

    def view(self, now: float) -> RenderableType:
        m = self.machine
        t = self.link.telemetry
        parts: list[RenderableType] = []
        if t is None:
            parts.append(Text("waiting for telemetry…", style="yellow"))
        else:
            stale = (
                self.link.telemetry_t is not None and now - self.link.telemetry_t > NO_TELEMETRY_S
            )
            parts.append(telemetry_table(t, title="robot (STALE)" if stale else "robot"))
        table = Table(title="teleop", show_header=False, expand=False)
        table.add_column("what", style="bold")
        table.add_column("value")
        table.add_row("link", self.link.describe(now))
        table.add_row("command", _describe_command(m))
        table.add_row(
            "speeds",
            f"linear ×{m.linear_scale:.2f} = {m.linear:.2f} m/s   "
            f"angular ×{m.angular_scale:.2f} = {m.angular:.2f} rad/s",
        )
        if self.recording:
            sid = t.session.id if t is not None and t.session.id else self.our_session
            table.add_row("recording", Text(f"ON ({sid}): r to stop", style="bold red"))
        else:
            table.add_row("recording", "off: r to start")
        if m.estopped:
            table.add_row("e-stop", Text("LATCHED: g to release", style="bold red"))
        if self.message:
            table.add_row("note", Text(self.message, style=self.message_style))
        parts.append(table)
        parts.append(Text(KEY_HELP, style="dim"))
        return Group(*parts)


def _describe_command(m: TeleopMachine) -> Text:
    cmd = m.motion()
    if cmd is not None:
        name = m.held or ""
        return Text(
            f"{name!r} held: {cmd.linear:+.2f} m/s  {cmd.angular:+.2f} rad/s (sending)",
            style="bold green",
        )
    last = m.last.op if m.last is not None else "none yet"
    return Text(f"idle (last sent: {last})")


def run_teleop(
    client: RobotClient,
    *,
    console: Console,
    speed_scale: float = 1.0,
    first_hold_s: float | None = None,
    record_label: str | None = None,
) -> int:
    """Keyboard teleop until Esc / Ctrl-C (0; 3 if the final stop got no answer) or a signal."""
    fd = sys.stdin.fileno()
    if not os.isatty(fd):
        raise TeleopError(
            "station drive: keyboard teleop needs a terminal (or use --pattern / --script)"
        )
    # before raw mode: a robot that is not there is a plain error, as for any command
    status = client.status()
    max_lin, max_ang = robot_limits(client)
    hold = {} if first_hold_s is None else {"first_hold_s": first_hold_s}
    machine = TeleopMachine(scale=speed_scale, max_linear=max_lin, max_angular=max_ang, **hold)
    if status.drive.estop:
        machine.note_estopped()
    now = time.monotonic()
    run = Teleop(client, machine, LinkState(started_t=now))
    run.recording = status.session.state == "recording"
    if machine.estopped:
        run.say("the robot is e-stopped: press g to release", "bold red")
    if record_label is not None:
        run.our_session = client.session_start(record_label).id
        run.recording = True
        run.say(f"recording session {run.our_session}", "bold red")
    decoder = KeyDecoder()
    stopped, why = False, "not sent"
    with SignalGuard() as guard:
        try:
            with raw_terminal(fd):
                try:
                    with Live(console=console, auto_refresh=False, transient=False) as live:
                        _loop(fd, run, decoder, live)
                finally:
                    # the stop goes first and is waited for: a closed socket drops what it holds
                    guard.disarm()
                    stopped, why = safe_call(client, "stop")
                    if run.our_session is not None:
                        ok, info = safe_call(client, "session_stop")
                        ended = "stopped" if ok else f"NOT stopped ({info})"
                        print(f"session {run.our_session} {ended}", flush=True)
                    print(
                        "robot stopped" if stopped else f"could not send the stop: {why}",
                        flush=True,
                    )
        except (Terminated, KeyboardInterrupt):  # a signal; Ctrl-C itself arrives as a key
            pass
    code = guard.exit_code(0)
    if not stopped and code == 0:
        code = 3  # as for a timeout: the robot's deadman, not this station, stopped it
    return code


def _loop(fd: int, run: Teleop, decoder: KeyDecoder, live: Live) -> None:
    machine = run.machine
    next_redraw = 0.0
    last = time.monotonic()
    while True:
        now = time.monotonic()
        deadlines = [d for d in (machine.next_deadline(), decoder.deadline()) if d is not None]
        wait = min([MAX_WAIT_S, *(d - now for d in deadlines)])
        ready, _w, _x = select.select([fd], [], [], max(0.0, wait))
        now = time.monotonic()
        keys: list[str] = []
        if now - last > MAX_WAIT_S + GAP_S:  # we were stopped: what was typed meanwhile is stale
            termios.tcflush(fd, termios.TCIFLUSH)
            ready = []
            run.stale(f"this station was paused for {now - last:.1f} s")
        last = now
        if ready:
            try:
                data = os.read(fd, 1024)
            except OSError:  # EIO: the terminal went away
                data = b""
            if not data:  # no terminal: quit (the stop is sent on the way out)
                return
            keys = decoder.feed(data, now)
        keys += decoder.flush(now)
        for key in keys:
            if not run.do(machine.key(key, now), now):
                return
            if machine.estopped and (key.lower() if len(key) == 1 else key) in MOTIONS:
                run.say("e-stopped: motion keys are ignored until g releases it", "bold red")
        if not run.do(machine.tick(now), now):
            return
        run.probe(now)
        run.drain_replies(now)
        run.drain_telemetry(now)
        if now >= next_redraw:
            next_redraw = now + 1.0 / REDRAW_HZ
            live.update(run.view(now), refresh=True)
