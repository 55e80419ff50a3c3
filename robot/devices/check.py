"""``robotd check``: open every configured device, read for a while, say what to fix.

Every device is opened the way the daemon opens it (``robot.devices.backends``)
and read concurrently for a few seconds, so a board that enumerates but never
streams, or an IMU that answers but is slow, shows up too, not only an absent
one. Nothing here may end in a traceback: a failure to open is a row in the
table, with the likely fix.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

from robot.clock import MonotonicClock
from robot.config import Config
from robot.devices import backends
from robot.devices.base import CheckHints, Device, Drainable, Inspectable


@dataclass
class CheckRow:
    device: str
    where: str
    found: bool
    state: str
    rate_hz: float
    errors: int
    fix: str

    @property
    def healthy(self) -> bool:
        return self.state in ("ok", "simulated")


def _fix(where: str, state: str, reason: str, found: bool, hints: CheckHints) -> str:
    if state == "ok":
        return ""
    r = reason.lower()
    if "permission" in r and hints.group:
        return f"permission denied on {where}: add the daemon's user to the {hints.group} group"
    if "no i2c bus" in r:
        return f"{reason}: enable I2C (raspi-config, or dtparam=i2c_arm=on) or fix `bus`"
    if not found:
        return f"no device at {where}: {hints.absent}"
    if hints.silent and r.startswith("no ") and where.lower() in r:
        return f"{where} is open but silent: {hints.silent}"
    return reason


def _row(kind: str, dev: Device) -> CheckRow:
    h = dev.health()
    if not isinstance(dev, Inspectable):  # a device without the check's interface: its health
        return CheckRow(kind, "-", True, h.state, 0.0, 0, "" if h.state == "ok" else h.reason)
    found = dev.found
    fix = _fix(dev.where, h.state, h.reason, found, dev.hints)
    return CheckRow(kind, dev.where, found, h.state, dev.rate_hz(), dev.stats.errors, fix)


def check_devices(cfg: Config, seconds: float = 3.0) -> list[CheckRow]:
    """Open every configured real device as the rig would, stream for ``seconds``, one row each."""
    ctx = backends.BuildContext(cfg, MonotonicClock())
    rows: dict[str, CheckRow] = {}
    opened: dict[str, Device] = {}
    order = []
    for kind, backend, sec in backends.configured(cfg):
        order.append(kind)
        if backend == "sim":
            rows[kind] = CheckRow(kind, "(simulated)", True, "simulated", 0.0, 0, "")
            continue
        try:
            opened[kind] = backends.build(kind, backend, sec, ctx)
        except Exception as e:
            rows[kind] = CheckRow(kind, "-", False, "lost", 0.0, 0, str(e))
    try:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            for dev in opened.values():
                if isinstance(dev, Drainable):
                    with contextlib.suppress(Exception):
                        dev.read()  # as the sampler would: a stream's queue stays short
            time.sleep(0.05)
        rows.update({kind: _row(kind, dev) for kind, dev in opened.items()})
    finally:
        for dev in opened.values():
            with contextlib.suppress(Exception):
                dev.close()
    return [rows[k] for k in order]


def format_table(rows: list[CheckRow]) -> str:
    head = ("device", "port/address", "found", "state", "rate", "errors", "fix")
    body = [
        (
            r.device,
            r.where,
            "yes" if r.found else "NO",
            r.state,
            f"{r.rate_hz:.0f} Hz" if r.rate_hz else "-",
            str(r.errors),
            r.fix,
        )
        for r in rows
    ]
    widths = [max(len(x[i]) for x in [head, *body]) for i in range(len(head) - 1)]
    lines = []
    for row in [head, *body]:
        cells = [c.ljust(w) for c, w in zip(row[:-1], widths, strict=True)]
        lines.append("  ".join([*cells, row[-1]]).rstrip())
    return "\n".join(lines)
