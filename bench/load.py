"""Load on a real server with real load generators (locust, wrk): the concurrency sweep.

Run: ``make bench-load`` (``--quick``: fewer points, shorter). Writes
``bench/results/load.{json,md}``.

A ``reloc serve`` process (default settings unless ``--set KEY=VALUE`` overrides them, as
``RELOC_*`` environment variables) serves the bundled scenes on loopback; locust runs in its
own process on the same two cores, at nice 10 (it takes what the server leaves, as clients on
other machines would), with 1–32 closed-loop users: REST multipart frames, unary gRPC frames,
one gRPC stream with one frame in flight and one sending up to 4 frames ahead (what
``stream_depth`` pipelines). Every user sends the bundled sample frame (detector, predictor,
pose). The ``wrk`` points send the same REST frames from wrk, a C load generator
(``apt-get install wrk``; script ``bench/wrk_localize.lua``): its clients cost the shared
cores a few percent where locust's take a quarter, so those points show what the server
itself holds. Per point: frames answered and localized per second, their p50/p99 latency, the
share shed (503 / UNAVAILABLE), and the CPU the server used (its process's user + system time
over the wall time, in cores). The first 2 s of each point are left out (connections opening).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from bench.common import localize_multipart, write_results

COMMAND = "make bench-load"
MAKE_AGAINST = "720bf95"  # the revision `make bench-load` is compared with
MAKE_SCALED = 2  # and the server processes of each tree in its second comparison
ROOT = Path(__file__).resolve().parents[1]
WARM_UP_S = 2.0
#: A point's generator: a locust user class of bench/locustfile.py, or ``wrk`` (REST frames
#: as RestUser's, from :data:`WRK_SCRIPT`).
WRK = "wrk"
WRK_SCRIPT = ROOT / "bench" / "wrk_localize.lua"
SWEEP = [("RestUser", n) for n in (1, 2, 4, 8, 16, 32)] + [(WRK, 1), (WRK, 8)] + [
    ("GrpcUser", 1), ("GrpcUser", 8), ("GrpcStreamUser", 1), ("GrpcStreamAheadUser", 1)]
QUICK = [("RestUser", 1), ("RestUser", 8), (WRK, 8), ("GrpcStreamUser", 1),
         ("GrpcStreamAheadUser", 1)]
STREAMS = [("GrpcStreamUser", 1), ("GrpcStreamAheadUser", 1)]
#: The overload points (:func:`overload`): the load the server holds, then three times its
#: frames (2 slots + 8 queued = 10 held: 96 clients), with and without clients that wait.
OVERLOAD = [("RestUser", 8), ("RestRetryUser", 96), ("RestUser", 96)]
#: The points ``--against`` measures on both servers (REST only: its contract is unchanged).
AGAINST = [("RestUser", 8), ("RestUser", 1), (WRK, 8), (WRK, 1)]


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

    def __init__(self, settings: dict[str, str], root: Path = ROOT) -> None:
        """``root``: the source tree served (its code, models and scene maps)."""
        self.port, self.grpc_port = _free_port(), _free_port()
        env = {**os.environ, **{f"RELOC_{k.upper()}": v for k, v in settings.items()},
               "PYTHONPATH": str(root)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port),
             "--grpc-port", str(self.grpc_port)], cwd=root, env=env,
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.url = f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> Server:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{self.url}/health/ready", timeout=1).status_code == 200:
                    self._warm_up()
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.proc.kill()
        raise RuntimeError("the server did not become ready in 120 s")

    def _warm_up(self) -> None:
        """Send a few sample frames before any point.

        An older tree compiles its pose kernels on its first frame, which can take minutes.
        """
        image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
        request = (ROOT / "examples" / "localize_demo.json").read_text()
        for _ in range(3):
            httpx.post(f"{self.url}/v1/localize", timeout=600,
                       files={"request": (None, request, "application/json"),
                              "image": ("frame.jpg", image, "image/jpeg")})

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=30)


def run_point(server: Server, user: str, users: int, seconds: float) -> dict[str, Any]:
    """One locust run (or :func:`run_wrk`); the figures of the requests after the warm-up."""
    if user == WRK:
        return run_wrk([server], users, seconds)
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


def wrk_summary(url: str, users: int, seconds: float) -> dict[str, Any]:
    """One wrk run of ``users`` connections (one thread, at nice 10) against REST ``url``.

    Sends the bundled sample frame as multipart (RestUser's body). Returns the script's
    summary: ``seconds``, ``requests``, ``localized``, ``shed``, ``other`` (answers neither),
    ``socket_errors``, ``p50_ms``, ``p99_ms`` (over every answer).
    """
    request = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
    image = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
    with tempfile.TemporaryDirectory() as tmp:
        body = Path(tmp) / "body.bin"
        body.write_bytes(localize_multipart(request, image))
        done = subprocess.run(
            ["nice", "-n", "10", "wrk", "-t", "1", "-c", str(users), "-d", f"{seconds:.0f}s",
             "--timeout", "10s", "-s", str(WRK_SCRIPT), f"{url}/v1/localize"],
            env={**os.environ, "RELOC_BENCH_BODY": str(body)}, check=True,
            capture_output=True, text=True, timeout=seconds + 60)
    summary: dict[str, Any] = json.loads(done.stdout.strip().splitlines()[-1])
    return summary


def run_wrk(servers: list[Server], users: int, seconds: float) -> dict[str, Any]:
    """A point's REST frames from wrk (:func:`wrk_summary`) after :data:`WARM_UP_S` of it.

    The figures of :func:`run_point`. With several servers the connections are split
    evenly, at once, as a balancer in front of that many server processes (or pods) would:
    frames/s and server CPU summed over the servers, p50 the median of theirs, p99 the
    largest. A second's pause before each run lets the previous run's last frames, still
    queued, finish first.
    """
    share = users // len(servers)
    time.sleep(1.0)
    for server in servers:
        wrk_summary(server.url, share, WARM_UP_S)
    time.sleep(1.0)
    out: list[dict[str, Any]] = [{} for _ in servers]

    def one(k: int) -> None:
        out[k] = wrk_summary(servers[k].url, share, seconds)

    cpu0, wall0 = [_cpu_seconds(s.proc.pid) for s in servers], time.monotonic()
    threads = [threading.Thread(target=one, args=(k,)) for k in range(len(servers))]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    cpu = sum(_cpu_seconds(s.proc.pid) - c for s, c in zip(servers, cpu0, strict=True)) / (
        time.monotonic() - wall0)
    errors = [f"{w['other']} not localized" for w in out if w["other"]] + [
        f"{w['socket_errors']} socket errors" for w in out if w["socket_errors"]]
    return {"user": WRK, "users": share * len(servers), "processes": len(servers),
            "requests": sum(w["requests"] for w in out),
            "frames_per_s": sum(w["localized"] / w["seconds"] for w in out),
            "p50_ms": float(np.median([w["p50_ms"] for w in out])),
            "p99_ms": max(w["p99_ms"] for w in out),
            "shed_share": sum(w["shed"] for w in out) / max(sum(w["requests"] for w in out), 1),
            "errors": errors, "server_cpu_cores": cpu}


def scaled(rev: str, processes: int, seconds: float, rounds: int = 2) -> dict[str, Any]:
    """:func:`against` with ``processes`` server processes of each tree.

    wrk's 8 connections are split among them (:func:`run_wrk`): one Python process
    holds its GIL and event loop alone, so a server scales out by processes (or pods).
    """
    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        _extract(rev, Path(tmp))
        rounds_out = []
        for _ in range(rounds):
            one_round = {}
            for name, root in (("this", ROOT), (rev, Path(tmp))):
                with contextlib.ExitStack() as stack:
                    servers = [stack.enter_context(Server({}, root)) for _ in range(processes)]
                    one_round[name] = [run_wrk(servers, 8, seconds)]
            rounds_out.append(one_round)
    ratios = {f"wrk x8, {processes} processes": float(np.median([
        r["this"][0]["frames_per_s"] / max(r[rev][0]["frames_per_s"], 1e-9)
        for r in rounds_out]))}
    return {"rev": rev, "processes": processes, "rounds": rounds_out, "ratios": ratios}


def sweep(settings: dict[str, str], points: list[tuple[str, int]], seconds: float,
          root: Path = ROOT) -> list[dict[str, Any]]:
    """Every point against one server started with ``settings`` from the tree ``root``."""
    with Server(settings, root) as server:
        return [run_point(server, user, users, seconds) for user, users in points]


def scrape(url: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
    """Every sample of ``/metrics``: (name, sorted labels) → value."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(f"{url}/metrics", timeout=30).text
    return {(sample.name, tuple(sorted(sample.labels.items()))): sample.value
            for family in text_string_to_metric_families(text) for sample in family.samples}


def histogram_delta(before: dict[Any, float], after: dict[Any, float], name: str,
                    **labels: str) -> list[tuple[float, float]]:
    """A histogram's (upper bound, cumulative count) buckets between two scrapes."""
    out = []
    for (sample, labs), value in after.items():
        d = dict(labs)
        if sample != f"{name}_bucket" or any(d.get(k) != v for k, v in labels.items()):
            continue
        out.append((float(d["le"]), value - before.get((sample, labs), 0.0)))
    return sorted(out)


def quantile(buckets: list[tuple[float, float]], q: float) -> float | None:
    """The ``q`` quantile of cumulative buckets, or None without observations.

    Linear within a bucket, as Prometheus' ``histogram_quantile``.
    """
    total = buckets[-1][1] if buckets else 0.0
    if total <= 0:
        return None
    rank, lower, below = q * total, 0.0, 0.0
    for bound, count in buckets:
        if count >= rank:
            if bound == float("inf"):
                return lower
            return lower + (bound - lower) * (rank - below) / max(count - below, 1e-12)
        lower, below = bound, count
    return lower


def overload(seconds: float = 25.0) -> list[dict[str, Any]]:
    """The issue's overload case beside the load the server holds, on one default server.

    :data:`OVERLOAD` points; per point the client-side figures of :func:`run_point` and, from
    the server's own histograms (``/metrics`` scraped before and after), the answered frames'
    server-side p50/p99 (``reloc_frame_phase_seconds{phase="answered"}``), the mean body,
    queue and compute phases, the event loop's p99 lag and the 503s per second.
    """
    rows = []
    with Server({}) as server:
        for user, users in OVERLOAD:
            before = scrape(server.url)
            row = run_point(server, user, users, seconds)
            after = scrape(server.url)
            answered = histogram_delta(before, after, "reloc_frame_phase_seconds",
                                       phase="answered")
            row["server_p50_ms"] = 1e3 * (quantile(answered, 0.5) or 0.0)
            row["server_p99_ms"] = 1e3 * (quantile(answered, 0.99) or 0.0)
            for phase in ("body", "queue", "compute"):
                key = ("reloc_frame_phase_seconds", (("phase", phase),))
                n = (after.get((f"{key[0]}_count", key[1]), 0.0) -
                     before.get((f"{key[0]}_count", key[1]), 0.0))
                total = (after.get((f"{key[0]}_sum", key[1]), 0.0) -
                         before.get((f"{key[0]}_sum", key[1]), 0.0))
                row[f"{phase}_mean_ms"] = 1e3 * total / n if n else 0.0
            lag = histogram_delta(before, after, "reloc_event_loop_lag_seconds",
                                  transport="rest")
            row["loop_lag_p99_ms"] = 1e3 * (quantile(lag, 0.99) or 0.0)
            shed = ("reloc_frames_shed_total", (("transport", "rest"),))
            row["shed_per_s"] = (after.get(shed, 0.0) - before.get(shed, 0.0)) / seconds
            rows.append(row)
    return rows


def overload_markdown(rows: list[dict[str, Any]], seconds: float) -> str:
    base = rows[0]["frames_per_s"] or 1e-9
    lines = [f"## Overload: the load it holds, then 96 clients (default settings, {seconds:.0f} s "
             "per point, locust at nice 10)", "",
             "RestUser sends its next frame at once after a 503; RestRetryUser waits the "
             "`Retry-After` first. Server-side figures are the server's own histograms "
             "(`/metrics` before and after the point; quantiles interpolated within buckets).",
             "", "| users | kind | localized/s | of 8 clients' | client p99 ms | server p50 ms | "
             "server p99 ms | body / queue / compute mean ms | loop lag p99 ms | 503/s |",
             "|---:|---|---:|---:|---:|---:|---:|---|---:|---:|"]
    for r in rows:
        lines.append(f"| {r['users']} | {r['user']} | {r['frames_per_s']:.1f} | "
                     f"{100 * r['frames_per_s'] / base:.0f} % | {r['p99_ms'] or 0:.0f} | "
                     f"{r['server_p50_ms']:.0f} | {r['server_p99_ms']:.0f} | "
                     f"{r['body_mean_ms']:.1f} / {r['queue_mean_ms']:.0f} / "
                     f"{r['compute_mean_ms']:.0f} | {r['loop_lag_p99_ms']:.1f} | "
                     f"{r['shed_per_s']:.0f} |")
    return "\n".join(lines) + "\n"


def _extract(rev: str, folder: Path) -> None:
    """The tree of git revision ``rev`` written into ``folder``."""
    archive = subprocess.run(["git", "archive", rev], cwd=ROOT, check=True,
                             capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)


def against(rev: str, seconds: float, rounds: int = 2) -> dict[str, Any]:
    """This tree and git revision ``rev`` (its code, models and maps) served in turn.

    ``rounds`` times: a fresh server of this tree, then one of ``rev``'s, each given the
    :data:`AGAINST` points — so a drift of the machine's speed falls on both. Returns the
    points per round and server, and the median ratio of this tree's frames/s to ``rev``'s.
    """
    with tempfile.TemporaryDirectory(prefix="bench-load-") as tmp:
        _extract(rev, Path(tmp))
        rounds_out = []
        for _ in range(rounds):
            rounds_out.append({"this": sweep({}, AGAINST, seconds),
                               rev: sweep({}, AGAINST, seconds, Path(tmp))})
    ratios = {f"{user} x{users}": float(np.median([
        r["this"][i]["frames_per_s"] / max(r[rev][i]["frames_per_s"], 1e-9)
        for r in rounds_out])) for i, (user, users) in enumerate(AGAINST)}
    return {"rev": rev, "rounds": rounds_out, "ratios": ratios}


def against_markdown(result: dict[str, Any], seconds: float) -> str:
    rev = result["rev"]
    processes = result.get("processes", 1)
    each = f", {processes} server processes of each, wrk's connections split" if \
        processes > 1 else ""
    lines = [f"## Side by side with {rev} (its server, models and maps; servers in turn, "
             f"{len(result['rounds'])} rounds, {seconds:.0f} s per point{each})", "",
             "| round | server | users | kind | frames/s | p50 ms | p99 ms | server CPU |",
             "|---:|---|---:|---|---:|---:|---:|---:|"]
    for k, r in enumerate(result["rounds"], 1):
        for name in ("this", rev):
            for p in r[name]:
                lines.append(f"| {k} | {name} | {p['users']} | {p['user']} | "
                             f"{p['frames_per_s']:.1f} | {p['p50_ms'] or 0:.1f} | "
                             f"{p['p99_ms'] or 0:.1f} | {p['server_cpu_cores']:.2f} |")
    lines += ["", "Frames/s of this tree over " + rev + "'s (median over rounds): " + ", ".join(
        f"{k} ×{v:.2f}" for k, v in result["ratios"].items()) + ".", ""]
    return "\n".join(lines)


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
    parser.add_argument("--overload", action="store_true",
                        help="then the overload points (8, then 96 clients, 25 s each)")
    parser.add_argument("--scaled", type=int, default=0, metavar="N",
                        help="with --against: then both trees again as N server processes "
                             "each, wrk's 8 connections split among them")
    parser.add_argument("--against", metavar="REV",
                        help="then serve this tree and git revision REV in turn (8 and 1 "
                             "REST clients, 2 rounds) and report the ratio")
    args = parser.parse_args(argv)
    if shutil.which(WRK) is None:
        parser.error("wrk is not installed (its points need it): apt-get install wrk")
    seconds = args.seconds or (8.0 if args.quick else 15.0)
    points = STREAMS if args.streams else QUICK if args.quick else SWEEP
    configs = [dict(kv.split("=", 1) for kv in args.set)]
    if args.compare:
        configs.append(dict(kv.split("=", 1) for kv in args.compare))
    runs = [{"settings": c, "points": sweep(c, points, seconds)} for c in configs]
    text = markdown(runs, seconds)
    crowd = overload() if args.overload else None
    if crowd:
        text += "\n" + overload_markdown(crowd, 25.0)
    side = against(args.against, seconds) if args.against else None
    if side:
        text += "\n" + against_markdown(side, seconds)
    wide = scaled(args.against, args.scaled, seconds) if args.against and args.scaled > 1 \
        else None
    if wide:
        text += "\n" + against_markdown(wide, seconds)
    extra = bool(args.quick or args.streams or args.set or args.compare or args.seconds
                 or args.name != "load" or args.against != MAKE_AGAINST
                 or not args.overload or args.scaled != MAKE_SCALED)
    command = " ".join([COMMAND if not extra else ".venv/bin/python -m bench.load",
                        *(["--quick"] if args.quick else []),
                        *(["--streams"] if args.streams else []),
                        *(f"--set {kv}" for kv in args.set),
                        *(f"--compare {kv}" for kv in args.compare),
                        *(["--overload"] if extra and args.overload else []),
                        *([f"--against {args.against}"] if extra and args.against else []),
                        *([f"--scaled {args.scaled}"] if extra and args.scaled else [])])
    if args.name != "load":
        command += f" --name {args.name}"
    if args.seconds:
        command += f" --seconds {args.seconds:g}"
    path = write_results(args.name, command, {"seconds_per_point": seconds, "runs": runs,
                                              "overload": crowd, "against": side,
                                              "scaled": wide}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
