"""Detector benchmark on simulated frames: speed, recall and corner accuracy.

For each resolution, renders frames of a simulator scene (exact ground truth:
the scene's tag map, the true camera pose, the camera model), then runs, on
one thread:

- ``tagdock edge``: our detector with its default full-resolution edge fit;
- ``tagdock subpix``: the same pipeline with ``cv2.cornerSubPix`` instead;
- ``aruco default``: ``cv2.aruco.ArucoDetector`` with default parameters;
- ``aruco subpix``: the same with ``CORNER_REFINE_SUBPIX``;
- ``apriltag3 d2`` / ``apriltag3 d1``: pupil-apriltags (the AprilTag 3 C
  library) with ``quad_decimate`` 2 and 1, ``refine_edges`` on.

Corner orders and conventions are converted to CONTRACT.md's: cv2.aruco's
APRILTAG corner 0 is the reference bottom-right (roll by 2); AprilTag 3
reports p0..p3 = bottom-left, bottom-right, top-right, top-left, with the
centre of the top-left pixel at (0.5, 0.5) (so reverse, and subtract 0.5).

Recall: visible tags (all four corners inside the image, side >= 10 px)
reported with the right id and every corner within 3 px of the truth.
Corner error: distances to the projected true corners over those tags.
Times: wall clock per frame (best of ``--repeat`` runs of the frame), median
and 90th percentile over frames, and the median CPU time of this process
(``time.process_time``). The machine may be shared: the load average is
printed; CPU time and the ratios between detectors are steadier than wall ms.

    python bench/detect.py                       # tank_corner, 3 resolutions
    python bench/detect.py --frames 40 --scene dock --sizes 1280x720
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np

from tagdock.detect import Detector, DetectorConfig
from tagdock.errors import TagdockError

Detect = Callable[[np.ndarray], dict[int, np.ndarray]]
MATCH_PX = 3.0


@dataclass
class Frame:
    grey: np.ndarray
    truth: dict[int, np.ndarray]  # id -> (4, 2) true corners, CONTRACT order


def render_frames(scene_name: str, frames: int, seed: int, width: int, height: int):
    """The scene, its camera at ``width`` x ``height`` and ``frames`` rendered frames."""
    from tagdock.sim import frame_rng, get_scene, project_tag_corners, render, visible_tags

    scene = get_scene(scene_name)
    camera = scene.camera_for(width, height)
    out = []
    for i, (_, map_T_camera) in enumerate(scene.trajectory(frames, seed)):
        image = render(scene, camera, map_T_camera, frame_rng(seed, i))
        grey = np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))
        ids = visible_tags(scene, camera, map_T_camera, min_side_px=10.0)
        truth = {t: project_tag_corners(scene.tag_map[t], camera, map_T_camera) for t in ids}
        out.append(Frame(grey, truth))
    return scene, camera, out


def ours(scene, camera, refine: str) -> Detect:
    detector = Detector(camera, scene.spec, DetectorConfig(refine=refine))

    def detect(grey: np.ndarray) -> dict[int, np.ndarray]:
        return {d.id: d.corners for d in detector.detect(grey).tags}

    return detect


def aruco(subpix: bool) -> Detect:
    params = cv2.aruco.DetectorParameters()
    if subpix:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    detector = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(grey: np.ndarray) -> dict[int, np.ndarray]:
        corners, ids, _ = detector.detectMarkers(grey)
        if ids is None:
            return {}
        return {
            int(i): np.roll(c.reshape(4, 2).astype(float), -2, axis=0)
            for c, i in zip(corners, ids.reshape(-1), strict=True)
        }

    return detect


def apriltag3(decimate: float) -> Detect | None:
    try:
        import pupil_apriltags
    except ImportError:
        return None
    detector = pupil_apriltags.Detector(
        families="tag36h11", nthreads=1, quad_decimate=decimate, refine_edges=1
    )

    def detect(grey: np.ndarray) -> dict[int, np.ndarray]:
        return {d.tag_id: d.corners[::-1].astype(float) - 0.5 for d in detector.detect(grey)}

    return detect


def evaluate(detect: Detect, frames: list[Frame], repeat: int) -> dict[str, float]:
    times, errors = [], []
    seen = found = false_positives = 0
    detect(frames[0].grey)  # warm-up (lazy tables, caches)
    cpu_times = []
    for frame in frames:
        best = best_cpu = float("inf")
        result: dict[int, np.ndarray] = {}
        for _ in range(repeat):
            start, start_cpu = time.perf_counter(), time.process_time()
            result = detect(frame.grey)
            best = min(best, time.perf_counter() - start)
            best_cpu = min(best_cpu, time.process_time() - start_cpu)
        times.append(best)
        cpu_times.append(best_cpu)
        seen += len(frame.truth)
        for tag_id, corners in result.items():
            truth = frame.truth.get(tag_id)
            if truth is None:
                continue  # partly outside the image: neither a hit nor a miss
            err = np.linalg.norm(corners - truth, axis=1)
            if err.max() <= MATCH_PX:
                found += 1
                errors.append(err)
            else:
                false_positives += 1
    err = np.concatenate(errors) if errors else np.array([np.nan])
    return {
        "median_ms": 1e3 * float(np.median(times)),
        "p90_ms": 1e3 * float(np.percentile(times, 90)),
        "cpu_ms": 1e3 * float(np.median(cpu_times)),
        "recall": found / max(seen, 1),
        "corner_median": float(np.median(err)),
        "corner_p90": float(np.percentile(err, 90)),
        "wrong": false_positives,
        "tags": seen / len(frames),
    }


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must look like 1280x720, got {text!r}") from None
    if w < 16 or h < 16:
        raise argparse.ArgumentTypeError(f"size too small: {text!r}")
    return w, h


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description="Benchmark tag detectors on simulated frames (one thread): time, "
        "recall and corner error against the simulator's ground truth.",
    )
    parser.add_argument(
        "--scene", default="tank_corner", help="simulator scene (default tank_corner)"
    )
    parser.add_argument("--frames", type=int, default=12, help="frames per resolution (default 12)")
    parser.add_argument("--seed", type=int, default=0, help="trajectory and noise seed (default 0)")
    parser.add_argument(
        "--sizes",
        type=parse_size,
        nargs="+",
        default=[(640, 480), (1280, 720), (1920, 1080)],
        help="resolutions WxH (default 640x480 1280x720 1920x1080)",
    )
    parser.add_argument(
        "--repeat", type=int, default=3, help="runs per frame, the best one counts (default 3)"
    )
    parser.add_argument(
        "--only",
        nargs="+",
        metavar="NAME",
        help="run only detectors whose name contains one of these words (e.g. tagdock aruco)",
    )
    args = parser.parse_args(argv)
    if args.frames < 1 or args.repeat < 1:
        parser.error("--frames and --repeat must be at least 1")
    cv2.setNumThreads(1)
    # pupil-apriltags frees a Detector's parts in the wrong order and corrupts
    # the heap when a second one is deleted (pupil-labs/apriltags PR #65, open):
    # make each once, and leave through os._exit so that none is ever deleted
    peers = {"apriltag3 d2": apriltag3(2.0), "apriltag3 d1": apriltag3(1.0)}
    print(
        f"scene {args.scene}, {args.frames} frames, seed {args.seed}, one thread; "
        f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} cpus"
    )
    header = (
        f"{'size':>9}  {'detector':<16} {'median ms':>9} {'p90 ms':>7} {'cpu ms':>6} {'recall':>6} "
        f"{'corner med px':>13} {'p90 px':>6} {'wrong':>5} {'tags/frame':>10}"
    )
    print(header)
    print("-" * len(header))
    for width, height in args.sizes:
        try:
            scene, camera, frames = render_frames(args.scene, args.frames, args.seed, width, height)
        except TagdockError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
        detectors: dict[str, Detect | None] = {
            "tagdock edge": ours(scene, camera, "edge"),
            "tagdock subpix": ours(scene, camera, "subpix"),
            "aruco default": aruco(False),
            "aruco subpix": aruco(True),
            **peers,
        }
        for name, detect in detectors.items():
            if args.only and not any(word in name for word in args.only):
                continue
            if detect is None:
                print(f"{width}x{height:<4}  {name:<16} (pupil-apriltags not installed)")
                continue
            r = evaluate(detect, frames, args.repeat)
            print(
                f"{width:>4}x{height:<4}  {name:<16} {r['median_ms']:9.1f} {r['p90_ms']:7.1f} "
                f"{r['cpu_ms']:6.1f} "
                f"{r['recall']:6.3f} {r['corner_median']:13.3f} {r['corner_p90']:6.3f} "
                f"{r['wrong']:5d} {r['tags']:10.1f}",
                flush=True,
            )
    return 0


if __name__ == "__main__":
    code = main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
