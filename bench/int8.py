"""INT8 against float models on the demo scene: accuracy by ``reloc eval``, speed beside it.

Run: ``make bench-int8`` (~3 min: renders the demo world again). Writes
``bench/results/int8.{json,md}``.

Steps, each a ``reloc`` command: render the demo scene's world (``reloc synth tabletop
--views 400 --seed 7``, the recipe of ``models/demo/README.md``), annotate it with the
bundled map, quantize both bundled models (``reloc export --int8``, calibrated on 32 training
views; the held-out views are never used), then ``reloc eval`` on the 80 held-out views with
float models, with the INT8 detector (and float predictor), and with both INT8. The speed of
each model alone is in ``make bench-pipeline``'s FLOP table (``--model``).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench.common import write_results

COMMAND = "make bench-int8"
ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "models" / "demo"


def _reloc(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def prepare(work: Path) -> Path:
    """Render, annotate and quantize into ``work``; the annotated dataset (reused if there)."""
    dataset = work / "render" / "dataset.json"
    if not dataset.exists():
        _reloc("synth", "tabletop", "--views", "400", "--seed", "7", "--output",
               str(work / "render"), "--quiet")
    annotated = work / "annotated.json"
    if not annotated.exists():
        _reloc("map", "annotate", "--map", str(ROOT / "scene_maps" / "demo.json"), "--dataset",
               str(dataset), "--output", str(annotated))
    for kind in ("detector", "predictor"):
        if not (work / f"{kind}-int8" / "model.onnx").exists():
            _reloc("export", str(MODELS / kind), "--int8", "--calibration", str(annotated),
                   "--output", str(work / f"{kind}-int8"))
    return annotated


def evaluate(work: Path, annotated: Path, detector: Path, predictor: Path) -> dict[str, Any]:
    """``reloc eval`` on the held-out views; the report without its absolute paths."""
    out = work / "eval.json"
    _reloc("eval", "--map", str(ROOT / "scene_maps" / "demo.json"), "--dataset",
           str(annotated), "--detector", str(detector), "--predictor", str(predictor),
           "--output", str(out))
    report = json.loads(out.read_text())
    for key in ("map", "dataset"):  # absolute paths of this run
        report.pop(key, None)
    return dict(report)


def markdown(reports: dict[str, dict[str, Any]]) -> str:
    lines = ["## The demo scene's held-out views (80), float vs INT8", "",
             "| models | detector recall | precision | ellipse IoU on detector boxes | "
             "median position (predicted, no prior) | p90 | within 10 cm, 5° | "
             "median position (predicted, exact prior) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in reports.items():
        p, q = r["pose"]["predicted"], r["pose"]["predicted_prior"]
        lines.append(f"| {name} | {r['detector']['recall']:.3f} | "
                     f"{r['detector']['precision']:.3f} | "
                     f"{r['ellipses']['detector']['predicted_iou']:.4f} | "
                     f"{p['median_position_cm']:.2f} cm | {p['p90_position_cm']:.2f} cm | "
                     f"{100 * p['within_10cm_5deg']:.0f} % | {q['median_position_cm']:.2f} cm |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--work", type=Path, help="working folder (reused; default: a "
                        "temporary one)")
    args = parser.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="reloc-bench-int8-"))
    annotated = prepare(work)
    fp_det, fp_pred = MODELS / "detector" / "model.onnx", MODELS / "predictor" / "model.onnx"
    q_det = work / "detector-int8" / "model.onnx"
    q_pred = work / "predictor-int8" / "model.onnx"
    reports = {"float": evaluate(work, annotated, fp_det, fp_pred),
               "INT8 detector, float predictor": evaluate(work, annotated, q_det, fp_pred),
               "INT8 both": evaluate(work, annotated, q_det, q_pred)}
    text = markdown(reports)
    path = write_results("int8", COMMAND, {"reports": reports,
                                           "quantization": json.loads(
                                               (q_det.parent / "model.json").read_text()
                                           ).get("quantization")}, text)
    print(text)
    print(f"written to {path}")


if __name__ == "__main__":
    main()
