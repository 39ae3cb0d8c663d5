"""Structured logs: one JSON object per line, and one access line per request.

``reloc serve`` formats every record as JSON (``ts``, ``level``, ``logger``, ``message`` and
the record's ``fields``); :func:`access` writes the line of one request or gRPC frame:
transport, method, status, duration, and — when known — the key's name, request id, scene,
outcome, solver, inliers and stage timings. Nothing here ever receives a key, a hash, a body
or a header. Python warnings become records, and what native libraries print on the
process's stderr (libpng's "iCCP: known incorrect sRGB profile", for one, triggered by a
client's PNG) is read back from a pipe and logged as records of ``reloc.native``, so the
stream stays one JSON object per line.
"""

from __future__ import annotations

import json
import logging
import os
import sys
import threading
import time
from typing import Any

ACCESS = logging.getLogger("reloc.access")


class JsonFormatter(logging.Formatter):
    """One JSON object per record (exceptions as a ``traceback`` string field)."""

    def format(self, record: logging.LogRecord) -> str:
        """The record as one line of JSON."""
        doc: dict[str, Any] = {
            "ts": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created))
            + f".{int(record.msecs):03d}Z",
            "level": record.levelname.lower(), "logger": record.name,
            "message": record.getMessage()}
        doc.update(getattr(record, "fields", {}))
        if record.exc_info:
            doc["traceback"] = self.formatException(record.exc_info)
        return json.dumps(doc, default=str)


def configure(fmt: str) -> None:
    """Root logging for ``reloc serve``: ``json`` (one object per line) or ``text``."""
    stream = _native_stderr_to_records() if fmt == "json" else sys.stderr
    handler = logging.StreamHandler(stream)
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: "
                                               "%(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    logging.captureWarnings(True)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True


def _native_stderr_to_records() -> Any:
    """Point file descriptor 2 at a pipe whose lines become log records.

    Returns a stream on the real stderr, for the log handler: what native code prints is then
    a record like any other, not raw text in the JSON stream.
    """
    real = os.fdopen(os.dup(2), "w", buffering=1, encoding="utf-8", errors="replace")
    read_fd, write_fd = os.pipe()
    os.dup2(write_fd, 2)
    os.close(write_fd)
    native = logging.getLogger("reloc.native")

    def pump() -> None:
        with os.fdopen(read_fd, "r", encoding="utf-8", errors="replace") as lines:
            for line in lines:
                if line.strip():
                    native.warning("%s", line.rstrip()[:2000])

    threading.Thread(target=pump, name="native-stderr", daemon=True).start()
    return real


def access(transport: str, method: str, status: str, seconds: float,
           answer: dict[str, Any] | None = None, problem: str | None = None) -> None:
    """Log one request: what it was, how it ended, and its answer's summary if any."""
    fields: dict[str, Any] = {"transport": transport, "method": method, "status": status,
                              "ms": round(1e3 * seconds, 2)}
    if answer is not None:
        fields.update(answer)
    if problem is not None:
        fields["problem"] = problem
    ACCESS.info("%s %s %s", transport, method, status, extra={"fields": fields})


def summary(request_id: str | None, scene: str, status: str, solver: str | None,
            num_inliers: int, timings_ms: dict[str, float]) -> dict[str, Any]:
    """The access-log fields of a localize answer."""
    return {"request_id": request_id, "scene": scene, "outcome": status, "solver": solver,
            "inliers": num_inliers, "timings_ms": timings_ms}
