"""``station doctor``: check the link step by step and say the fix for the first problem.

Local keys, the pinned robot key, the robot's name, reachability of the
control port, the robot's own key against the pinned one, and authorization
(a status request). Each check is one row: what, ok or not, and the fix.
"""

from __future__ import annotations

import os
import socket
import stat
from dataclasses import dataclass

from shared.keys import KeyFileError, fingerprint, load_public, load_secret
from station.config import StationConfig
from station.key_pin import PinError, fetch_robot_key
from station.link_diagnosis import FIX_REFUSED, FIX_TIMEOUT


@dataclass
class Check:
    what: str
    ok: bool
    detail: str
    fix: str = ""


def run_checks(cfg: StationConfig, timeout_s: float = 3.0) -> list[Check]:
    out: list[Check] = []
    secret = cfg.keys_path / "station.key_secret"
    try:
        public, _ = load_secret(secret)
        mode = stat.S_IMODE(os.stat(secret).st_mode)
        loose = mode & 0o077
        out.append(
            Check(
                "station key pair",
                not loose,
                f"{secret} ({fingerprint(public)}), mode {mode:04o}",
                f"chmod 600 {secret}" if loose else "",
            )
        )
    except KeyFileError as e:
        out.append(Check("station key pair", False, str(e), "station keys init"))
        return out
    try:
        pinned = load_public(cfg.robot_key_path)
        out.append(Check("pinned robot key", True, f"{cfg.robot_key_path} ({fingerprint(pinned)})"))
    except KeyFileError as e:
        out.append(Check("pinned robot key", False, str(e), f"station keys pin {cfg.robot}"))
        return out
    try:
        addr = socket.getaddrinfo(cfg.robot, cfg.control_port, type=socket.SOCK_STREAM)[0][4][0]
        out.append(Check("robot address", True, f"{cfg.robot} -> {addr}"))
    except (socket.gaierror, UnicodeError) as e:
        out.append(Check("robot address", False, f"{cfg.robot}: {e}", "check --robot / robot ="))
        return out
    try:
        with socket.create_connection((cfg.robot, cfg.control_port), timeout=timeout_s):
            pass
        out.append(Check("control port", True, f"{cfg.robot}:{cfg.control_port} accepts"))
    except ConnectionRefusedError:
        out.append(Check("control port", False, FIX_REFUSED, "start robotd; check control_port"))
        return out
    except OSError:
        out.append(Check("control port", False, FIX_TIMEOUT, "check the address and network"))
        return out
    try:
        offered = fetch_robot_key(cfg.robot, cfg.key_port, timeout_s)
        same = offered == pinned
        out.append(
            Check(
                "robot key",
                same,
                f"robot offers {fingerprint(offered)}" + ("" if same else ": NOT the pinned one"),
                "" if same else "verify with robotd keys show, then station keys pin --force",
            )
        )
    except PinError as e:  # the key port may be off: the handshake below still tells
        out.append(Check("robot key", True, f"not offered ({e}); checked by the handshake"))
    out.append(_authorized(cfg, public, timeout_s))
    return out


def _authorized(cfg: StationConfig, public: bytes, timeout_s: float) -> Check:
    from station.client import RobotClient, RobotError, RobotTimeout, RobotUnreachable

    what = "authorized"
    try:
        with RobotClient(cfg) as c:
            c.status(timeout_s=timeout_s)
        return Check(what, True, "the robot answers this station")
    except RobotUnreachable as e:
        fix = f"on the robot: robotd keys authorize station.key ({fingerprint(public)})"
        return Check(what, False, str(e), fix if "refused this station" in str(e) else "")
    except RobotTimeout as e:
        return Check(what, False, str(e), "is robotd running on that port?")
    except RobotError as e:
        return Check(what, False, str(e), "")
