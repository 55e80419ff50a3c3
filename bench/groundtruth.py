"""Ground-truth accuracy over random cameras, and throughput (prints figures).

For each of ``--cameras`` scenes drawn from ``--seed`` (robot/devices/sim/random_scene.py:
focal length 1000-1800 px, height 2.0-3.5 m, tilt up to 5 deg about both axes,
yaw, principal point up to 40 px off centre, k1 -0.30..+0.10 with k2 and
tangential terms; floor markers 8-15 cm, robot marker 10-18 cm at 0.10-0.30 m;
surveyed corners off by 0.5 mm, printed sizes by 0.2 %, the measured camera
height by 1 cm), a drive over the arena is rendered to 1080p JPEG files and
measured, against the true pose, by:
- (a) ours with intrinsics from `station calibrate-camera` on ChArUco images of
  that camera;
- (b) ours, camera estimated with nothing else (floor markers + robot marker);
- (c) ours, camera estimated with the measured camera height (+/- 1 cm);
- the paper's method (warp each frame with the TPS, no height correction);
- an oracle: the simulator's true camera (rays to the marker's plane) and the
  same detections.
Throughput: frames per second of the per-frame stage (JPEG decode included) on
1 and 2 processes, beside the paper's method on the same frames.

The sigma factors of station/groundtruth/track.py (XY_MAP, XY_PARALLAX, TH_PX)
are fitted on one seed's cameras and reported on another's (held out):

    python bench/groundtruth.py --seed 7 --dump seed7.npz --ours-only  # cameras to fit on
    python bench/groundtruth.py --seed 3 --dump seed3.npz --ours-only
    python bench/groundtruth.py --fit-sigma seed7.npz seed3.npz  # prints the factors
    python bench/groundtruth.py [--cameras 10] [--frames 200] [--seed 11]  # held out
    python bench/groundtruth.py --coverage seed11.npz  # its 2σ shares, factors as now

Throughput alone (a minute; run it when the machine is quiet), beside JPEG decode
alone in the same run:

    python bench/groundtruth.py --throughput [--frames 400]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import cv2
import numpy as np
from rich.console import Console
from rich.progress import track as progress
from rich.table import Table

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from robot.devices.sim.charuco import write_charuco_images  # noqa: E402
from robot.devices.sim.random_scene import Scene, draw_scene, path, render_folder  # noqa: E402
from shared.groundtruth.calibration import calibrate, observe_floor  # noqa: E402
from shared.groundtruth.mapping import Intrinsics  # noqa: E402
from shared.groundtruth.pose import rigid_fit_2d  # noqa: E402
from station.camera_calibration import calibrate as charuco_calibrate  # noqa: E402
from station.groundtruth.detection import Detection, FrameDetector  # noqa: E402
from station.groundtruth.paper_method import PaperMethod  # noqa: E402
from station.groundtruth.pipeline import (  # noqa: E402
    Options,
    Segment,
    detect_all,
    track_segments,
)
from station.groundtruth.sources import ImageFolderFrames  # noqa: E402
from station.groundtruth.track import (  # noqa: E402
    FIT_SEEDS,
    TH_PX,
    XY_MAP,
    XY_PARALLAX,
    Track,
)

F = np.ndarray


def _errors(x: F, y: F, th: F, poses: F, sxy: F | None = None, sth: F | None = None) -> dict:
    ok = ~np.isnan(x)
    d = np.hypot(x - poses[:, 0], y - poses[:, 1])[ok] * 1e3
    h = np.abs(np.remainder(th - poses[:, 2] + math.pi, 2 * math.pi) - math.pi)[ok]
    out = {
        "med": float(np.median(d)) if len(d) else math.nan,
        "p95": float(np.percentile(d, 95)) if len(d) else math.nan,
        "hp95": float(np.degrees(np.percentile(h, 95))) if len(h) else math.nan,
        "cov": float(ok.mean()),
        "n": int(ok.sum()),
        "sxy": math.nan,
        "sth": math.nan,
    }
    if sxy is not None and sth is not None and len(d):
        out["sxy"] = float(np.mean(d <= 2e3 * sxy[ok]))
        out["sth"] = float(np.mean(h <= 2 * sth[ok]))
    return out


def _ours(
    src: ImageFolderFrames, dets: list[Detection], survey: object, intr: Intrinsics | None
) -> tuple[Track, object]:
    n = len(dets)
    frames = [g for i in range(0, n, max(1, n // 60)) if (g := src.gray(i)) is not None]
    robot = [d.calibration_corners for d in dets if d.calibration_corners is not None]
    cal = calibrate(observe_floor(frames, survey), survey, intr, np.stack(robot))  # type: ignore[arg-type]
    tr = track_segments(src.times_ns, dets, [Segment(0, n, cal)], survey, Options())  # type: ignore[arg-type]
    return tr, cal


def _components(tr: Track, cal: object, survey: object, poses: F) -> dict[str, F]:
    """Per frame, the true errors and the parts sigma_xy and sigma_theta are made of."""
    h = survey.robot_marker.height  # type: ignore[attr-defined]
    m = cal.mapping  # type: ignore[attr-defined]
    off = np.c_[tr.x - m.camera_xy[0], tr.y - m.camera_xy[1]]
    pixel_m = (m.camera_height - h) / float(cal.intrinsics.K[0, 0])  # type: ignore[attr-defined]
    n = len(tr.x)
    return {
        "d": np.hypot(tr.x - poses[:, 0], tr.y - poses[:, 1]),
        "h": np.abs(np.remainder(tr.theta - poses[:, 2] + math.pi, 2 * math.pi) - math.pi),
        "detected": np.array([s == "detected" for s in tr.status]),
        "map": np.full(n, cal.cv.rmse),  # type: ignore[attr-defined]
        "parallax": cal.camera_fit.parallax_sigma(np.nan_to_num(off), h),  # type: ignore[attr-defined]
        "theta": np.full(n, pixel_m / (survey.robot_marker.size / math.sqrt(2))),  # type: ignore[attr-defined]
    }


def _coverage(c: dict[str, F], xy_map: float, xy_par: float, th_px: float) -> tuple[float, float]:
    ok = c["detected"]
    sxy = np.hypot(xy_map * c["map"], xy_par * c["parallax"])[ok]
    return (
        float(np.mean(c["d"][ok] <= 2 * sxy)),
        float(np.mean(c["h"][ok] <= 2 * th_px * c["theta"][ok])),
    )


def _load(dumps: list[Path]) -> tuple[list[int], dict[str, dict[str, F]]]:
    """The seeds and, per mode, each part's per-frame values over all the dumps."""
    seeds, comps = [], {}
    for dump in dumps:
        z = np.load(dump)
        seeds.append(int(z["seed_seed"][0]))
        for m in sorted({k.split("_")[0] for k in z.files} - {"seed"}):
            for k in z.files:
                if k.startswith(m + "_"):
                    part = comps.setdefault(m, {}).setdefault(k.split("_", 1)[1], [])
                    part.append(z[k])
    joined = {m: {k: np.concatenate(v) for k, v in c.items()} for m, c in comps.items()}
    return seeds, joined


