"""Structured logs: one JSON object per line, and one access line per request.

``reloc serve`` formats every record as JSON (``ts``, ``level``, ``logger``, ``message`` and
the record's ``fields``); :func:`access` writes the line of one request or gRPC frame:
transport, method, status, duration, and — when known — request id, scene, outcome, solver,
inliers and stage timings. Nothing here ever receives a key, a hash, a body or a header.
"""

from __future__ import annotations

import json
import logging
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
    handler = logging.StreamHandler()
    if fmt == "json":
        handler.setFormatter(JsonFormatter())
    else:
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: "
                                               "%(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.INFO)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        logging.getLogger(name).handlers[:] = []
        logging.getLogger(name).propagate = True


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
