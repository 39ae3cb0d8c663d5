r"""Locust users for ``make bench-load``: REST frames, gRPC frames and one gRPC stream.

Every user sends the bundled sample frame (``examples/demo_frame.jpg``, image mode: detector,
predictor, pose) in a closed loop, as a phone would send its frames. A 503 ``overloaded`` is
reported as a failure named ``shed`` (the answer came, the frame was refused); a frame that is
answered but not localized is a failure too (the sample frame always localizes).

Run by :mod:`bench.load`; by hand::

    .venv/bin/locust -f bench/locustfile.py --headless -u 8 -r 8 -t 20s \\
        --host http://127.0.0.1:8000 RestUser
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import grpc
import grpc.experimental.gevent as grpc_gevent
from google.protobuf.json_format import ParseDict
from locust import FastHttpUser, User, events, task

from bench.common import BOUNDARY, localize_multipart
from service.api.grpc.proto import pb, pb_grpc

grpc_gevent.init_gevent()  # gRPC's blocking calls must yield to locust's other users

ROOT = Path(__file__).resolve().parents[1]
IMAGE = (ROOT / "examples" / "demo_frame.jpg").read_bytes()
REQUEST = json.loads((ROOT / "examples" / "localize_demo.json").read_text())


#: Every request of the run: (seconds since start, name, latency s, outcome), written as JSON to
#: ``RELOC_BENCH_OUT`` when locust quits (outcomes: ``ok``, ``shed``, or the error).
RECORD: list[tuple[float, str, float, str]] = []
T0 = time.perf_counter()


@events.request.add_listener
def _record(request_type: str, name: str, response_time: float, response_length: int,
            exception: Exception | None = None, **_: Any) -> None:
    outcome = "ok" if exception is None else str(exception)
    if "shed" in outcome:
        outcome = "shed"
    RECORD.append((time.perf_counter() - T0, name, response_time / 1e3, outcome))


@events.quitting.add_listener
def _dump(**_: Any) -> None:
    out = os.environ.get("RELOC_BENCH_OUT")
    if out:
        Path(out).write_text(json.dumps(RECORD))


def _grpc_target() -> str:
    return os.environ.get("RELOC_BENCH_GRPC", "127.0.0.1:50051")


def _message() -> pb.LocalizeRequest:
    msg: pb.LocalizeRequest = ParseDict(REQUEST, pb.LocalizeRequest())
    msg.image = IMAGE
    return msg


def _fire(name: str, start: float, error: Exception | None, length: int = 0) -> None:
    events.request.fire(request_type="grpc", name=name,
                        response_time=(time.perf_counter() - start) * 1e3,
                        response_length=length, exception=error, context={})


_HEADERS = {"content-type": f"multipart/form-data; boundary={BOUNDARY}"}


_BODY = localize_multipart(REQUEST, IMAGE)


def _post_frame(client: Any) -> float:
    """``POST /v1/localize`` once, as multipart; the ``Retry-After`` (s) of a 503, else 0."""
    with client.post("/v1/localize", data=_BODY, headers=_HEADERS, name="rest localize",
                     catch_response=True) as r:
        if r.status_code == 503:
            r.failure("shed")
            return float(r.headers.get("retry-after") or 1)
        if r.status_code != 200 or (r.json() or {}).get("status") != "localized":
            r.failure(f"status {r.status_code}")
        return 0.0


class RestUser(FastHttpUser):
    """``POST /v1/localize`` as multipart; after a refusal, again at once (the worst client)."""

    @task
    def localize(self) -> None:
        """One frame."""
        _post_frame(self.client)


class RestRetryUser(FastHttpUser):
    """The same frames from a well-behaved client: after a 503 it waits its ``Retry-After``."""

    @task
    def localize(self) -> None:
        """One frame; after a refusal, the wait the server asked for."""
        wait = _post_frame(self.client)
        if wait:
            time.sleep(wait)  # gevent-patched by locust: the other users go on


class _GrpcBase(User):
    """A gRPC user: one channel per user, the request message built once."""

    abstract = True

    def on_start(self) -> None:
        """Open the channel."""
        self.channel = grpc.insecure_channel(_grpc_target())
        self.stub = pb_grpc.RelocalizerStub(self.channel)
        self.msg = _message()

    def on_stop(self) -> None:
        """Close the channel."""
        self.channel.close()


class GrpcUser(_GrpcBase):
    """Unary ``Localize`` calls."""

    @task
    def localize(self) -> None:
        """One frame."""
        start = time.perf_counter()
        try:
            reply = self.stub.Localize(self.msg, timeout=30)
        except grpc.RpcError as exc:
            code = exc.code()
            _fire("grpc localize", start, Exception("shed" if code ==
                                                    grpc.StatusCode.UNAVAILABLE else code.name))
            return
        error = None if reply.status == "localized" else Exception(reply.status)
        _fire("grpc localize", start, error, reply.ByteSize())


class GrpcStreamUser(_GrpcBase):
    """One ``LocalizeStream`` per user with at most ``ahead`` frames in flight.

    With 1, the next frame is sent when the previous answer came; the service answers in
    order either way.
    """

    ahead = 1

    @task
    def stream(self) -> None:
        """The stream, for the whole run."""
        sent: list[float] = []
        queue: list[Any] = []

        def frames() -> Iterator[pb.LocalizeRequest]:
            while self.environment.runner is not None and self.environment.runner.state in (
                    "spawning", "running"):
                sent.append(time.perf_counter())
                yield self.msg
                while len(sent) - len(queue) >= self.ahead:  # frames in flight
                    time.sleep(0.0005)

        try:
            for reply in self.stub.LocalizeStream(frames(), timeout=3600):
                start = sent[len(queue)]
                queue.append(reply)
                if reply.HasField("problem"):
                    code = reply.problem.code
                    error: Exception | None = Exception("shed" if code == "overloaded" else code)
                else:
                    status = reply.response.status
                    error = None if status == "localized" else Exception(status)
                _fire("grpc stream frame", start, error, reply.ByteSize())
        except grpc.RpcError as exc:
            if exc.code() != grpc.StatusCode.CANCELLED:
                _fire("grpc stream frame", time.perf_counter(), Exception(exc.code().name))


class GrpcStreamAheadUser(GrpcStreamUser):
    """A stream that sends up to 4 frames ahead of the answers (a camera at its frame rate)."""

    ahead = 4
