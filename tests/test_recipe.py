"""The bring-your-own-scene recipe, run from the docs' own code blocks (quick training).

Every ``sh recipe`` block of ``docs/bring-your-own-scene.md`` runs as written, in order, on
rendered stand-in photos; only ``TRAIN_FLAGS`` (which the recipe documents) asks for one short
epoch. ``make recipe`` runs the same blocks with the defaults and records the figures.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tooling.recipe import recipe_blocks, run_recipe

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

pytest.importorskip("pycolmap")
pytest.importorskip("torch")

QUICK = "--epochs 1 --min-epoch-items 16 --batch 8 --allow-unfit --threads 1"


def test_the_recipe_runs_as_documented(tmp_path: Path) -> None:
    blocks = recipe_blocks()
    assert len(blocks) >= 7 and any("capture sfm" in b for b in blocks)
    steps = run_recipe(tmp_path / "myscene", QUICK)
    failed = [s for s in steps if s.status != 0]
    assert not failed, f"{failed[0].block}\n--- output ---\n{failed[0].output[-4000:]}"
    assert len(steps) == len(blocks)
    work = tmp_path / "myscene"
    report = json.loads((work / "dataset.report.json").read_text())
    assert report["verified"] and report["scale"].startswith("object 0")
    scene = json.loads((work / "scenes" / "myscene.json").read_text())
    assert scene["floor"] is not None and set(scene["models"]) == {"detector", "predictor"}
    assert not Path(scene["models"]["detector"]).is_absolute()  # the folder moves as a whole
    evaluation = json.loads((work / "eval.json").read_text())
    assert evaluation["views"] >= 8 and "pose" in evaluation
    printed = steps[-1].output  # the server's JSON log lines are in it too
    answer, _ = json.JSONDecoder().raw_decode(printed[printed.index('{\n  "status"'):])
    assert answer["scene"] == "myscene" and answer["status"] in ("localized", "not_localized")
    # the error against the capture's pose of that photo, printed beside the pose
    assert set(answer["error"]) == {"position_cm", "orientation_deg"}
    assert (answer["error"]["position_cm"] is None) == (answer["status"] != "localized")