def coverage_of(dumps: list[Path], console: Console) -> None:
    """The 2-sigma shares on --dump files with the factors now in track.py."""
    seeds, comps = _load(dumps)
    held = "NOT held out: fitted on" if set(seeds) & set(FIT_SEEDS) else "held out"
    console.print(f"seeds {seeds} ({held}; factors fitted on seeds {FIT_SEEDS}):")
    for m, c in comps.items():
        xy, t = _coverage(c, XY_MAP, XY_PARALLAX, TH_PX)
        console.print(f"  ({m}): 2σ xy {xy:.1%}, 2σ θ {t:.1%} of {int(c['detected'].sum())} frames")


def fit_sigma(dumps: list[Path], console: Console) -> None:
    """The sigma factors that bring every mode's 2-sigma share nearest 95 % on these cameras."""
    seeds, comps = _load(dumps)
    best = (math.inf, 0.0, 0.0)
    as_propagated = (math.inf, 0.0, 1.0)  # the camera fit's covariance taken as it is
    for a in np.arange(0.05, 2.0, 0.025):
        for b in np.arange(0.1, 3.0, 0.05):
            worst = max(abs(_coverage(c, a, b, 1.0)[0] - 0.95) for c in comps.values())
            best = min(best, (worst, float(a), float(b)))
        worst = max(abs(_coverage(c, a, 1.0, 1.0)[0] - 0.95) for c in comps.values())
        as_propagated = min(as_propagated, (worst, float(a), 1.0))
    console.print(
        f"with XY_PARALLAX = 1 (the fit's covariance as propagated): XY_MAP = "
        f"{as_propagated[1]:.3f}, worst mode {as_propagated[0]:.1%} from 95 %; both free: "
        f"{best[0]:.1%}"
    )
    ths = np.arange(0.01, 0.2, 0.0025)
    th = min(
        ths,
        key=lambda t: max(abs(_coverage(c, 1.0, 1.0, float(t))[1] - 0.95) for c in comps.values()),
    )
    console.print(f"fitted on seeds {seeds} ({len(dumps)} dumps):")
    console.print(f"XY_MAP = {best[1]:.3f}\nXY_PARALLAX = {best[2]:.2f}\nTH_PX = {th:.4f}")
    for m, c in comps.items():
        xy, t = _coverage(c, best[1], best[2], float(th))
        console.print(f"  {m}: 2σ xy {xy:.1%}, 2σ θ {t:.1%} on the cameras fitted on")


