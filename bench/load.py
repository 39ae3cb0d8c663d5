"""Load on a real server with a real load generator (locust, headless): the concurrency sweep.

Run: ``make bench-load`` (``--quick``: fewer points, shorter). Writes
``bench/results/load.{json,md}``.

A ``reloc serve`` process (default settings unless ``--set KEY=VALUE`` overrides them, as
``RELOC_*`` environment variables) serves the bundled scenes on loopback; locust runs in its
own process on the same two cores, at nice 10 (it takes what the server leaves, as clients on
other machines would), with 1–32 closed-loop users: REST multipart frames, unary gRPC frames,
one gRPC stream with one frame in flight and one sending up to 4 frames ahead (what
``stream_depth`` pipelines). Every user sends the bundled sample frame (detector, predictor,
pose). Per point: frames answered and localized per second, their p50/p99 latency, the share shed
(503 / UNAVAILABLE), and the CPU the server used (its process's user + system time over the
wall time, in cores). The first 2 s of each point are left out (connections opening).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.common import write_results

COMMAND = "make bench-load"
ROOT = Path(__file__).resolve().parents[1]
WARM_UP_S = 2.0
SWEEP = [("RestUser", n) for n in (1, 2, 4, 8, 16, 32)] + [
    ("GrpcUser", 1), ("GrpcUser", 8), ("GrpcStreamUser", 1), ("GrpcStreamAheadUser", 1)]
QUICK = [("RestUser", 1), ("RestUser", 8), ("GrpcStreamUser", 1), ("GrpcStreamAheadUser", 1)]
STREAMS = [("GrpcStreamUser", 1), ("GrpcStreamAheadUser", 1)]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time (s) of a process so far."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Server:
    """``reloc serve`` in a subprocess with extra ``RELOC_*`` settings; a context manager."""

    def __init__(self, settings: dict[str, str]) -> None:
        self.port, self.grpc_port = _free_port(), _free_port()
        env = {**os.environ, **{f"RELOC_{k.upper()}": v for k, v in settings.items()}}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port),
             "--grpc-port", str(self.grpc_port)], cwd=ROOT, env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> Server:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/health/ready", timeout=1).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError("the server did not become ready in 120 s")

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def run_point(server: Server, user: str, users: int, seconds: float) -> dict[str, Any]:
    """One locust run; the figures of the requests after the warm-up."""
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "record.json"
        env = {**os.environ, "RELOC_BENCH_OUT": str(out),
               "RELOC_BENCH_GRPC": f"127.0.0.1:{server.grpc_port}"}
        cpu0, wall0 = _cpu_seconds(server.proc.pid), time.monotonic()
        subprocess.run(["nice", "-n", "10", sys.executable, "-m", "locust", "-f",
                        str(ROOT / "bench" / "locustfile.py"), "--headless", "-u", str(users),
                        "-r", str(users), "-t", f"{seconds:.0f}s", "--host", server.url,
                        "--only-summary", "--loglevel", "WARNING", user],
                       cwd=ROOT, env=env, check=False, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=seconds + 120)
        cpu = (_cpu_seconds(server.proc.pid) - cpu0) / (time.monotonic() - wall0)
        record = json.loads(out.read_text())
    kept = [r for r in record if r[0] >= WARM_UP_S]
    span = max((r[0] for r in kept), default=WARM_UP_S) - WARM_UP_S
    ok = np.array([r[2] for r in kept if r[3] == "ok"])
    shed = sum(r[3] == "shed" for r in kept)
    errors = sorted({r[3] for r in kept if r[3] not in ("ok", "shed")})
    return {"user": user, "users": users, "requests": len(kept),
            "frames_per_s": len(ok) / span if span > 0 else 0.0,
            "p50_ms": float(np.median(ok) * 1e3) if len(ok) else None,
            "p99_ms": float(np.percentile(ok, 99) * 1e3) if len(ok) else None,
            "shed_share": shed / len(kept) if kept else 0.0, "errors": errors,
            "server_cpu_cores": cpu}


def sweep(settings: dict[str, str], points: list[tuple[str, int]], seconds: float
          ) -> list[dict[str, Any]]:
    """Every point against one server started with ``settings``."""
    with Server(settings) as server:
        return [run_point(server, user, users, seconds) for user, users in points]


def markdown(runs: list[dict[str, Any]], seconds: float) -> str:
    lines = []
    for run in runs:
        label = ", ".join(f"{k}={v}" for k, v in run["settings"].items()) or "defaults"
        lines += [f"## Server settings: {label} ({seconds:.0f} s per point, locust at nice 10)",
                  "", "| users | kind | frames/s | p50 ms | p99 ms | shed % | server CPU "
                  "(cores) | errors |", "|---:|---|---:|---:|---:|---:|---:|---|"]
        for p in run["points"]:
            p50 = "—" if p["p50_ms"] is None else f"{p['p50_ms']:.1f}"
            p99 = "—" if p["p99_ms"] is None else f"{p['p99_ms']:.1f}"
            lines.append(f"| {p['users']} | {p['user']} | {p['frames_per_s']:.1f} | {p50} | "
                         f"{p99} | {100 * p['shed_share']:.0f} | {p['server_cpu_cores']:.2f} | "
                         f"{', '.join(p['errors']) or '—'} |")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="4 points of 8 s")
    parser.add_argument("--streams", action="store_true", help="only the two stream points")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="a server setting (repeatable); a second run with --compare")
    parser.add_argument("--compare", action="append", default=[], metavar="KEY=VALUE",
                        help="settings of a second server swept after the first")
    parser.add_argument("--seconds", type=float, help="seconds per point (default 15)")
    parser.add_argument("--name", default="load", help="results file name (bench/results/)")
    args = parser.parse_args(argv)
    seconds = args.seconds or (8.0 if args.quick else 15.0)
    points = STREAMS if args.streams else QUICK if args.quick else SWEEP
    configs = [dict(kv.split("=", 1) for kv in args.set)]
    if args.compare:
        configs.append(dict(kv.split("=", 1) for kv in args.compare))
    runs = [{"settings": c, "points": sweep(c, points, seconds)} for c in configs]
    text = markdown(runs, seconds)
    extra = bool(args.quick or args.streams or args.set or args.compare or args.seconds
                 or args.name != "load")
    command = " ".join([COMMAND if not extra else ".venv/bin/python -m bench.load",
                        *(["--quick"] if args.quick else []),
                        *(["--streams"] if args.streams else []),
                        *(f"--set {kv}" for kv in args.set),
                        *(f"--compare {kv}" for kv in args.compare)])
    if args.name != "load":
        command += f" --name {args.name}"
    if args.seconds:
        command += f" --seconds {args.seconds:g}"
    path = write_results(args.name, command, {"seconds_per_point": seconds, "runs": runs}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
