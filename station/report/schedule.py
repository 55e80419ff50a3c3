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
  Dask's worker defaults cost CPU here: the statistical profiler
  (``distributed.worker.profile.enabled``) and the nanny's 64 KiB
  ``MALLOC_TRIM_THRESHOLD_`` (``distributed.nanny.pre-spawn-environ``);
  bench/process.py turns both off and measured 19 % less CPU for the same
  tasks (97 s against 79 s, serial 51 s).

The driver (:class:`Processing`) keeps the tasks whose inputs exist in a
queue and hands the executor one more than it has workers: the task on the
longest chain first (:data:`SCAN_COST`), so no worker is left with a long one
at the end. Per session: its ground truth, a task per group of methods
(``tasks.method_groups``), one per model, one per run of the report's SLAM
experiment (fed by the table's trajectory of its odometry input, when the
table has it), then one that evaluates, draws the maps and the figures; the
calibrated kinematics wait for the fit on the calibration session's ground
truth. It assembles the results in the sessions' and the registry's order,
so any executor gives the same results as the serial one.
"""

from __future__ import annotations

import heapq
import itertools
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
from shared.session import read_manifest
from shared.trajectory import Trajectory
from station.odometry import calibrated as calib
from station.odometry.methods import METHODS
from station.odometry.registry import needs_fit
from station.report import tasks
from station.report.collect import SessionResult, Truth, ground_truth
from station.report.slam_section import SLAM_METHODS, SlamRun, fed_inputs, slam_methods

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
    pool = _Pool(workers, ctx)
    try:
        yield pool
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


class _Pool(ProcessPoolExecutor):
    def __init__(self, workers: int, ctx: Any) -> None:
        super().__init__(max_workers=workers, mp_context=ctx)
        self.workers = workers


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


#: rough CPU seconds per LiDAR scan of each kind of task (cProfile'd on simulated sessions
#: of a minute: rbpf 23 ms, graph 16 ms, ICP scan matching 17 ms; the evaluation, maps and
#: figures 60 ms, their maps drawing at most MAX_SCANS scans), and per record of anything
#: else. Only their order matters: the longest chains start first, so no worker is left
#: with a long task at the end.
SCAN_COST = {"rbpf": 0.023, "graph": 0.016, "scan_matching": 0.017, "slam_front": 0.055}
FINISH_SCAN_COST = 0.06
RECORD_COST = 1e-4
FRAME_COST = 0.05  # ground truth from the overhead camera


@dataclass
class _Session:
    folder: Path
    waiting: int  # method groups, models and SLAM runs not back yet
    scans: int
    records: int
    frames: int
    truth: Truth | None = None
    outcomes: dict[str, tasks.Outcome] = field(default_factory=dict)
    slam: dict[tuple[str, str], list[SlamRun]] = field(default_factory=dict)  # (input, method)

    def cost(self, per_scan: float) -> float:
        return per_scan * self.scans + RECORD_COST * self.records


@dataclass
class _Task:
    row: int
    what: str
    then: Callable[[Any], None]
    fn: Callable[..., Any]
    args: tuple[Any, ...]


@dataclass
class TaskTime:
    """One task's times (timings.json)."""

    row: str
    what: str
    cpu_s: float  # the task's own (its thread's)
    process_cpu_s: float  # its process's meanwhile
    wall_s: float


