"""A new device kind is one class and one line of the backend table: here a thermometer that
sends its readings as UDP datagrams on loopback. It shows up in ``robotd check`` and in every
record of a session, with no change to the rig, the check, the sampler or the records."""

from __future__ import annotations

import itertools
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import msgspec
import numpy as np
import pytest

from robot.cli import main as robotd_main
from robot.config import config_from_dict, config_to_dict, load_config
from robot.devices import backends
from robot.devices.backends import BuildContext
from robot.devices.base import SampleBatch
from robot.devices.runtime import DeviceRuntime
from shared.session import SessionReader
from tests.conftest import wait_for

RATE_HZ = 50.0


class UdpThermometer(DeviceRuntime[socket.socket]):
    """Degrees Celsius, one ASCII number a datagram, to a UDP port on 127.0.0.1."""

    name = "thermo"
    noun = "readings"
    error_noun = "unreadable datagrams"
    fields = ("celsius",)

    class Config(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
        backend: str
        port: int
        rate_hz: float = RATE_HZ

    def __init__(self, port: int, rate_hz: float, ctx: BuildContext) -> None:
        super().__init__(f"udp:127.0.0.1:{port}", now_ns=ctx.clock.now_ns, expected_hz=rate_hz)
        self.port = port
        self._t: list[int] = []
        self._v: list[float] = []
        self.start()

    @classmethod
    def from_config(cls, cfg: UdpThermometer.Config, ctx: BuildContext) -> UdpThermometer:
        return cls(cfg.port, cfg.rate_hz, ctx)

    def open(self) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", self.port))
        s.settimeout(0.05)
        return s

    def serve(self, handle: socket.socket) -> str:
        while not self.stopping:
            try:
                data = handle.recv(64)
            except TimeoutError:
                continue
            now = self.now_ns()
            with self._lock:
                try:
                    self._v.append(float(data))
                except ValueError:
                    self.flag_errors(now)
                    continue
                self._t.append(now)
                self.stats.samples += 1
                self.received(now)
        return "closed"

    def release(self, handle: socket.socket) -> None:
        handle.close()

    def read(self) -> SampleBatch:
        with self._lock:
            t, v, self._t, self._v = self._t, self._v, [], []
        return SampleBatch(np.array(t, dtype=np.int64), np.array(v, dtype=np.float64)[:, None])


@pytest.fixture
def thermometer(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[int, list[float]]]:
    """The table line, and a thermometer sending 20.00, 20.01, ... at 50 Hz to a free port."""
    monkeypatch.setitem(backends.BACKENDS, ("thermo", "udp"), UdpThermometer)  # the one line
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    sent: list[float] = []
    stop = threading.Event()

    def send() -> None:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            while not stop.wait(1 / RATE_HZ):
                value = round(20.0 + 0.01 * len(sent), 2)
                s.sendto(f"{value:.2f}".encode(), ("127.0.0.1", port))
                sent.append(value)

    t = threading.Thread(target=send, daemon=True)
    t.start()
    yield port, sent
    stop.set()
    t.join()


def config(tmp_path: Path, thermo: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(
        f'state_dir = "{tmp_path / "state"}"\n'
        '[devices.camera]\nbackend = "none"\n[devices.lidar]\nbackend = "none"\n' + thermo
    )
    return p


def test_a_new_kind_shows_in_robotd_check(
    tmp_path: Path, thermometer: tuple[int, list[float]], capsys: pytest.CaptureFixture[str]
) -> None:
    port, _ = thermometer
    cfg = config(tmp_path, f'[devices.thermo]\nbackend = "udp"\nport = {port}\n')
    assert robotd_main(["check", "--config", str(cfg), "--seconds", "1.5"]) == 0
    out = capsys.readouterr().out
    row = next(x for x in out.splitlines() if x.startswith("thermo"))
    assert f"udp:127.0.0.1:{port}" in row and " yes " in row and " ok " in row, out
    assert 30 <= float(row.split(" ok ")[1].split("Hz")[0]) <= 70  # ~50 a second
    assert "robotd check: all devices healthy" in out


def test_a_new_kind_absent_is_named_by_check(
    tmp_path: Path, thermometer: tuple[int, list[float]], capsys: pytest.CaptureFixture[str]
) -> None:
    """Its port taken by someone else: never opened, and check says where and why."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as squatter:
        squatter.bind(("127.0.0.1", 0))
        port = squatter.getsockname()[1]
        cfg = config(tmp_path, f'[devices.thermo]\nbackend = "udp"\nport = {port}\n')
        assert robotd_main(["check", "--config", str(cfg), "--seconds", "0.5"]) == 1
    out = capsys.readouterr().out
    row = next(x for x in out.splitlines() if x.startswith("thermo"))
    assert " NO " in row and " lost " in row and f"no device at udp:127.0.0.1:{port}" in row


@pytest.mark.parametrize(
    ("section", "message"),
    [
        ('[devices.thermometer]\nbackend = "udp"\n', "devices.thermometer: unknown key"),
        ('[devices.thermo]\nbackend = "tcp"\nport = 1\n', "devices.thermo.backend: no backend"),
        ('[devices.thermo]\nbackend = "udp"\nport = "x"\n', "devices.thermo.port: Expected `int`"),
        ('[devices.thermo]\nbackend = "udp"\nport = 1\nportt = 2\n', "thermo.portt: unknown key"),
        ("[devices.thermo]\nport = 1\n", "devices.thermo: a table with a `backend` key"),
    ],
)
def test_a_bad_section_for_a_new_kind_is_one_line_and_exit_2(
    tmp_path: Path,
    thermometer: tuple[int, list[float]],
    capsys: pytest.CaptureFixture[str],
    section: str,
    message: str,
) -> None:
    cfg = config(tmp_path, section)
    assert robotd_main(["check", "--config", str(cfg), "--seconds", "0.1"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and str(cfg) in err and len(err.splitlines()) == 1, err


def test_a_new_kind_round_trips_through_the_config_dict(
    tmp_path: Path, thermometer: tuple[int, list[float]]
) -> None:
    """What a session's manifest keeps of the config loads back the same."""
    cfg = load_config(config(tmp_path, '[devices.thermo]\nbackend = "udp"\nport = 9\n'))
    thermo = cfg.devices.extra["thermo"]
    assert isinstance(thermo, UdpThermometer.Config) and thermo.port == 9
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_a_new_kind_is_in_every_record(
    tmp_path: Path, thermometer: tuple[int, list[float]]
) -> None:
    port, sent = thermometer
    assert wait_for(lambda: len(sent) > 0)
    cfg = config(tmp_path, f'[devices.thermo]\nbackend = "udp"\nport = {port}\n')
    argv = ["run", "--config", str(cfg), "--no-server", "--record", "t", "--duration", "2.5"]
    assert robotd_main(argv) == 0
    (session,) = (tmp_path / "state" / "sessions").iterdir()
    reader = SessionReader(session)
    records = reader.records()
    assert len(records) >= 15  # 10 Hz for 2.5 s, less the start
    t = np.concatenate([r.extras["thermo"].as_arrays()[0] for r in records])
    v = np.concatenate([r.extras["thermo"].as_arrays()[1][:, 0] for r in records])
    assert all(r.extras["thermo"].fields == ["celsius"] for r in records)
    # record k holds the readings of (t_{k-1}, t_k], in order, none twice, none invented
    assert len(v) >= 60 and np.all(np.diff(t) > 0)
    assert set(v.round(2)) <= set(sent)
    assert np.allclose(np.diff(v), 0.01, atol=1e-6)  # every one sent meanwhile, in order
    for prev, rec in itertools.pairwise(records):
        ts = rec.extras["thermo"].as_arrays()[0]
        assert np.all(ts > prev.t_ns) and np.all(ts <= rec.t_ns)
    later = records[len(records) // 2 :]
    assert all(r.health["thermo"] == "ok" for r in later), [r.health["thermo"] for r in later]
    # the session's config names the kind where the file had it
    assert reader.manifest.config["devices"]["thermo"] == {
        "backend": "udp",
        "port": port,
        "rate_hz": RATE_HZ,
    }
