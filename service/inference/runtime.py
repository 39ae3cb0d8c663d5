"""ONNX Runtime sessions: created once per model file, shared by every request.

A :class:`OnnxModel` owns its ``InferenceSession`` (thread-safe for concurrent ``run`` calls),
its input/output names and its metadata. Metadata come from ``model.json`` beside the
``.onnx`` file when it exists, otherwise from the graph's ``metadata_props`` (values are JSON).

Threads: a fixed count gives one session of that many intra-op threads. The default
(``threads=0``) adapts to the load: a *wide* session on every CPU of the process for a run
that has the machine to itself, and a one-thread session for runs that start while another
is under way — when frames overlap, two frames on one thread each beat two threads per frame
(`docs/benchmarks.md`, "Speed and scale"); alone, two threads are faster. The two sessions
hold the weights twice.
"""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import onnxruntime as ort

T = TypeVar("T")


def default_threads() -> int:
    """The CPUs this process may use (its affinity mask, else the machine's count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


class _Runs:
    """How many ONNX runs of this process are under way (all models together)."""

    lock = threading.Lock()
    count = 0


def _session(path: Path, threads: int) -> ort.InferenceSession:
    """An ``InferenceSession`` of ``threads`` intra-op threads; ``ValueError`` if unloadable."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    # By default idle intra-op threads spin after each run, taking the core from the
    # numpy stages that follow (measured in `make bench-pipeline`: docs/benchmarks.md).
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    try:
        return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise ValueError(f"{path}: not a loadable ONNX model: {exc}") from exc


class OnnxModel:
    """One ONNX graph on the CPU execution provider."""

    def __init__(self, path: Path, threads: int = 0) -> None:
        """Load ``path``; ``threads`` = intra-op threads (0: adaptive, see the module)."""
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no model file at {self.path}")
        wide = threads or default_threads()
        self.session = _session(self.path, wide)
        #: The one-thread session for overlapping runs (None: fixed threads, or one CPU).
        self.narrow = _session(self.path, 1) if threads == 0 and wide > 1 else None
        self.input_names = [i.name for i in self.session.get_inputs()]
        self.output_names = [o.name for o in self.session.get_outputs()]
        self.metadata = self._metadata()

    def _metadata(self) -> dict[str, Any]:
        beside = self.path.with_name("model.json")
        if beside.is_file():
            data = json.loads(beside.read_text())
            if isinstance(data, dict):
                return data
        out: dict[str, Any] = {}
        for key, value in self.session.get_modelmeta().custom_metadata_map.items():
            try:
                out[key] = json.loads(value)
            except json.JSONDecodeError:
                out[key] = value
        return out

    def parse_metadata(self, parse: Callable[[dict[str, Any]], T], what: str) -> T:
        """``parse(metadata)``, its KeyError/ValueError/TypeError turned into one clear error.

        Raises:
            ValueError: naming the file and the kind of model (``what``).
        """
        try:
            return parse(self.metadata)
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"{self.path}: bad {what} metadata: {exc}") from exc

    def run(self, feeds: dict[str, np.ndarray], outputs: tuple[str, ...] | None = None
            ) -> list[np.ndarray]:
        """Run the graph; returns the requested outputs (all by default) in order."""
        names = list(outputs) if outputs is not None else self.output_names
        with self._pick() as session:
            return [np.asarray(v) for v in session.run(names, feeds)]

    @contextmanager
    def _pick(self) -> Iterator[ort.InferenceSession]:
        """The wide session when no other run is under way, else the narrow one."""
        with busy() as alone:
            yield self.session if alone or self.narrow is None else self.narrow


@contextmanager
def busy() -> Iterator[bool]:
    """Count a run as under way while inside; yields whether it had the process to itself.

    Runs that start meanwhile take the narrow sessions.
    """
    with _Runs.lock:
        alone = _Runs.count == 0
        _Runs.count += 1
    try:
        yield alone
    finally:
        with _Runs.lock:
            _Runs.count -= 1
