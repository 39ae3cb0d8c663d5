"""ONNX Runtime sessions: created once per model file, shared by every request.

A :class:`OnnxModel` owns one ``InferenceSession`` (thread-safe for concurrent ``run`` calls),
its input/output names and its metadata. Metadata come from ``model.json`` beside the
``.onnx`` file when it exists, otherwise from the graph's ``metadata_props`` (values are JSON).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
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


class OnnxModel:
    """One ONNX graph on the CPU execution provider."""

    def __init__(self, path: Path, threads: int = 0) -> None:
        """Load ``path``; ``threads`` = intra-op threads (0: :func:`default_threads`)."""
        self.path = Path(path)
        if not self.path.is_file():
            raise FileNotFoundError(f"no model file at {self.path}")
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or default_threads()
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # By default idle intra-op threads spin after each run, taking the core from the
        # numpy stages that follow: with 2 threads the detector took 31.6 ms and the pose
        # 19.8 ms spinning, 21 ms and 19 ms not (`make bench-pipeline`, same machine).
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = ort.InferenceSession(str(self.path), options,
                                                providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own untyped errors
            raise ValueError(f"{self.path}: not a loadable ONNX model: {exc}") from exc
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
        return [np.asarray(v) for v in self.session.run(names, feeds)]
