"""A real ``robotd run`` on free loopback ports with fresh CurveZMQ keys, and a station
config that reaches it: what the tests, ``bench/link.py`` and ``scripts/demo.py`` start.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def cli_env() -> dict[str, str]:
    """The environment for a child CLI: this tree's code, no systemd notification socket."""
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO)
    env.pop("NOTIFY_SOCKET", None)
    env.pop("WATCHDOG_USEC", None)
    return env


def run_cli(*args: str, echo: bool = False) -> subprocess.CompletedProcess[str]:
    """``python -m robot.cli ...`` or ``station.cli ...``; a failure raises with its stderr."""
    if echo:  # the demo shows what it runs
        print(f"$ {' '.join(args)}", flush=True)
    r = subprocess.run(
        [sys.executable, "-m", *args], capture_output=not echo, text=True, env=cli_env()
    )
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} exited with {r.returncode}: {r.stderr}")
    return r


@dataclass(frozen=True)
class Keys:
    """A robot's state folder (its key pair, the authorized stations) and a station's keys."""

    state: Path
    station_keys: Path

    @property
    def robot_key(self) -> Path:
        return self.state / "keys" / "robot.key"


def fresh_keys(root: Path, *, echo: bool = False) -> Keys:
    """Key pairs for a robot and a station under ``root`` (kept if there); the robot
    authorizes the station."""
    keys = Keys(root / "robot", root / "station-keys")
    state = ("--sim", "--state-dir", str(keys.state))
    if not keys.robot_key.exists():
        run_cli("robot.cli", "keys", "init", *state, echo=echo)
    if not (keys.station_keys / "station.key").exists():
        run_cli("station.cli", "keys", "init", "--keys-dir", str(keys.station_keys), echo=echo)
    station_key = str(keys.station_keys / "station.key")
    run_cli("robot.cli", "keys", "authorize", *state, station_key, echo=echo)
    return keys


class RobotdFailed(RuntimeError):
    """robotd exited or never answered; the message holds its log."""


class Robotd:
    """``robotd run`` (``--sim`` unless ``rig_args`` says otherwise) on free loopback ports
    (``--insecure``: no CurveZMQ, for measuring what it costs).

    Writes ``root/station.toml`` for it (``env`` points the station CLI there)
    and waits until it answers; a failure to start stops it and raises
    ``RobotdFailed``. ``stop()`` sends SIGTERM (SIGKILL after 15 s).
    """

    def __init__(
        self,
        root: Path,
        extra_args: tuple[str, ...] = (),
        *,
        keys: Keys | None = None,
        rig_args: tuple[str, ...] = ("--sim",),
        station_settings: str = "",
        insecure: bool = False,
        log_mode: str = "w",
        ready_timeout_s: float = 60.0,
    ) -> None:
        self.root = root
        self.insecure = insecure
        self.keys = keys or fresh_keys(root)
        self.state, self.station_keys = self.keys.state, self.keys.station_keys
        self.data = root / "data"
        self.control_port, self.telemetry_port, self.key_port = (
            free_port(),
            free_port(),
            free_port(),
        )
        self.config = root / "station.toml"
        self.config.write_text(
            f'robot = "127.0.0.1"\ncontrol_port = {self.control_port}\n'
            f"telemetry_port = {self.telemetry_port}\n"
            f'robot_key = "{self.keys.robot_key}"\n'
            f'keys_dir = "{self.station_keys}"\ndata_dir = "{self.data}"\n{station_settings}'
        )
        self.env = cli_env()
        self.env["ODOMLAB_STATION_CONFIG"] = str(self.config)
        self.log_path = root / "robotd.log"
        self.log: IO[str] = open(self.log_path, log_mode)  # noqa: SIM115 (closed in stop())
        ports = ("--control-port", str(self.control_port), "--telemetry-port",
                 str(self.telemetry_port), "--key-port", str(self.key_port))  # fmt: skip
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "robot.cli", "run", *rig_args,
             "--state-dir", str(self.state), *ports, *extra_args,
             *(["--insecure"] if insecure else [])],
            stdout=self.log, stderr=subprocess.STDOUT, text=True, env=cli_env(),
        )  # fmt: skip
        try:
            self.wait_ready(ready_timeout_s)
        except BaseException:
            self.stop()  # never leave a robotd behind
            raise

    def client(self, **kw: Any) -> Any:
        """A ``station.client.RobotClient`` for this robot (use it as a context manager)."""
        from station.client import RobotClient
        from station.config import load_station_config

        kw.setdefault("insecure", self.insecure)
        return RobotClient(load_station_config(self.config, {}), **kw)

    def station(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        """The station CLI, configured for this robot."""
        return subprocess.run(
            [sys.executable, "-m", "station.cli", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env=self.env,
        )

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Until robotd answers ``status``: it must bind and load the authorized keys first."""
        from station.client import RobotTimeout

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                self.log.flush()
                raise RobotdFailed(f"robotd exited: {self.log_path.read_text()}")
            with self.client() as c:
                try:
                    c.call("status", timeout_s=1.0)
                    return
                except RobotTimeout:
                    continue
        raise RobotdFailed(f"robotd never answered: {self.log_path.read_text()}")

    def restart(self) -> None:
        """Start the (killed or stopped) robotd again, same state folder, ports and arguments."""
        self.proc.wait()
        self.log.close()
        self.log = open(self.log_path, "a")  # noqa: SIM115 (closed in stop())
        self.proc = subprocess.Popen(
            self.proc.args, stdout=self.log, stderr=subprocess.STDOUT, text=True, env=cli_env()
        )
        self.wait_ready()

    def stop(self) -> int:
        """SIGTERM, SIGKILL if it has not exited in 15 s; its exit code."""
        return terminate(self.proc, self.log)


def terminate(proc: subprocess.Popen[Any], log: IO[str] | None = None) -> int:
    """SIGTERM a daemon, SIGKILL it if it does not exit in 15 s; its exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if log is not None and not log.closed:
        log.close()
    return proc.returncode
