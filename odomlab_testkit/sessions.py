"""Simulated sessions made once and shared: ``robotd simulate`` keyed by its options.

Tests in many modules need a simulated session and most need the same few
kinds; a ``SimSessions`` makes each distinct one once (the tests' session-scoped
``sim_sessions`` fixture holds one per pytest-xdist worker, under its own
temporary folder, so no two processes ever write the same session). A shared
session is for reading: a test that changes one copies it first.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from odomlab_testkit.robotd import cli_env

#: one row of a drive script: linear (m/s), angular (rad/s), duration (s)
Segment = tuple[float, float, float]


@dataclass(frozen=True)
class Sim:
    """The options of one ``robotd simulate`` (``config``: robot TOML text, not a path)."""

    duration: float
    camera: bool = True
    seed: int | None = None
    drive: str | None = None  # a built-in pattern (simulate's default: random)
    script: tuple[Segment, ...] | None = None  # a drive script instead of a pattern
    config: str | None = None
    rate: float | None = None


def script_toml(segments: tuple[Segment, ...]) -> str:
    """A drive script (``--drive-script``) of these segments."""
    return "".join(
        f"[[segments]]\nlinear = {v}\nangular = {w}\nduration = {d}\n" for v, w, d in segments
    )


class SimSessions:
    """Makes each distinct simulated session once, under ``root``; ``calls`` counts the runs."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.calls = 0
        self._made: dict[Sim, Path] = {}
        self._pending: set[Sim] = set()  # being named for a run

    def __call__(
        self,
        duration: float,
        *,
        camera: bool = True,
        seed: int | None = None,
        drive: str | None = None,
        script: tuple[Segment, ...] | None = None,
        config: str | None = None,
        rate: float | None = None,
    ) -> Path:
        """The session for these options (see ``Sim``), made if not made yet."""
        sim = Sim(duration, camera, seed, drive, script, config, rate)
        return self.many({"s": sim})["s"]

    def many(self, sims: dict[str, Sim]) -> dict[str, Path]:
        """Several sessions; the ones not made yet are simulated side by side."""
        todo = {
            sim: self._args(sim) for sim in dict.fromkeys(sims.values()) if sim not in self._made
        }
        procs = {
            sim: subprocess.Popen(
                [sys.executable, "-m", "robot.cli", "simulate", *args, "-q"],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.PIPE,
                text=True,
                env=cli_env(),
            )
            for sim, args in todo.items()
        }
        self.calls += len(procs)
        self._pending.clear()
        for sim, p in procs.items():
            _, err = p.communicate(timeout=300)
            if p.returncode != 0:
                raise RuntimeError(f"robotd simulate {' '.join(todo[sim])}: {err}")
            self._made[sim] = Path(todo[sim][-1])
        return {name: self._made[sim] for name, sim in sims.items()}

    def _args(self, sim: Sim) -> list[str]:
        stem = self.root / f"s{self.calls + len(self._pending):03d}"
        self._pending.add(sim)
        args = ["--duration", f"{sim.duration:g}"]
        if not sim.camera:
            args.append("--no-camera")
        if sim.seed is not None:
            args += ["--seed", str(sim.seed)]
        if sim.drive is not None:
            args += ["--drive", sim.drive]
        if sim.rate is not None:
            args += ["--rate", f"{sim.rate:g}"]
        if sim.config is not None:
            cfg = stem.with_suffix(".toml")
            cfg.write_text(sim.config)
            args += ["--config", str(cfg)]
        if sim.script is not None:
            script = stem.with_suffix(".drive.toml")
            script.write_text(script_toml(sim.script))
            args += ["--drive-script", str(script)]
        return [*args, "--out", str(stem)]
