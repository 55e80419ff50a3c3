"""Training the networks: teacher-forced samples from ground truth, Adam, large batches.

A sample is one record k with ground truth at k-2, k-1 and k: the inputs are
the sensor readings of k and the time step, plus the *ground-truth* motion
from k-2 to k-1 and heading at k-1 (teacher forcing, as the paper's input
description implies: at training time the previous state is what was
measured); the target is the ground-truth step from k-1 to k.

The networks have about 2,000 weights, so a CPU trains them on the paper's
160,000 samples in seconds if each step sees a large batch: the cost is
Python and kernel-launch overhead per step, not arithmetic. Training runs on
two threads (``torch.set_num_threads``), with a fixed seed for the weights,
the shuffling and the dropout, inside ``torch.random.fork_rng`` so the
caller's random state is left as it was.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt
import torch

from shared.errors import InputError
from station.learned.data import LearnedError, SessionData, parse_sensors, sensor_inputs
from station.learned.model import (
    LearnedModel,
    OdometryNet,
    Scalers,
    check_variant,
    input_names,
    state_inputs,
    to_target,
)

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


@dataclass(frozen=True)
class TrainConfig:
    """Training settings; saved with the model."""

    epochs: int = 60
    batch_size: int = 1024
    lr: float = 3e-3
    lr_final: float = 1e-4  # cosine decay from lr to this over the run
    seed: int = 0
    threads: int = 2

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.threads < 1:
            raise InputError("epochs, batch size and threads must be at least 1")
        if not (self.lr > 0 and self.lr_final > 0):
            raise InputError("learning rates must be > 0")


@dataclass(frozen=True)
class Samples:
    """Teacher-forced samples of several sessions, and which records each came from."""

    inputs: FloatArray  # N x m, columns of input_names(sensors, variant)
    targets: FloatArray  # N x 3, the variant's outputs
    session: IntArray  # N: index into ``sessions``
    seq: IntArray  # N: record number of the sample's target pose (record k)
    sessions: tuple[SessionData, ...]

    def __len__(self) -> int:
        return len(self.targets)

    def records_used(self, i: int) -> IntArray:
        """Every record number of session ``i`` that went into any sample (k-2, k-1 and k)."""
        k = self.seq[self.session == i]
        return np.unique(np.concatenate([k - 2, k - 1, k]))


def session_samples(
    data: SessionData, sensors: str, variant: str
) -> tuple[FloatArray, FloatArray, IntArray]:
    """Inputs, targets and record numbers of one session's valid samples."""
    check_variant(variant)
    s = sensor_inputs(data, sensors)
    n = len(data)
    if n < 3:
        return (
            np.zeros((0, s.shape[1] + (3 if variant == "paper" else 2))),
            np.zeros((0, 3)),
            np.zeros(0, np.int64),
        )
    g = data.gt
    k = np.arange(2, n)
    ok = (
        np.all(np.isfinite(g[k]), axis=1)
        & np.all(np.isfinite(g[k - 1]), axis=1)
        & np.all(np.isfinite(g[k - 2]), axis=1)
        & np.all(np.isfinite(s[k]), axis=1)
        & (s[k, -1] > 0)
        # consecutive record numbers: a part cut out of a session has no hidden gap
        & (data.seq[k] - data.seq[k - 2] == 2)
    )
    k = k[ok]
    gk, g1, g2 = (torch.from_numpy(g[i]) for i in (k, k - 1, k - 2))
    heading = g1[:, 2]
    state = state_inputs(variant, g1[:, :2] - g2[:, :2], heading)
    delta = gk - g1
    delta[:, 2] = torch.atan2(torch.sin(delta[:, 2]), torch.cos(delta[:, 2]))
    target = to_target(variant, delta, heading)
    inputs = np.hstack([s[k], state.numpy()])
    return inputs, target.numpy(), data.seq[k]


