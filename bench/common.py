"""Timing and reporting helpers shared by the benchmarks.

Machines here are shared and noisy: every figure is the median of several repeats, and
comparisons are ratios measured in the same run.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_info

RESULTS = Path(__file__).parent / "results"


def median_seconds(fn: Callable[[], Any], repeats: int = 7, min_time: float = 0.05) -> float:
    """Median wall time of one call of ``fn``; each repeat loops until ``min_time`` elapsed."""
    fn()  # warm up
    samples = []
    for _ in range(repeats):
        n, start = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_time:
                break
        samples.append(elapsed / n)
    return statistics.median(samples)


def as_served() -> None:
    """Hold the BLAS to the server's threads and warm the pose kernels, as ``reloc serve``.

    The threads are ``Settings.blas_threads``; the warm-up compiles (or loads from numba's
    cache) every pose kernel before anything is timed. Without it, a kernel's first call
    compiles it inside a timed request whenever its cache is stale (the code or the CPU changed):
    the first rich venue session without ``session_up`` of ``make bench-session``, the
    first to pose frames of many detections alone, took 8-13 s instead of ~1.3 s so.
    """
    from service.api.serve import limit_blas_threads  # the server's stack: not for locust's
    from service.api.settings import Settings
    from service.pose.estimate import warm_up

    limit_blas_threads(Settings().blas_threads)
    warm_up()


def blas_threads() -> int:
    """The BLAS threads numpy and scipy use now (the most of any of their BLAS)."""
    return max((int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"),
               default=0)


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    return {"python": platform.python_version(), "numpy": np.__version__,
            "cpus": os.cpu_count(), "machine": platform.machine(),
            "blas_threads": blas_threads()}


def write_results(name: str, command: str, data: dict[str, Any], markdown: str) -> Path:
    """Write ``bench/results/<name>.json`` and ``<name>.md``; returns the markdown path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    payload = {"command": command, "measured": stamp, "machine": machine(), **data}
    (RESULTS / f"{name}.json").write_text(json.dumps(payload, indent=2) + "\n")
    header = (f"<!-- written by `{command}`; do not edit -->\n\n"
              f"Measured {stamp} on {machine()} with `{command}`.\n\n")
    path = RESULTS / f"{name}.md"
    path.write_text(header + markdown)
    return path


#: The multipart boundary of the load generators' frames (bench/locustfile.py, wrk).
BOUNDARY = "relocbenchboundary"


def localize_multipart(request: dict[str, Any], image: bytes) -> bytes:
    """A ``POST /v1/localize`` multipart body: the ``request`` JSON part, then ``image``.

    Built once and sent many times by the load generators (boundary :data:`BOUNDARY`).
    """
    parts = [
        (b'Content-Disposition: form-data; name="request"\r\n'
         b"Content-Type: application/json\r\n\r\n" + json.dumps(request).encode()),
        (b'Content-Disposition: form-data; name="image"; filename="f.jpg"\r\n'
         b"Content-Type: image/jpeg\r\n\r\n" + image),
    ]
    sep = f"--{BOUNDARY}\r\n".encode()
    return b"".join(sep + p + b"\r\n" for p in parts) + f"--{BOUNDARY}--\r\n".encode()
