"""``reloc eval paper --quick``: every implemented experiment runs, resumes, and its files hold
what docs/conventions.md says (names, methods, relative paths only)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.cli import main

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

pytest.importorskip("moderngl")
pytest.importorskip("matplotlib")


def test_quick_paper_run_writes_its_tables_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert main(["eval", "paper", "--output", str(out), "--quick"]) == 0
    doc = json.loads((out / "paper.json").read_text())
    experiments = doc["experiments"]
    assert set(experiments) == {"position_prior_2deg", "full_6dof", "box_noise", "mask_fit",
                                "new_configuration", "ellipsoid_choice", "near_far_easy",
                                "near_far_easy_seeds", "near_far_hard", "near_far_hard_seeds",
                                "near_far_hard_balanced", "near_far_hard_mosaic",
                                "near_far_hard_mosaic75", "ellipsoid_choice_seeds",
                                "demo_seeds"}
    seeds = experiments["near_far_hard_seeds"]["seeds"]
    assert [r["seed"] for r in seeds] == [1, 2]
    easy_seeds = experiments["near_far_easy_seeds"]["seeds"]
    assert [r["seed"] for r in easy_seeds] == [1, 2]
    assert all(set(r["by_capture"]) == {"near", "far"} for r in easy_seeds)
    assert "| 1 | near (" in (out / "paper.md").read_text().split("## near_far_easy_seeds")[1]
    assert all("recall" in r["detector_native"]["detector"] for r in seeds)
    assert all(r["detector_balanced"] is False for r in seeds)  # the trainer's default
    balanced = experiments["near_far_hard_balanced"]["seeds"]
    assert [r["seed"] for r in balanced] == [0, 1, 2]
    assert all(r["detector_balanced"] is True for r in balanced)
    assert "| 0 | balanced |" in (out / "paper.md").read_text()
    mosaic = experiments["near_far_hard_mosaic"]["seeds"]
    assert [r["seed"] for r in mosaic] == [0, 1, 2]
    assert all(r["detector_balanced"] is True and r["detector_mosaic"] == 0.5 for r in mosaic)
    assert all(r["detector_mosaic"] == 0.0 for r in balanced)
    assert "| 0 | balanced + mosaic 0.5 |" in (out / "paper.md").read_text()
    more = experiments["near_far_hard_mosaic75"]["seeds"]
    assert [r["detector_mosaic"] for r in more] == [0.75] * 3
    assert (out / "paper.md").read_text().split("## near_far_hard_mosaic75")[1].count(
        "| 0 | balanced + mosaic") == 2  # beside the half-mosaic run of the same seed
    choice = experiments["ellipsoid_choice_seeds"]["seeds"]
    assert [r["seed"] for r in choice] == [1, 2]
    assert all(set(r["variants"]) == {"reconstructed", "mesh_fit", "stretched_rotated"}
               for r in choice)
    demo_runs = experiments["demo_seeds"]["seeds"]
    assert [r["seed"] for r in demo_runs] == [1, 2]
    assert all(r["full_6dof"]["predicted"]["frames"] ==
               experiments["full_6dof"]["predicted"]["frames"] > 0 and
               "median_position_cm" in r["full_6dof"]["differences"] and
               r["position_prior_2deg"]["tests"] == experiments["position_prior_2deg"][
                   "predicted"]["tests"] for r in demo_runs)
    table = (out / "paper.md").read_text()
    assert "| seed |" in table and "| ellipsoid | seed |" in table
    assert "| 0 | " in table.split("## demo_seeds")[1] and "Over 3 seeds" in table
    assert experiments["position_prior_2deg"]["predicted"]["tests"] > 0
    assert (out / experiments["position_prior_2deg"]["plot"]).exists()
    for name in ("full_6dof", "mask_fit", "new_configuration"):
        for method in ("predicted", "inscribed"):
            assert "median_position_cm" in experiments[name][method], (name, method)
    assert "median_position_cm" in experiments["mask_fit"]["mask_fit"]
    levels = experiments["box_noise"]["levels"]
    assert [lvl["noise_px"] for lvl in levels] == sorted(lvl["noise_px"] for lvl in levels)
    assert all("median_position_cm" in lvl["predicted"] for lvl in levels)
    assert (out / experiments["box_noise"]["plot"]).stat().st_size > 1000
    variants = experiments["ellipsoid_choice"]["variants"]
    assert set(variants) == {"reconstructed", "mesh_fit", "stretched_rotated", "demo_predictor"}
    assert all(v[m]["tests"] == variants["reconstructed"]["predicted"]["tests"] > 0
               for v in variants.values() for m in ("predicted", "inscribed"))
    assert variants["reconstructed"]["mean_volume_ratio"] == 1.0
    assert variants["stretched_rotated"]["mean_volume_ratio"] == pytest.approx(1.3 * 0.75)
    # One epoch on 40 frames detects nothing worth a pose: the quick run checks the plumbing
    # (render, map, annotate, train both models twice, evaluate through the served pipeline).
    easy, hard = experiments["near_far_easy"], experiments["near_far_hard"]
    assert easy["trained_on"] == "near_far.json" and hard["trained_on"] == "near.json"
    assert set(easy["by_capture"]) == {"near", "far"} and set(hard["test_frames"]) == {"far"}
    # Test frames show an object whole; the easy split holds out a fifth of the far ones.
    assert hard["test_frames"]["far"] > 0
    assert hard["test_frames"]["far"] >= easy["test_frames"]["far"]
    assert easy["objects"] >= 2 and "recall" in easy["detector"]
    assert all(0.0 <= hard[f"{m}{k}"]["within_20cm"] <= 1.0
               for m in ("predicted", "inscribed") for k in ("", "_as_served", "_no_prior"))
    # One split per experiment, disjoint by frame; paired differences where methods compare.
    for name, result in experiments.items():
        train, test = set(result["splits"]["train"]), set(result["splits"]["test"])
        assert train and test and not train & test, name
    # The paper's own solver beside the served one; the moved objects found, not named.
    assert "median_position_cm" in experiments["full_6dof"]["p2e"]["predicted"]
    assert "median_position_cm" in experiments["full_6dof"]["p2e"]["differences"]
    moved = experiments["new_configuration"]
    assert set(moved["truly_moved"]) == {0, 4, 7}
    assert {str(k) for k in moved["found_moved"]} <= {"0", "4", "7"}
    assert set(moved["single_object"]) == {"0", "4", "7"}
    assert "inscribed" in moved["box_rebuilt_map"]
    for name in ("full_6dof", "mask_fit", "new_configuration"):
        diff = experiments[name]["differences"]["median_position_cm"]
        assert set(diff) == {"difference", "low", "high"}, name
        frames = experiments[name]["per_frame"]
        assert len(frames["predicted"]) == len(frames["inscribed"]) == len(
            frames["centre_only"]) > 0, name
    assert set(easy["differences"]) >= {"paper_protocol", "as_served", "true_boxes"}
    assert "Infinity" not in (out / "paper.json").read_text()
    assert "NaN" not in (out / "paper.json").read_text()  # JSON without NaN, even when empty
    assert str(tmp_path) not in (out / "paper.json").read_text()  # no machine paths
    text = (out / "paper.md").read_text()
    assert "## full_6dof" in text and "paper/box_noise.png" in text
    assert "## near_far_hard" in text and "| mesh_fit, predicted |" in text
    # On these frames the 3D-aware ellipses must beat the inscribed ones (they do by ~35 %).
    full = experiments["full_6dof"]
    assert full["predicted"]["median_position_cm"] < full["inscribed"]["median_position_cm"]
    before = (out / "experiments" / "full_6dof.json").stat().st_mtime_ns
    assert main(["eval", "paper", "--output", str(out), "--quick"]) == 0  # resumes
    assert (out / "experiments" / "full_6dof.json").stat().st_mtime_ns == before