@dataclass
class Processing:
    """Everything ``station process`` computes, as tasks on an executor."""

    sessions: list[Path]
    cal_session: Path | None
    camera: Path | None
    models: list[Path]
    methods: list[str]
    out: Path
    #: the report's SLAM experiment (slam_section): asked for, as it is ten SLAM runs a session
    slam_experiment: bool = False
    calibration: calib.Calibration | None = field(default=None, init=False)
    times: list[TaskTime] = field(default_factory=list, init=False)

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
        self._slam = slam_methods(self.methods) if self.slam_experiment else []
        self._slam_inputs = fed_inputs() if self._slam else []

    def rows(self) -> list[tuple[str, int]]:
        """(name, tasks) per row of the progress display: the sessions, then the calibration."""
        per = len(self._groups) + len(self.models) + len(self._slam_inputs) * len(self._slam)
        per += 2  # ground truth, evaluation and maps
        rows = [(f.name, per) for f in self.sessions]
        if self.cal_session is not None:
            rows.append((f"{self.cal_session.name} (calibration)", 2))
        return rows

    def run(self, ex: Executor, done: Done) -> list[SessionResult]:
        """Submit, wait, assemble; ``done(row, what)`` as each task comes back.

        A task is submitted when its inputs exist and a worker is (about to be) free:
        with workers, the ready task on the longest chain first (a SLAM run, then the
        tasks whose results feed one); in this process session by session, which keeps
        the memo of decoded sessions small (tasks.session_input).
        """
        inline = isinstance(ex, InlineExecutor)
        finished: queue.SimpleQueue[tuple[Future[tasks.Timed], _Task]] = queue.SimpleQueue()
        ready: list[tuple[tuple[float, ...], int, _Task]] = []
        seq = itertools.count()
        running = 0
        names = [f.name for f in self.sessions]
        if self.cal_session is not None:
            names.append(self.cal_session.name)
        results: list[SessionResult | None] = [None] * len(self.sessions)
        waiting = len(self._groups) + len(self.models) + len(self._slam_inputs) * len(self._slam)
        states = [_Session(f, waiting, *_counts(f)) for f in self.sessions]
        slam_cost = max((SCAN_COST[SLAM_METHODS[m]] for m in self._slam), default=0.0)

        def add(row: int, what: str, cost: float, then: Callable[[Any], None], fn: Any,
                *args: Any) -> None:  # fmt: skip
            # in this process: the calibration first, then session by session, in order
            key = (-1.0 if row == len(self.sessions) else row,) if inline else (-cost,)
            heapq.heappush(ready, (key, next(seq), _Task(row, what, then, fn, args)))

        def pump() -> None:
            nonlocal running
            # one more than the workers, so none waits for the driver between two tasks
            while ready and running < (1 if inline else capacity(ex) + 1):
                task = heapq.heappop(ready)[2]
                running += 1
                ex.submit(tasks.timed, task.fn, *task.args).add_done_callback(back(task))

        def back(task: _Task) -> Callable[[Future[tasks.Timed]], None]:
            return lambda f: finished.put((f, task))

        def outcomes(i: int) -> Callable[[Any], None]:
            def then(value: list[tasks.Outcome] | tasks.Outcome) -> None:
                for o in value if isinstance(value, list) else [value]:
                    states[i].outcomes[o.name] = o
                    for m in self._slam if o.name in self._slam_inputs else []:
                        slam_task(i, o.name, m, o.trajectory)
                states[i].waiting -= 1
                maybe_finish(i)

            return then

        def slam_task(i: int, od: str, m: str, traj: Trajectory | None) -> None:
            def then(runs: list[SlamRun]) -> None:
                states[i].slam[od, m] = runs
                states[i].waiting -= 1
                maybe_finish(i)

            add(
                i, f"{m} from {od}", states[i].cost(SCAN_COST[SLAM_METHODS[m]]), then,
                tasks.run_slam_input, self.sessions[i], od, m, traj,
            )  # fmt: skip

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
            runs = None
            if self._slam:
                runs = [r for od in self._slam_inputs for m in self._slam for r in s.slam[od, m]]

            def then(r: SessionResult) -> None:
                results[i] = r

            add(
                i, "evaluation, maps", s.cost(FINISH_SCAN_COST), then, tasks.finish_session,
                s.folder, s.truth, ordered, self._labels, out, runs,
            )  # fmt: skip

        def method_tasks(i: int, calibrated: bool) -> None:
            for group in self._groups:
                if needs_fit(group) != calibrated:
                    continue
                cost = states[i].cost(sum(SCAN_COST.get(METHODS[n].shares, 0.0) for n in group))
                if any(n in self._slam_inputs for n in group):
                    cost += states[i].cost(slam_cost)  # (the SLAM runs it feeds wait for it)
                add(
                    i, ", ".join(group), cost, outcomes(i), tasks.run_methods, self.sessions[i],
                    group, self.calibration,
                )  # fmt: skip

        def got_calibration(c: calib.Calibration) -> None:
            self.calibration = c
            for i in range(len(self.sessions)):
                method_tasks(i, calibrated=True)

        def cal_truth(truth: Truth) -> None:
            assert self.cal_session is not None
            add(
                cal_row, "calibration of the kinematics", 0.0, got_calibration,
                tasks.fit_calibration, self.cal_session, truth[0], truth[1],
            )  # fmt: skip

        cal_row = len(self.sessions)
        if self.cal_session is not None:
            cost = _counts(self.cal_session)[2] * FRAME_COST
            add(cal_row, "ground truth", cost, cal_truth, ground_truth, self.cal_session,
                self.camera)  # fmt: skip
        for i, folder in enumerate(self.sessions):
            cost = states[i].frames * FRAME_COST
            add(i, "ground truth", cost, got_truth(i), ground_truth, folder, self.camera)
            method_tasks(i, calibrated=False)
            if self.cal_session is None:  # the calibrated method (if asked) says it has none
                method_tasks(i, calibrated=True)
            for od in self._slam_inputs if self._slam else []:
                if od not in self.methods:  # else it waits for the table's trajectory
                    for m in self._slam:
                        slam_task(i, od, m, None)
            for model in self.models:
                add(i, f"model {model.name}", states[i].cost(0.0), outcomes(i), tasks.run_model,
                    folder, model)  # fmt: skip
        pump()
        while running:
            fut, task = finished.get()
            running -= 1
            timed = fut.result()  # a task's exception is raised here, with its traceback
            times = (timed.cpu_s, timed.process_cpu_s, timed.wall_s)
            self.times.append(TaskTime(names[task.row], task.what, *times))
            done(task.row, task.what)
            task.then(timed.value)
            pump()
        assert not ready and all(r is not None for r in results)
        return [r for r in results if r is not None]


def _counts(folder: Path) -> tuple[int, int, int]:
    """(LiDAR scans, records, frames) of the session: what its tasks' costs scale with."""
    c = read_manifest(folder).counts
    return c.lidar_scans, c.records, c.frames


def capacity(ex: Executor) -> int:
    """How many tasks ``ex`` runs at once (a Dask cluster's threads, asked each time: it may
    grow or shrink)."""
    if isinstance(ex, InlineExecutor):
        return 1
    if isinstance(ex, _Pool):
        return ex.workers
    client = getattr(ex, "_client", None)  # (where distributed's ClientExecutor keeps it)
    return max(1, sum(client.nthreads().values())) if client is not None else 1
