"""Soak: the onboard agent and the topside on the simulator at full rate for a
given time, on one machine, over loopback Zenoh.

Measures, and prints as a table:
- RSS of each process over time, sampled every ``--sample-s``; the slope of a
  least-squares line after the warm-up, in MB/hour (growth beyond noise shows
  as a slope well above the scatter's);
- messages: frames the agent processed (one pose and one detections message
  each) against what the topside and an independent subscriber received;
- latency p50/p99: the agent's capture-to-publish time (``latency_ms`` in its
  status, a 2 s mean per report), the Zenoh delivery time of every pose
  (receive time minus the publisher's HLC timestamp; same clock, same machine)
  and the topside's ``GET /api/status`` response time.

    python bench/soak.py --minutes 30            # the target run
    python bench/soak.py --minutes 3 --json soak.json

Every process is started here and stopped by its pid at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np
import zenoh

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> float | None:
    """Resident set size of one process, from /proc (None once it is gone)."""
    try:
        for line in (Path("/proc") / str(pid) / "status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


@dataclass
class Monitor:
    """An independent Zenoh subscriber of the agent's poses: counts them and
    measures delivery latency from the publisher's timestamps."""

    endpoint: str
    vehicle: str = "rov"
    poses: int = 0
    frames: set[int] = field(default_factory=set)
    delivery_ms: list[float] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def open(self) -> Monitor:
        conf = zenoh.Config()
        conf.insert_json5("mode", '"peer"')
        conf.insert_json5("connect/endpoints", json.dumps([self.endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(conf)
        self.sub = self.session.declare_subscriber(f"tagdock/{self.vehicle}/pose", self._on_pose)
        return self

    def _on_pose(self, sample: zenoh.Sample) -> None:
        now = time.time()
        try:
            frame = int(json.loads(sample.payload.to_bytes())["frame"])
        except (ValueError, KeyError, TypeError):
            frame = -1
        sent = sample.timestamp.get_time().timestamp() if sample.timestamp is not None else None
        with self.lock:
            self.poses += 1
            self.frames.add(frame)
            if sent is not None:
                self.delivery_ms.append(1e3 * (now - sent))

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def start(name: str, cmd: list[str], work: Path) -> subprocess.Popen:
    log = (work / f"{name}.log").open("w")
    return subprocess.Popen(cmd, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def slope_mb_per_hour(samples: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares slope (MB/hour) and the residual scatter (MB, 1 sigma)."""
    if len(samples) < 3:
        return math.nan, math.nan
    t = np.array([s[0] for s in samples]) / 3600.0
    y = np.array([s[1] for s in samples])
    a, b = np.polyfit(t, y, 1)
    return float(a), float(np.std(y - (a * t + b)))


def pct(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def run(args: argparse.Namespace) -> dict:
    from tagdock.sim import get_scene
    from tagdock.tagmap import save_map

    work = Path(args.work or tempfile.mkdtemp(prefix="tagdock-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    map_path = work / "map.json"
    save_map(get_scene(args.scene).tag_map, map_path)
    stamped = work / "timestamped.json5"
    stamped.write_text("{timestamping: {enabled: true}}\n")  # poses carry the send time
    z_topside = f"tcp/127.0.0.1:{free_port()}"
    url = f"http://127.0.0.1:{free_port()}"
    py = [sys.executable, "-m"]
    topside = start(
        "topside",
        [*py, "topside.server", "--port", url.rsplit(":", 1)[1], "--listen", z_topside,
         "--no-viewer", "--data", str(work / "topside-data")],
        work,
    )  # fmt: skip
    agent = None
    monitor = None
    try:
        end = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{url}/api/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if topside.poll() is not None or time.monotonic() > end:
                raise SystemExit(f"soak: the topside did not start; see {work / 'topside.log'}")
            time.sleep(0.2)
        httpx.put(f"{url}/api/map", content=map_path.read_bytes(), timeout=10)
        monitor = Monitor(z_topside).open()
        agent = start(
            "agent",
            [*py, "onboard.agent", "--source", f"sim:{args.scene}", "--no-realtime",
             "--sim-width", str(args.width), "--sim-height", str(args.height),
             "--zenoh-config", str(stamped), "--connect", z_topside, "--map", str(map_path),
             "--state-dir", str(work / "agent-state"), "--status-rate", "1",
             "--image-rate", str(args.image_rate), "--log-level", "warning"],
            work,
        )  # fmt: skip
        rss: dict[str, list[tuple[float, float]]] = {"agent": [], "topside": []}
        agent_latency: list[float] = []
        rest_ms: list[float] = []
        status: dict = {}
        t0 = time.monotonic()
        duration = 60.0 * args.minutes
        next_print = t0
        while time.monotonic() - t0 < duration:
            if agent.poll() is not None or topside.poll() is not None:
                raise SystemExit(f"soak: a process exited early; see the logs in {work}")
            t = time.monotonic() - t0
            for name, proc in (("agent", agent), ("topside", topside)):
                value = rss_mb(proc.pid)
                if value is not None:
                    rss[name].append((t, value))
            q0 = time.perf_counter()
            try:
                status = httpx.get(f"{url}/api/status", timeout=10).json()
                rest_ms.append(1e3 * (time.perf_counter() - q0))
            except httpx.HTTPError:
                pass
            vstatus = (status.get("vehicles", {}).get("rov") or {}).get("status") or {}
            if vstatus.get("latency_ms"):
                agent_latency.append(float(vstatus["latency_ms"]))
            if not args.quiet and time.monotonic() >= next_print:
                frames = vstatus.get("counters", {}).get("frames", 0)
                print(
                    f"soak {t / 60:5.1f} min: frames {frames}, fps {vstatus.get('fps', 0)}, "
                    f"rss agent {rss['agent'][-1][1] if rss['agent'] else 0:.0f} MB, "
                    f"topside {rss['topside'][-1][1] if rss['topside'] else 0:.0f} MB",
                    file=sys.stderr,
                )
                next_print += 60.0
            time.sleep(args.sample_s)
        elapsed = time.monotonic() - t0
        stop(agent)  # the agent publishes a last status on the way out
        time.sleep(2.0)
        status = httpx.get(f"{url}/api/status", timeout=10).json()
    finally:
        if agent is not None:
            stop(agent)
        if monitor is not None:
            monitor.close()
        stop(topside)

    vstatus = (status.get("vehicles", {}).get("rov") or {}).get("status") or {}
    counters = vstatus.get("counters", {})
    received = status.get("link", {}).get("received", {})
    warm = args.warmup_s
    result = {
        "minutes": elapsed / 60,
        "scene": args.scene,
        "size": f"{args.width}x{args.height}",
        "frames_processed": counters.get("frames", 0),
        "fps": counters.get("frames", 0) / elapsed if elapsed else 0.0,
        "fixes": counters.get("fixes", 0),
        "frame_errors": counters.get("frame_errors", 0),
        "topside_received_pose": received.get("pose", 0),
        "topside_received_detections": received.get("detections", 0),
        "topside_garbage": status.get("link", {}).get("garbage", 0),
        "monitor_received_pose": monitor.poses if monitor else 0,
        "rss": {},
        "latency_ms": {
            "agent_pipeline_p50": pct(agent_latency, 50),
            "agent_pipeline_p99": pct(agent_latency, 99),
            "zenoh_delivery_p50": pct(monitor.delivery_ms, 50) if monitor else math.nan,
            "zenoh_delivery_p99": pct(monitor.delivery_ms, 99) if monitor else math.nan,
            "rest_status_p50": pct(rest_ms, 50),
            "rest_status_p99": pct(rest_ms, 99),
            # growth with the stored data shows as a later p50 well above the early one
            "rest_status_first_fifth_p50": pct(rest_ms[: max(1, len(rest_ms) // 5)], 50),
            "rest_status_last_fifth_p50": pct(rest_ms[-max(1, len(rest_ms) // 5) :], 50),
        },
        "load_average_end": os.getloadavg()[0],
        "work": str(work),
    }
    for name, samples in rss.items():
        steady = [s for s in samples if s[0] >= warm] or samples
        slope, scatter = slope_mb_per_hour(steady)
        result["rss"][name] = {
            "start_mb": samples[0][1] if samples else math.nan,
            "after_warmup_mb": steady[0][1] if steady else math.nan,
            "end_mb": samples[-1][1] if samples else math.nan,
            "max_mb": max(s[1] for s in samples) if samples else math.nan,
            "slope_mb_per_hour": slope,
            "scatter_mb": scatter,
            "samples": len(samples),
        }
    return result


def table(r: dict) -> str:
    lat = r["latency_ms"]
    lines = [
        f"soak: {r['minutes']:.1f} min, sim:{r['scene']} {r['size']}, full rate "
        f"({r['fps']:.1f} frames/s)",
        "",
        "| process | RSS start MB | after warm-up MB | end MB | max MB | slope MB/h | scatter MB |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, m in r["rss"].items():
        lines.append(
            f"| {name} | {m['start_mb']:.1f} | {m['after_warmup_mb']:.1f} | {m['end_mb']:.1f} | "
            f"{m['max_mb']:.1f} | {m['slope_mb_per_hour']:+.1f} | {m['scatter_mb']:.2f} |"
        )
    sent = r["frames_processed"]
    lines += [
        "",
        "| messages | count |",
        "| --- | --- |",
        f"| frames processed by the agent (1 pose + 1 detections each) | {sent} |",
        f"| poses received by the topside | {r['topside_received_pose']} |",
        f"| detections received by the topside | {r['topside_received_detections']} |",
        f"| poses received by an independent subscriber | {r['monitor_received_pose']} |",
        f"| fixes / frame errors / garbage at the topside | {r['fixes']} / "
        f"{r['frame_errors']} / {r['topside_garbage']} |",
        "",
        "| latency | p50 ms | p99 ms |",
        "| --- | --- | --- |",
        f"| agent capture → publish (2 s means) | {lat['agent_pipeline_p50']:.1f} | "
        f"{lat['agent_pipeline_p99']:.1f} |",
        f"| Zenoh delivery of a pose | {lat['zenoh_delivery_p50']:.2f} | "
        f"{lat['zenoh_delivery_p99']:.2f} |",
        f"| topside GET /api/status | {lat['rest_status_p50']:.1f} | "
        f"{lat['rest_status_p99']:.1f} |",
        f"| ... first fifth / last fifth of the run (p50) | "
        f"{lat['rest_status_first_fifth_p50']:.1f} / {lat['rest_status_last_fifth_p50']:.1f} | |",
        "",
        f"load average at the end: {r['load_average_end']:.1f} on {os.cpu_count()} cores",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description="Soak the agent and the topside on the simulator at full rate: RSS slope, "
        "messages sent vs received, latency p50/p99."
    )
    p.add_argument("--minutes", type=float, default=5.0, help="how long to run (default 5)")
    p.add_argument("--scene", default="tank_corner", help="sim scene (default tank_corner)")
    p.add_argument("--width", type=int, default=640, help="sim image width (default 640)")
    p.add_argument("--height", type=int, default=480, help="sim image height (default 480)")
    p.add_argument("--image-rate", type=float, default=1.0, help="agent JPEG rate (default 1)")
    p.add_argument("--sample-s", type=float, default=5.0, help="RSS/status period (default 5)")
    p.add_argument(
        "--warmup-s", type=float, default=60.0, help="left out of the RSS slope (default 60)"
    )
    p.add_argument("--work", help="folder for logs and data (default: a new temporary one)")
    p.add_argument("--json", help="also write the figures to this JSON file")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    args = p.parse_args(argv)
    if args.minutes <= 0 or args.sample_s <= 0:
        p.error("--minutes and --sample-s must be positive")
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    result = run(args)
    print(table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
