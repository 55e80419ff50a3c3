"""Keyboard teleop's logic, free of terminal I/O: bytes -> keys -> commands.

Two pure pieces, driven by timestamps the caller passes in (so tests run them
on a fake clock and the terminal loop in ``station.teleop`` stays a thin shell):

- ``KeyDecoder`` turns the bytes a raw-mode terminal delivers into key names
  (letters, arrows, Esc, Ctrl-C).
- ``TeleopMachine`` turns key presses into what to send the robot, and when.

Terminals report key presses, never releases; a held key shows up as its
auto-repeat. So a motion key counts as held while its repeats keep arriving,
the command is re-sent at a fixed rate (``SEND_HZ``) while it is held, and
when the repeats stop the machine sends one ``stop`` and goes quiet. Going
quiet matters: the robot's deadman (0.5 s without a command -> motors stop)
is what stops it if this laptop dies or the Wi-Fi drops, and it only works if
the station is not the one keeping the robot alive with a stream of stops.

Key map (letters are case-insensitive, so Caps Lock changes nothing)::

    u  i  o        i w ↑   forward          u  forward + left
    j  k  l        , s ↓   backward         o  forward + right
    m  ,  .        j a ←   turn left        m  backward + left
                   l d →   turn right       .  backward + right
    k, space   stop (ramped)
    q / z      all speeds +10 % / -10 %
    t / b      linear speed +10 % / -10 %
    y / n      angular speed +10 % / -10 %
    r          recording on / off (session_start with an automatic label / session_stop)
    e          E-STOP (latched on the robot; motion keys are ignored until released)
    g          release the e-stop ("go")
    Esc, Ctrl-C  quit (sends a stop first)

Release is ``g`` rather than ``E`` or ``R``: with Caps Lock on, the e key
sends "E", and an e-stop must never turn into a release (nor "r" for
recording into one).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from shared.defaults import COMMAND_HZ

#: Drive commands go out at this rate while a motion key is held.
SEND_HZ = COMMAND_HZ

#: How long a motion key counts as held with no repeat of it, in two stages.
#: Before its first auto-repeat, the terminal waits its *initial repeat delay*
#: (typically 250-500 ms: Linux console 250 ms, Windows and GNOME 500 ms, KDE
#: 600 ms), so the first press must be held for longer than that or every press
#: would stutter (drive, stop, drive). Once repeats flow they come every
#: 30-40 ms (25-33 Hz), so a short timeout is enough and keeps the stop after
#: release prompt: 0.2 s tolerates several lost or late repeats (e.g. over ssh
#: on Wi-Fi). A single tap therefore nudges the robot for ``FIRST_HOLD_S``.
#: Terminals with a longer initial delay (X11's default is 660 ms) can pass a
#: longer first hold (``station drive --repeat-delay``).
FIRST_HOLD_S = 0.6
REPEAT_HOLD_S = 0.2

#: Base speeds at scale 1.0; q/z, t/b, y/n scale them in steps of 10 %.
LINEAR_SPEED = 0.25  # m/s
ANGULAR_SPEED = 1.0  # rad/s
SCALE_STEP = 1.1
MIN_SCALE = 0.1

#: key -> (linear sign, angular sign); angular is positive counter-clockwise.
#: Backward diagonals follow teleop_twist_keyboard: "m" reverses towards the
#: left-rear (as a car reversing with the wheel turned left), hence angular -1.
MOTIONS: dict[str, tuple[int, int]] = {
    "i": (1, 0),
    "w": (1, 0),
    "up": (1, 0),
    ",": (-1, 0),
    "s": (-1, 0),
    "down": (-1, 0),
    "j": (0, 1),
    "a": (0, 1),
    "left": (0, 1),
    "l": (0, -1),
    "d": (0, -1),
    "right": (0, -1),
    "u": (1, 1),
    "o": (1, -1),
    "m": (-1, -1),
    ".": (-1, 1),
}
STOP_KEYS = {"k", " "}
#: key -> (linear factor, angular factor)
SPEED_KEYS: dict[str, tuple[float, float]] = {
    "q": (SCALE_STEP, SCALE_STEP),
    "z": (1 / SCALE_STEP, 1 / SCALE_STEP),
    "t": (SCALE_STEP, 1.0),
    "b": (1 / SCALE_STEP, 1.0),
    "y": (1.0, SCALE_STEP),
    "n": (1.0, 1 / SCALE_STEP),
}
ESTOP_KEY = "e"
RELEASE_KEY = "g"
RECORD_KEY = "r"
QUIT_KEYS = {"esc", "ctrl-c"}

#: The map as shown on screen while driving.
KEY_HELP = (
    "move  i/w/↑ fwd   ,/s/↓ back   j/a/← left   l/d/→ right   u o m . diagonals\n"
    "      k/space stop   (hold the key: released = stop)\n"
    "speed q/z all ±10 %   t/b linear ±10 %   y/n angular ±10 %\n"
    "r record on/off   e E-STOP   g release e-stop   Esc/Ctrl-C quit"
)

Op = Literal["drive", "stop", "estop", "release", "record", "quit"]


@dataclass(frozen=True)
class Command:
    """What to do now: a robot op (drive/stop/estop/release) or record/quit for the loop."""

    op: Op
    linear: float = 0.0
    angular: float = 0.0


class TeleopMachine:
    """Key presses (with timestamps) in; the command to send, or None for "send nothing", out.

    ``key()`` handles one press and returns what it calls for at once (a new
    motion is sent without waiting for the next period). ``tick()`` is called
    often (at least every ``next_deadline()``) and returns the periodic resend
    of a held motion, the one stop after its release, or None.
    """

    def __init__(
        self,
        *,
        linear_speed: float = LINEAR_SPEED,
        angular_speed: float = ANGULAR_SPEED,
        scale: float = 1.0,
        max_linear: float | None = None,
        max_angular: float | None = None,
        send_hz: float = SEND_HZ,
        first_hold_s: float = FIRST_HOLD_S,
        repeat_hold_s: float = REPEAT_HOLD_S,
    ) -> None:
        self.linear_speed = linear_speed
        self.angular_speed = angular_speed
        self.max_linear = max_linear
        self.max_angular = max_angular
        self.period = 1.0 / send_hz
        self.first_hold_s = first_hold_s
        self.repeat_hold_s = repeat_hold_s
        self.linear_scale = self._clamp_scale(scale, linear_speed, max_linear)
        self.angular_scale = self._clamp_scale(scale, angular_speed, max_angular)
        self.estopped = False
        self.held: str | None = None  # the motion key held, if any
        self._last_seen = 0.0
        self._repeating = False
        self._next_send = 0.0
        self.last: Command | None = None  # the last robot command returned (for the display)

    # -- speeds -------------------------------------------------------------------------

    @staticmethod
    def _clamp_scale(scale: float, base: float, limit: float | None) -> float:
        scale = max(MIN_SCALE, scale)
        if limit is not None and base * scale > limit:
            scale = limit / base  # beyond the robot's limit it would only be clamped there
        return scale

    @property
    def linear(self) -> float:
        """The forward speed a motion key commands now (m/s)."""
        return self.linear_speed * self.linear_scale

    @property
    def angular(self) -> float:
        """The turn rate a motion key commands now (rad/s)."""
        return self.angular_speed * self.angular_scale

    def motion(self) -> Command | None:
        """The drive command for the held key, at the current speeds (None if none is held)."""
        if self.held is None:
            return None
        lin, ang = MOTIONS[self.held]
        return Command("drive", lin * self.linear, ang * self.angular)

    # -- inputs ---------------------------------------------------------------------------

    def key(self, key: str, t: float) -> Command | None:
        """One key press at time ``t`` (s); the command it calls for at once, if any."""
        k = key.lower() if len(key) == 1 else key
        if k in MOTIONS:
            if self.estopped:
                return None
            if k == self.held and t - self._last_seen <= self._hold_s():
                self._last_seen = t  # auto-repeat: still held; the rate stays SEND_HZ
                self._repeating = True
                return None
            self.held, self._last_seen, self._repeating = k, t, False
            self._next_send = t + self.period
            return self._emit(self.motion())
        if k in STOP_KEYS:
            self.held = None
            return self._emit(Command("stop"))
        if k in SPEED_KEYS:
            f_lin, f_ang = SPEED_KEYS[k]
            self.linear_scale = self._clamp_scale(
                self.linear_scale * f_lin, self.linear_speed, self.max_linear
            )
            self.angular_scale = self._clamp_scale(
                self.angular_scale * f_ang, self.angular_speed, self.max_angular
            )
            return None  # a held motion picks up the new speed at its next send
        if k == ESTOP_KEY:
            self.held = None
            self.estopped = True
            return self._emit(Command("estop"))
        if k == RELEASE_KEY:
            self.estopped = False
            return self._emit(Command("release"))
        if k == RECORD_KEY:
            return Command("record")
        if k in QUIT_KEYS:
            self.held = None
            return Command("quit")
        return None

    def note_estopped(self) -> None:
        """The robot says it is e-stopped (another station, or a refused drive): stop driving."""
        self.estopped = True
        self.held = None

    def _hold_s(self) -> float:
        return self.repeat_hold_s if self._repeating else self.first_hold_s

    # -- time -----------------------------------------------------------------------------

    def tick(self, t: float) -> Command | None:
        """The periodic part at time ``t``: resend a held motion, or the stop after release."""
        if self.held is None:
            return None
        if t - self._last_seen > self._hold_s():
            self.held = None  # no repeat came: the key was released
            return self._emit(Command("stop"))
        if t < self._next_send:
            return None
        self._next_send += self.period
        if self._next_send <= t:  # we fell behind (a stalled loop): do not send a burst
            self._next_send = t + self.period
        return self._emit(self.motion())

    def next_deadline(self) -> float | None:
        """When ``tick()`` must run next to keep the rate and notice a release (None: idle)."""
        if self.held is None:
            return None
        return min(self._next_send, self._last_seen + self._hold_s())

    def _emit(self, cmd: Command | None) -> Command | None:
        if cmd is not None:
            self.last = cmd
        return cmd


# -- bytes -> keys ------------------------------------------------------------------------

#: How long a lone ESC waits for the rest of an escape sequence (an arrow key's
#: "ESC [ A" normally arrives in one read; over ssh it may be split).
ESC_WAIT_S = 0.05

_ARROWS = {"A": "up", "B": "down", "C": "right", "D": "left"}


class KeyDecoder:
    """Bytes from a terminal in raw mode -> key names.

    Printable ASCII gives the character itself; arrows (``ESC [ A`` and the
    application-mode ``ESC O A``, with or without modifiers) give "up",
    "down", "left", "right"; a lone ESC gives "esc" once ``ESC_WAIT_S`` passed
    with nothing after it; Ctrl-C gives "ctrl-c". Other sequences (function
    keys, Alt+key) and other bytes are dropped, so they cannot be mistaken for
    a key of the map.
    """

    def __init__(self, esc_wait_s: float = ESC_WAIT_S) -> None:
        self.esc_wait_s = esc_wait_s
        self._buf = b""
        self._buf_t = 0.0

    def feed(self, data: bytes, t: float) -> list[str]:
        """The keys completed by ``data`` (read at time ``t``)."""
        keys, rest = self._parse(self._buf + data, final=False)
        if rest and len(rest) <= len(data):
            self._buf_t = t  # the pending sequence began in this read
        self._buf = rest
        return keys

    def flush(self, t: float) -> list[str]:
        """Keys from an incomplete sequence that has waited long enough (a lone ESC -> "esc")."""
        if not self._buf or t - self._buf_t < self.esc_wait_s:
            return []
        keys, _rest = self._parse(self._buf, final=True)
        self._buf = b""
        return keys

    def deadline(self) -> float | None:
        """When ``flush()`` may produce a key (None: nothing pending)."""
        return self._buf_t + self.esc_wait_s if self._buf else None

    @staticmethod
    def _parse(buf: bytes, *, final: bool) -> tuple[list[str], bytes]:
        keys: list[str] = []
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b != 0x1B:
                if b == 0x03:
                    keys.append("ctrl-c")
                elif 0x20 <= b < 0x7F:
                    keys.append(chr(b))
                i += 1
                continue
            # an escape: a lone ESC, CSI "ESC [ params final", SS3 "ESC O x", or Alt+key
            if i + 1 >= n:
                if not final:
                    return keys, buf[i:]
                keys.append("esc")
                i += 1
                continue
            nxt = buf[i + 1]
            if nxt == 0x1B:  # ESC ESC: the first one was a lone Esc
                keys.append("esc")
                i += 1
                continue
            if nxt in (0x5B, 0x4F):  # "[" or "O"
                j = i + 2
                while j < n and 0x20 <= buf[j] <= 0x3F:  # parameters, intermediates
                    j += 1
                if j >= n:
                    if not final:
                        return keys, buf[i:]
                    keys.append("esc")  # a cut sequence: treat as Esc, safe (it quits)
                    return keys, b""
                fin = chr(buf[j])
                if fin in _ARROWS:
                    keys.append(_ARROWS[fin])
                i = j + 1
                continue
            i += 2  # Alt+key: dropped
        return keys, b""
