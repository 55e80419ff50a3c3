"""Where the tasks of ``station process`` run, and the one driver that feeds them.

The tasks (:mod:`station.report.tasks`) run on a ``concurrent.futures``
executor, one of three:

- ``workers=1``: in this process, one after another (:class:`InlineExecutor`);
- ``workers=N``: a local process pool (forkserver: the workers start from a
  clean process that has already imported the tasks, not from a copy of this
  one with its progress thread);
- ``scheduler=ADDRESS``: a Dask distributed cluster, through the client's own
  ``concurrent.futures`` face (``Client.get_executor``). Its workers need
  odomlab installed and the session and output folders at the same paths.

The driver (:class:`Processing`) submits every task whose inputs exist and
the rest as results arrive: per session its ground truth, a task per group of
methods (``tasks.method_groups``), one per model, then one that evaluates and
draws the maps; the calibrated kinematics wait for the fit on the calibration
session's ground truth. It assembles the results in the sessions' and the
registry's order, so any executor gives the same results as the serial one.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ProcessPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

from shared.errors import UserError
from station.odometry import calibrated as calib
from station.odometry.methods import METHODS
from station.odometry.registry import needs_fit
from station.report import tasks
from station.report.collect import SessionResult, Truth, ground_truth
from station.report.slam_section import SlamRun, fed_inputs, slam_methods

T = TypeVar("T")
Done = Callable[[int, str], None]  # (row, what finished): for the progress display
#: how long to wait for a Dask scheduler to answer
CONNECT_TIMEOUT_S = 10


class SchedulerError(UserError, ValueError):
    """The Dask scheduler given cannot be reached (one line for the user)."""


class InlineExecutor(Executor):
    """Runs each task at once, in this process: the serial reference."""

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        f: Future[T] = Future()
        try:
            f.set_result(fn(*args, **kwargs))
        except BaseException as e:
            f.set_exception(e)
        return f


def default_workers() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


@contextmanager
def executor(workers: int, scheduler: str | None = None) -> Iterator[Executor]:
    """The executor for ``workers`` local processes, or for the Dask cluster at ``scheduler``."""
    if scheduler:
        with _dask(scheduler) as ex:
            yield ex
        return
    if workers <= 1:
        yield InlineExecutor()
        return
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([tasks.__name__])
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=ctx)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


@contextmanager
def _dask(address: str) -> Iterator[Executor]:
    from distributed import Client

    try:
        client = Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError, ValueError) as e:
        raise SchedulerError(f"--scheduler {address}: cannot connect ({e})") from e
    try:
        # pure=False: a task is a run, not a value to deduplicate by its arguments
        ex = client.get_executor(pure=False)
        try:
            yield ex
        except BaseException:
            ex.shutdown(wait=False)
            raise
        ex.shutdown()
    finally:
        client.close()


@dataclass
class _Session:
    folder: Path
    waiting: int  # method groups and models not back yet
    truth: Truth | None = None
    outcomes: dict[str, tasks.Outcome] = field(default_factory=dict)
    slam: dict[str, list[SlamRun]] = field(default_factory=dict)  # odometry input -> runs


@dataclass
class Processing:
    """Everything ``station process`` computes, as tasks on an executor."""

    sessions: list[Path]
    cal_session: Path | None
    camera: Path | None
    models: list[Path]
    methods: list[str]
    out: Path
    calibration: calib.Calibration | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        self._groups = tasks.method_groups(self.methods)
        self._labels = {
            name: tasks.Label(name, METHODS[name].description, f"{name.replace('+', '_')}.tum")
            for name in self.methods
        }
        for m in self.models:
            self._labels[m.name] = tasks.Label(
                f"learned: {m.stem}", f"network from {m}", f"learned_{m.stem}.tum"
            )
        self._order = [*self.methods, *(m.name for m in self.models)]
        # the report's SLAM experiment: the SLAM methods asked for, from each odometry input
        self._slam = slam_methods(self.methods)
        self._slam_inputs = fed_inputs() if self._slam else []

    def rows(self) -> list[tuple[str, int]]:
        """(name, tasks) per row of the progress display: the sessions, then the calibration."""
        per = len(self._groups) + len(self.models) + len(self._slam_inputs)
        per += 2  # ground truth, evaluation and maps
        rows = [(f.name, per) for f in self.sessions]
        if self.cal_session is not None:
            rows.append((f"{self.cal_session.name} (calibration)", 2))
        return rows

    def run(self, ex: Executor, done: Done) -> list[SessionResult]:
        """Submit, wait, assemble; ``done(row, what)`` as each task comes back."""
        finished: queue.SimpleQueue[tuple[Future[Any], int, str, Callable[[Any], None]]]
        finished = queue.SimpleQueue()
        pending = 0
        results: list[SessionResult | None] = [None] * len(self.sessions)
        waiting = len(self._groups) + len(self.models) + len(self._slam_inputs)
        states = [_Session(f, waiting) for f in self.sessions]

        def submit(row: int, what: str, then: Callable[[Any], None], fn: Any, *args: Any) -> None:
            nonlocal pending
            pending += 1
            fut = ex.submit(fn, *args)
            fut.add_done_callback(lambda f: finished.put((f, row, what, then)))

        def outcomes(i: int) -> Callable[[Any], None]:
            def then(value: list[tasks.Outcome] | tasks.Outcome) -> None:
                for o in value if isinstance(value, list) else [value]:
                    states[i].outcomes[o.name] = o
                states[i].waiting -= 1
                maybe_finish(i)

            return then

        def slam_runs(i: int, odometry: str) -> Callable[[list[SlamRun]], None]:
            def then(runs: list[SlamRun]) -> None:
                states[i].slam[odometry] = runs
                states[i].waiting -= 1
                maybe_finish(i)

            return then

        def got_truth(i: int) -> Callable[[Truth], None]:
            def then(truth: Truth) -> None:
                states[i].truth = truth
                maybe_finish(i)

            return then

        def maybe_finish(i: int) -> None:
            s = states[i]
            if s.truth is None or s.waiting:
                return
            ordered = [s.outcomes[n] for n in self._order]
            out = self.out / s.folder.name
            runs = [r for od in self._slam_inputs for r in s.slam[od]] if self._slam else None

            def then(r: SessionResult) -> None:
                results[i] = r

            submit(
                i, "evaluation, maps", then, tasks.finish_session, s.folder, s.truth, ordered,
                self._labels, out, runs,
            )  # fmt: skip

        def method_tasks(i: int, calibrated: bool, shared: bool | None = None) -> None:
            for names in self._groups:
                if shared is not None and bool(METHODS[names[0]].shares) != shared:
                    continue
                if needs_fit(names) == calibrated:
                    what = ", ".join(names)
                    submit(
                        i, what, outcomes(i), tasks.run_methods, self.sessions[i], names,
                        self.calibration,
                    )  # fmt: skip

        def got_calibration(c: calib.Calibration) -> None:
            self.calibration = c
            for i in range(len(self.sessions)):
                method_tasks(i, calibrated=True)

        def cal_truth(truth: Truth) -> None:
            assert self.cal_session is not None
            submit(
                cal_row, "calibration of the kinematics", got_calibration, tasks.fit_calibration,
                self.cal_session, truth[0], truth[1],
            )  # fmt: skip

        cal_row = len(self.sessions)
        if self.cal_session is not None:
            submit(cal_row, "ground truth", cal_truth, ground_truth, self.cal_session, self.camera)
        for i, folder in enumerate(self.sessions):
            submit(i, "ground truth", got_truth(i), ground_truth, folder, self.camera)
        # with workers, every session's costly tasks (a shared result) before the quick ones,
        # so no worker is left with a long one at the end; in this process, session by
        # session, which decodes each log once (tasks.session_input keeps the last ones)
        inline = isinstance(ex, InlineExecutor)
        for shared in (None,) if inline else (True, False):
            for i in range(len(self.sessions)):
                if shared is not False:  # (costly: with the shared results)
                    for od in self._slam_inputs:
                        submit(
                            i, f"SLAM from {od}", slam_runs(i, od), tasks.run_slam_input,
                            self.sessions[i], od, self._slam,
                        )  # fmt: skip
                method_tasks(i, calibrated=False, shared=shared)
                if self.cal_session is None:  # the calibrated method (if asked) says it has none
                    method_tasks(i, calibrated=True, shared=shared)
        for i, folder in enumerate(self.sessions):
            for m in self.models:
                submit(i, f"model {m.name}", outcomes(i), tasks.run_model, folder, m)
        while pending:
            fut, row, what, then = finished.get()
            pending -= 1
            value = fut.result()  # a task's exception is raised here, with its traceback
            done(row, what)
            then(value)
        assert all(r is not None for r in results)
        return [r for r in results if r is not None]
