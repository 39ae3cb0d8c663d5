"""ONNX sessions: the adaptive thread choice (a wide session alone, one thread when runs
overlap) gives the same outputs either way."""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import pytest

from service.inference import runtime
from service.inference.runtime import OnnxModel

MODEL = Path(__file__).resolve().parents[2] / "models" / "demo" / "predictor" / "model.onnx"


def _feeds(model: OnnxModel, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Two crops as the bundled predictor takes them (uint8, channels last)."""
    return {model.input_names[0]: rng.integers(0, 256, (2, 128, 128, 3), dtype=np.uint8)}


def test_a_run_alone_is_wide_and_overlapping_runs_get_one_thread(
        rng: np.random.Generator, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(runtime, "default_threads", lambda: 2)
    model = OnnxModel(MODEL)
    assert model.narrow is not None
    with model._pick() as first, model._pick() as second:
        assert first is model.session and second is model.narrow
    with model._pick() as again:  # the others ended: wide again
        assert again is model.session
    feeds = _feeds(model, rng)
    wide = model.run(feeds)
    with runtime.busy() as alone:  # another run under way: this one takes the narrow session
        assert alone
        narrow = model.run(feeds)
    for a, b in zip(wide, narrow, strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_fixed_threads_and_one_cpu_keep_one_session(monkeypatch: pytest.MonkeyPatch) -> None:
    assert OnnxModel(MODEL, threads=2).narrow is None
    monkeypatch.setattr(runtime, "default_threads", lambda: 1)
    assert OnnxModel(MODEL).narrow is None


def test_concurrent_runs_all_answer_and_release_their_slot(rng: np.random.Generator) -> None:
    model = OnnxModel(MODEL)
    feeds = _feeds(model, rng)
    expected = model.run(feeds)
    results: list[list[np.ndarray]] = []

    def work() -> None:
        results.append(model.run(feeds))

    workers = [threading.Thread(target=work) for _ in range(6)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    assert len(results) == 6 and runtime._Runs.count == 0
    for out in results:
        np.testing.assert_allclose(out[0], expected[0], rtol=1e-4, atol=1e-5)
