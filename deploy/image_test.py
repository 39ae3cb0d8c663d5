"""``make image-test``: run the serving image, post the bundled sample frame, check the answer.

With ``docker`` when an engine answers, else ``buildah`` (``--storage-driver vfs --isolation
chroot``, sharing the host's network). Uses only the standard library, so that it runs with
any ``python3``. Exits 0 when the sample frame localizes within 5 cm of its true camera
centre, as user 10001, and prints the image's size.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMAGE = os.environ.get("IMAGE", "reloc:latest")
BUILDAH = ["buildah", "--storage-driver", "vfs"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_ready(url: str, seconds: float = 180) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health/ready", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            time.sleep(0.5)
    raise SystemExit(f"image-test: {url} did not become ready in {seconds:.0f} s")


def check_sample(url: str) -> dict[str, object]:
    request = json.loads((ROOT / "examples" / "localize_demo.json").read_text())
    request["image"] = base64.b64encode((ROOT / "examples" / "demo_frame.jpg").read_bytes()
                                        ).decode()
    post = urllib.request.Request(f"{url}/v1/localize", data=json.dumps(request).encode(),
                                  headers={"content-type": "application/json"})
    with urllib.request.urlopen(post, timeout=60) as r:
        answer = json.loads(r.read())
    truth = json.loads((ROOT / "examples" / "demo_frame_truth.json").read_text())["position"]
    if answer["status"] != "localized":
        raise SystemExit(f"image-test: the sample did not localize: {answer}")
    error = sum((a - b) ** 2 for a, b in zip(answer["pose"]["position"], truth,
                                                            strict=True)) ** 0.5
    if error > 0.05:
        raise SystemExit(f"image-test: position {answer['pose']['position']} is {error:.3f} m "
                         "from the truth")
    print(f"image-test: localized {answer['pose']['position']} ({100 * error:.2f} cm from the "
          f"truth), timings {answer['timings_ms']}")
    return dict(answer)


def with_docker() -> None:
    port = free_port()
    cid = subprocess.check_output(["docker", "run", "-d", "--rm", "-p", f"{port}:8000",
                                   IMAGE], text=True).strip()
    try:
        start = time.monotonic()
        wait_ready(f"http://127.0.0.1:{port}")
        print(f"image-test: ready in {time.monotonic() - start:.1f} s")
        check_sample(f"http://127.0.0.1:{port}")
        uid = subprocess.check_output(["docker", "exec", cid, "id", "-u"], text=True).strip()
        if uid != "10001":
            raise SystemExit(f"image-test: the server runs as uid {uid}, not 10001")
        size = subprocess.check_output(["docker", "image", "inspect", "-f", "{{.Size}}",
                                        IMAGE], text=True).strip()
        print(f"image-test: {IMAGE} is {int(size) / 1e6:.0f} MB")
    finally:
        subprocess.run(["docker", "stop", cid], check=False, capture_output=True)


def with_buildah() -> None:
    port, grpc_port = free_port(), free_port()
    ctr = subprocess.check_output([*BUILDAH, "from", IMAGE], text=True).strip()
    server = subprocess.Popen([*BUILDAH, "run", "--isolation", "chroot", "--env",
                               f"RELOC_PORT={port}", "--env", f"RELOC_GRPC_PORT={grpc_port}",
                               ctr, "--", "reloc", "serve"])
    try:
        start = time.monotonic()
        wait_ready(f"http://127.0.0.1:{port}")
        print(f"image-test: ready in {time.monotonic() - start:.1f} s")
        check_sample(f"http://127.0.0.1:{port}")
        uid = subprocess.check_output([*BUILDAH, "run", "--isolation", "chroot", ctr, "--",
                                       "python", "-c", "import os; print(os.getuid())"],
                                      text=True).strip()
        if uid != "10001":
            raise SystemExit(f"image-test: the server runs as uid {uid}, not 10001")
        sizes = subprocess.check_output([*BUILDAH, "images", "--format",
                                         "{{.Name}}:{{.Tag}} {{.Size}}"], text=True)
        print("image-test: " + "; ".join(line for line in sizes.splitlines()
                                         if IMAGE.split(":")[0] in line))
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()
        subprocess.run([*BUILDAH, "rm", ctr], check=False, capture_output=True)


def docker_works() -> bool:
    """Whether a Docker engine answers (a docker client alone is not enough)."""
    if not shutil.which("docker"):
        return False
    return subprocess.run(["docker", "info"], capture_output=True).returncode == 0


if __name__ == "__main__":
    if docker_works():
        with_docker()
    elif shutil.which("buildah"):
        with_buildah()
    else:
        sys.exit("image-test: neither docker nor buildah is installed")