def build_samples(sessions: Sequence[SessionData], sensors: str, variant: str) -> Samples:
    """The teacher-forced samples of all ``sessions`` for one sensor set and variant."""
    parse_sensors(sensors)
    if not sessions:
        raise LearnedError("no sessions to build samples from")
    parts = [session_samples(d, sensors, variant) for d in sessions]
    return Samples(
        inputs=np.vstack([p[0] for p in parts]),
        targets=np.vstack([p[1] for p in parts]),
        session=np.concatenate([np.full(len(p[2]), i, np.int64) for i, p in enumerate(parts)]),
        seq=np.concatenate([p[2] for p in parts]),
        sessions=tuple(sessions),
    )


@contextlib.contextmanager
def _threads(n: int) -> Iterator[None]:
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train(
    sessions: Sequence[SessionData],
    sensors: str,
    variant: str = "paper",
    config: TrainConfig | None = None,
    log: Callable[[str], None] | None = None,
) -> LearnedModel:
    """Train one network on ``sessions`` (their ground truth must be loaded).

    The model's ``config`` records the settings, the torch version, the
    training time, the final training loss and, per session, its key, folder,
    ground-truth source, the first and last record used and the sample count:
    what :func:`station.learned.paths.check_held_out` uses to refuse testing
    on training records.
    """
    cfg = config or TrainConfig()
    check_variant(variant)
    samples = build_samples(sessions, sensors, variant)
    if len(samples) < 10:
        raise LearnedError(
            f"only {len(samples)} training samples for {sensors}: the sessions need ground "
            "truth at three consecutive records and the sensor readings of the set"
        )
    scalers = Scalers.fit(samples.inputs, samples.targets)
    x = (samples.inputs - scalers.input_mean) / scalers.input_std
    y = (samples.targets - scalers.output_mean) / scalers.output_std
    n = len(samples)
    batch = min(cfg.batch_size, n)
    steps_per_epoch = -(-n // batch)
    t0 = time.perf_counter()
    with _threads(cfg.threads), torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        net = OdometryNet(x.shape[1])
        xt = torch.from_numpy(x).float()
        yt = torch.from_numpy(y).float()
        opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            opt, T_max=cfg.epochs * steps_per_epoch, eta_min=cfg.lr_final
        )
        gen = torch.Generator().manual_seed(cfg.seed)
        net.train()
        for epoch in range(cfg.epochs):
            perm = torch.randperm(n, generator=gen)
            total = 0.0
            for i in range(0, n, batch):
                idx = perm[i : i + batch]
                loss = torch.nn.functional.mse_loss(net(xt[idx]), yt[idx])
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                sched.step()
                total += float(loss.detach()) * len(idx)
            if log is not None and (epoch + 1) % max(1, cfg.epochs // 5) == 0:
                log(f"{sensors} ({variant}): epoch {epoch + 1}/{cfg.epochs}, loss {total / n:.4f}")
        net.eval()
        with torch.no_grad():
            final = float(torch.nn.functional.mse_loss(net(xt), yt))
    seconds = time.perf_counter() - t0
    used = []
    for i, d in enumerate(sessions):
        recs = samples.records_used(i)
        used.append(
            {
                "key": d.key,
                "folder": d.name,
                "gt": d.gt_source,
                "records": len(d),
                "samples": int(np.sum(samples.session == i)),
                "first_seq": int(recs[0]) if len(recs) else -1,
                "last_seq": int(recs[-1]) if len(recs) else -1,
            }
        )
    meta = {
        **asdict(cfg),
        "samples": n,
        "steps": cfg.epochs * steps_per_epoch,
        "train_seconds": seconds,
        "final_loss": final,  # MSE of the standardised outputs, dropout off
        "teacher_forcing": True,
        "torch_version": str(torch.__version__),
        "sessions": used,
    }
    return LearnedModel(
        net=net,
        sensors=sensors,
        variant=variant,
        input_names=input_names(sensors, variant),
        scalers=scalers,
        config=meta,
    )
