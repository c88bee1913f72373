"""Live map from a cold start (issue 15's targets): the real agent, ``--live-map``
and no map, on one pass of a simulated tank, per seed.

For each seed it writes the pass (640x480, 10 fps), runs ``tagdock agent --live-map``
on it in real time with a recording of every pose, then compares:

- fixes on the frames with a tag, from the first frame that saw two tags (target
  >= 95 %);
- the live map the agent persisted at the end against the truth (target: mean
  <= 5 mm) and against the batch map of the same pass (target: within 2x);
- the fixes after one rigid alignment to the true trajectory (target: RMSE <= 5 mm),
  and how many fall outside three sigmas of their own covariance.

Usage::

    python bench/livemap.py                       # seeds 1-4 of tank_corner
    python bench/livemap.py --seeds 1-8 --scene dock
    python bench/livemap.py --visibility murky
"""

from __future__ import annotations

import argparse
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from tagdock.dataset import open_dataset  # noqa: E402
from tagdock.evaluate import map_error, trajectory_error  # noqa: E402
from tagdock.mapping.batch import build_map  # noqa: E402
from tagdock.mapping.keyframes import dataset_frames  # noqa: E402
from tagdock.messages import PoseMsg  # noqa: E402
from tagdock.sim import write_dataset  # noqa: E402
from tagdock.tagmap import load_map  # noqa: E402


def seeds(text: str) -> list[int]:
    """``1-4`` or ``1,3,7``."""
    out: list[int] = []
    for part in text.split(","):
        low, _, high = part.partition("-")
        out.extend(range(int(low), int(high or low) + 1))
    return out


def run_seed(scene: str, seed: int, frames: int, visibility: str, work: Path) -> dict:
    ds_path = work / f"{scene}-{visibility}-{seed}"
    write_dataset(
        ds_path, scene, frames, seed, width=640, height=480, progress=False, visibility=visibility
    )
    state, record = work / f"state-{visibility}-{seed}", work / f"run-{visibility}-{seed}.mcap"
    cli = "import sys; from tagdock.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", cli, "agent", "--source", str(ds_path), "--realtime"]
    cmd += ["--live-map", "--state-dir", str(state), "--record", str(record)]
    cmd += ["--record-image-rate", "0", "--image-rate", "0", "--listen", "tcp/127.0.0.1:0"]
    started = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=ROOT)
    if done.returncode != 0:
        sys.exit(f"agent on seed {seed} failed:\n{done.stderr}")
    ds = open_dataset(ds_path)
    rec = open_dataset(record)
    poses = sorted((PoseMsg.model_validate(p) for p in rec.extra["poses"]), key=lambda p: p.frame)
    seen = {d["frame"]: len(d["tags"]) for d in rec.detections}
    pair = min(f for f, n in seen.items() if n >= 2)
    with_tags = [p for p in poses if p.frame >= pair and seen.get(p.frame, 0) > 0]
    fixes = [p for p in with_tags if p.status == "fix"]
    live = load_map(state / "live-map-rov.json")
    acc = map_error(live, ds.map_gt)
    batch = map_error(build_map(dataset_frames(ds), ds.camera).tag_map, ds.map_gt)
    estimate = [(p.stamp, p.map_T_camera()) for p in fixes]
    aligned = trajectory_error(estimate, ds.groundtruth)
    sigma = np.array([math.sqrt(np.trace(np.asarray(p.covariance)[3:, 3:])) for p in fixes])
    info = live.extra.get("live_map", {})
    return {
        "seed": seed,
        "fixes": f"{len(fixes)}/{len(with_tags)} = {100 * len(fixes) / len(with_tags):.1f} %",
        "map": f"{1000 * acc.position_mean:.2f} ({1000 * acc.position_max:.2f})",
        "missing": len(acc.missing),
        "batch": f"{1000 * batch.position_mean:.2f}",
        "ratio": f"{acc.position_mean / batch.position_mean:.2f}x",
        "rmse": f"{1000 * aligned.position_rmse:.2f} / {1000 * aligned.position_max:.1f}",
        "beyond": f"{100 * np.mean(aligned.position_errors > 3 * sigma):.1f} %",
        "anchor": info.get("anchor", "-"),
        "keyframes": info.get("keyframes", "-"),
        "wall": f"{time.monotonic() - started:.0f} s",
    }


COLUMNS = [
    ("seed", "seed"),
    ("fixes", "fixes after the first pair"),
    ("map", "live map mean (max) mm"),
    ("missing", "tags missing"),
    ("batch", "batch map mm"),
    ("ratio", "live / batch"),
    ("rmse", "pose RMSE / max mm"),
    ("beyond", "fixes beyond 3 sigma"),
    ("anchor", "anchor"),
    ("keyframes", "keyframes mapped"),
    ("wall", "wall"),
]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="tank_corner", help="simulated scene (default tank_corner)")
    p.add_argument("--seeds", type=seeds, default=seeds("1-4"), help="e.g. 1-8 or 1,3,7")
    p.add_argument("--frames", type=int, default=200, help="frames in the pass (default 200)")
    p.add_argument(
        "--visibility",
        default="clear",
        help="the water: clear, shallow, moderate, murky, very_murky or dim (default clear)",
    )
    args = p.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as work:
        for n, seed in enumerate(args.seeds, 1):
            print(f"[{n}/{len(args.seeds)}] seed {seed} ...", file=sys.stderr, flush=True)
            rows.append(run_seed(args.scene, seed, args.frames, args.visibility, Path(work)))
    print(
        f"\nlive map from a cold start: {args.scene}, {args.visibility} water, "
        f"{args.frames} frames, 640x480, 10 fps\n"
    )
    print("| " + " | ".join(title for _, title in COLUMNS) + " |")
    print("|" + "---|" * len(COLUMNS))
    for row in rows:
        print("| " + " | ".join(str(row[key]) for key, _ in COLUMNS) + " |")
    print(
        "\nTargets: fixes >= 95 % of frames with a tag after the first pair, live map "
        "<= 5 mm mean and within 2x of the batch map, pose RMSE <= 5 mm after alignment."
    )


if __name__ == "__main__":
    main()