def _oracle(scene: Scene, dets: list[Detection], poses: F) -> dict:
    rm = scene.stated.robot_marker
    local = rm.corners_in_robot()
    out = np.full((len(dets), 3), np.nan)
    for i, d in enumerate(dets):
        if d.corners is not None:
            xy = scene.camera.floor_from_pixels(d.corners, rm.height)
            x, y, th, _ = rigid_fit_2d(local, xy)
            out[i] = (x, y, th)
    return _errors(out[:, 0], out[:, 1], out[:, 2], poses)


def _paper(src: ImageFolderFrames, scene: Scene, poses: F, step: int) -> tuple[dict, float]:
    n = len(src.times_ns)
    obs = observe_floor(
        (g for i in range(0, n, max(1, n // 60)) if (g := src.gray(i)) is not None), scene.stated
    )
    pm = PaperMethod(obs.median(), scene.stated)
    idx = list(range(0, n, step))
    out = np.full((len(idx), 3), np.nan)
    t0 = time.perf_counter()
    for k, i in enumerate(idx):
        g = src.gray(i)
        e = pm.estimate(g) if g is not None else None
        if e is not None:
            out[k] = e
    fps = len(idx) / (time.perf_counter() - t0)
    return _errors(out[:, 0], out[:, 1], out[:, 2], poses[idx]), fps


_tp: dict[str, object] = {}


def _tp_init(folder: str, survey: object, stride: int) -> None:
    cv2.setNumThreads(1)
    _tp["src"] = ImageFolderFrames(Path(folder), None, 10.0)
    _tp["det"] = FrameDetector(survey, stride)  # type: ignore[arg-type]


def _tp_work(a: int, b: int, decode_only: bool) -> int:
    src: ImageFolderFrames = _tp["src"]  # type: ignore[assignment]
    det: FrameDetector = _tp["det"]  # type: ignore[assignment]
    det.tracker.last = det.tracker.prev = None
    for i in range(a, b):
        g = src.gray(i)
        if not decode_only:
            det.detect(i, g)
    return b - a


def throughput(folder: Path, survey: object, n: int, procs: int, decode_only: bool) -> float:
    """Frames/s of the per-frame stage (workers started and warmed up first).

    At the stride of a session of 3000 frames or more (every 10th frame also
    gives the camera fit its corners); a shorter session refines more frames.
    """
    with ProcessPoolExecutor(
        procs,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_tp_init,
        initargs=(str(folder), survey, 10),
    ) as pool:
        list(pool.map(_tp_work, [0] * procs, [1] * procs, [decode_only] * procs))
        edges = np.linspace(0, n, procs + 1).round().astype(int)
        t0 = time.perf_counter()
        list(pool.map(_tp_work, edges[:-1], edges[1:], [decode_only] * procs))
        return n / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--cameras", type=int, default=10)
    ap.add_argument("--frames", type=int, default=200, help="per camera, at 10 Hz")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--charuco", type=int, default=15, help="ChArUco images per camera")
    ap.add_argument("--dump", type=Path, help="save per-frame errors and sigma parts (.npz)")
    ap.add_argument(
        "--fit-sigma", type=Path, nargs="+", help="fit the sigma factors on --dump files"
    )
    ap.add_argument(
        "--coverage", type=Path, nargs="+", help="2-sigma shares on --dump files, as now"
    )
    ap.add_argument(
        "--throughput",
        action="store_true",
        help="only the throughput beside decode alone, on one camera's frames",
    )
    ap.add_argument(
        "--ours-only",
        action="store_true",
        help="skip the throughput, the paper's method and the oracle (a run to fit on)",
    )
    args = ap.parse_args()
    console = Console(width=170)
    if args.fit_sigma or args.coverage:
        fit_sigma(args.fit_sigma, console) if args.fit_sigma else coverage_of(
            args.coverage, console
        )
        return
    parts: dict[str, list[dict[str, F]]] = {m: [] for m in ("a", "b", "c")}
    work = Path(tempfile.mkdtemp(prefix="bench-gt-"))
    if args.throughput:
        throughput_only(work, args.seed, args.frames, console)
        return
    rng = np.random.default_rng(args.seed)
    modes = ("a", "b", "c", "paper", "oracle")
    results: dict[str, list[dict]] = {m: [] for m in modes}
    cams = []
    fps: dict[str, float] = {}
    for k in progress(range(args.cameras), description="cameras", console=console):
        scene = draw_scene(rng)
        poses = path(args.frames, 10.0, rng)
        folder = work / f"cam{k}"
        render_folder(scene, poses, folder, seed=k)
        src = ImageFolderFrames(folder, None, 10.0)
        dets = detect_all(src, scene.stated, Options(workers=2), None)
        if k == 0 and not args.ours_only:
            fps.update(measure_throughput(folder, scene.stated, len(dets)))
        charuco = write_charuco_images(scene.camera, work / f"charuco{k}", count=args.charuco)
        cc = charuco_calibrate(charuco, tangential=True)
        calibrated = Intrinsics(cc.K, cc.dist, 1920, 1080, "calibrated: ChArUco")
        row = {"cam": k, **scene.description}
        for mode, survey, intr in (
            ("a", scene.stated, calibrated),
            ("b", scene.stated, None),
            ("c", scene.stated_with_height, None),
        ):
            tr, cal = _ours(src, dets, survey, intr)
            e = _errors(tr.x, tr.y, tr.theta, poses, tr.sigma_xy, tr.sigma_theta)
            fit = cal.camera_fit  # type: ignore[attr-defined]
            e["H_err"] = (fit.height - scene.camera.center[2]) * 1e3
            e["H_sig"] = fit.height_sigma * 1e3
            e["possible"] = cal.possible_error_m * 1e3  # type: ignore[attr-defined]
            results[mode].append(e)
            parts[mode].append(_components(tr, cal, survey, poses))
        if args.ours_only:
            results["oracle"].append(_errors(*np.full((3, len(poses)), np.nan), poses))
            results["paper"].append(results["oracle"][-1])
        else:
            results["oracle"].append(_oracle(scene, dets, poses))
            e, f = _paper(src, scene, poses, 4)
            results["paper"].append(e)
            fps.setdefault("paper's method, 1 process", f)
        cams.append(row)

    if args.dump:
        flat = {
            f"{m}_{k}": np.concatenate([c[k] for c in cs]) for m, cs in parts.items() for k in cs[0]
        }
        np.savez(args.dump, seed_seed=np.array([args.seed]), **flat)
    t = Table(title="per camera (position mm, heading deg; sigma coverage = share within 2 sigma)")
    for col in (
        "cam",
        "f px",
        "H m",
        "k1",
        "h m",
        "mode",
        "median",
        "p95",
        "hdg p95",
        "coverage",
        "2σ xy",
        "2σ θ",
        "H err mm",
        "H σ mm",
        "possible mm",
    ):
        t.add_column(col, justify="right")
    for k, row in enumerate(cams):
        for mode in modes:
            e = results[mode][k]
            t.add_row(
                str(k) if mode == "a" else "",
                f"{row['focal_px']:.0f}" if mode == "a" else "",
                f"{row['height_m']:.2f}" if mode == "a" else "",
                f"{row['k1']:+.2f}" if mode == "a" else "",
                f"{row['robot_h_m']:.2f}" if mode == "a" else "",
                mode,
                f"{e['med']:.2f}",
                f"{e['p95']:.2f}",
                f"{e['hp95']:.3f}",
                f"{e['cov']:.1%}",
                f"{e['sxy']:.1%}" if not math.isnan(e["sxy"]) else "",
                f"{e['sth']:.1%}" if not math.isnan(e["sth"]) else "",
                f"{e.get('H_err', math.nan):+.0f}" if "H_err" in e else "",
                f"{e['H_sig']:.0f}" if "H_sig" in e else "",
                f"{e['possible']:.1f}" if "possible" in e else "",
            )
    console.print(t)
    s = Table(
        title=f"over {len(cams)} random cameras: median camera / worst camera; shares: over "
        "all frames (per-camera range)"
    )
    for col in (
        "mode",
        "median mm",
        "p95 mm",
        "heading p95 deg",
        "coverage",
        "2σ xy cover",
        "2σ θ cover",
    ):
        s.add_column(col, justify="right")
    names = {
        "a": "(a) calibrated",
        "b": "(b) estimated, nothing else",
        "c": "(c) estimated + measured height",
        "paper": "paper's method",
        "oracle": "oracle (true camera)",
    }
    for mode in modes:
        r = results[mode]

        def mw(key: str, worst: str, r: list[dict] = r) -> str:
            v = np.array([e[key] for e in r])
            w = v.max() if worst == "max" else v.min()
            return f"{np.median(v):.2f} / {w:.2f}"

        def cw(key: str, r: list[dict] = r) -> str:
            v = np.array([e[key] for e in r])
            if np.isnan(v).all() or not sum(e["n"] for e in r):
                return ""
            pooled = float(np.average(v, weights=[e["n"] for e in r]))
            return f"{pooled:.1%} ({v.min():.1%}..{v.max():.1%})"

        s.add_row(
            names[mode],
            mw("med", "max"),
            mw("p95", "max"),
            mw("hp95", "max"),
            cw("cov"),
            cw("sxy"),
            cw("sth"),
        )
    s.add_row("goal (b), (c) worst", "<= 2", "<= 5", "<= 0.3", ">= 99 %", "90..99 %", "90..99 %")
    s.add_row("goal (a)", "<= 1", "", "", "", "90..99 %", "90..99 %")
    console.print(s)
    console.print(
        f"sigma factors (station/groundtruth/track.py: XY_MAP {XY_MAP}, XY_PARALLAX "
        f"{XY_PARALLAX}, TH_PX {TH_PX}) were fitted on seeds {FIT_SEEDS}' cameras: "
        + (
            f"these (seed {args.seed}) are held out"
            if args.seed not in FIT_SEEDS
            else "THIS IS ONE OF THEM, so the 2σ shares above are not held out"
        )
    )
    print_throughput(fps, console)
    console.print(f"(frames left in {work})")


def measure_throughput(folder: Path, survey: object, n: int) -> dict[str, float]:
    fps: dict[str, float] = {}
    for procs in (1, 2):
        fps[f"JPEG decode alone (baseline), {procs} process(es)"] = throughput(
            folder, survey, n, procs, True
        )
        fps[f"ours (decode + detect), {procs} process(es)"] = throughput(
            folder, survey, n, procs, False
        )
    return fps


def print_throughput(fps: dict[str, float], console: Console) -> None:
    t2 = Table(title="throughput on 1080p JPEG frames (decode included)")
    t2.add_column("method")
    t2.add_column("frames/s", justify="right")
    for name, v in fps.items():
        t2.add_row(name, f"{v:.0f}")
    t2.add_row("goal", ">= 200 (2 processes)")
    console.print(t2)
    for procs in (1, 2):
        ours = fps.get(f"ours (decode + detect), {procs} process(es)")
        alone = fps.get(f"JPEG decode alone (baseline), {procs} process(es)")
        if ours and alone:
            console.print(
                f"{procs} process(es): ours {ours:.0f} fps, decode alone {alone:.0f} fps: "
                f"ratio {ours / alone:.0%}, same run (a loaded machine slows both: compare the "
                "ratio; 200 fps is 83 % of the 240 fps decode this machine does at rest)"
            )


def throughput_only(work: Path, seed: int, frames: int, console: Console) -> None:
    """One random camera's drive, rendered, then only the per-frame stage timed."""
    rng = np.random.default_rng(seed)
    scene = draw_scene(rng)
    folder = work / "cam0"
    with console.status(f"rendering {frames} frames"):
        render_folder(scene, path(frames, 10.0, rng), folder, seed=0)
    with console.status("timing decode alone and decode + detect, 1 and 2 processes"):
        fps = measure_throughput(folder, scene.stated, frames)
    print_throughput(fps, console)
    console.print(f"(frames left in {work})")


if __name__ == "__main__":
    main()
