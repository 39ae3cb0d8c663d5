"""``reloc eval paper --quick``: every implemented experiment runs, resumes, and its files hold
what conventions.md says (names, methods, relative paths only)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from service.cli import main

pytest.importorskip("moderngl")
pytest.importorskip("matplotlib")


def test_quick_paper_run_writes_its_tables_and_resumes(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    assert main(["eval", "paper", "--output", str(out), "--quick"]) == 0
    doc = json.loads((out / "paper.json").read_text())
    experiments = doc["experiments"]
    assert {"position_prior_2deg", "full_6dof", "box_noise", "mask_fit",
            "new_configuration"} <= set(experiments)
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
    assert str(tmp_path) not in (out / "paper.json").read_text()  # no machine paths
    text = (out / "paper.md").read_text()
    assert "## full_6dof" in text and "paper/box_noise.png" in text
    # On these frames the 3D-aware ellipses must beat the inscribed ones (they do by ~35 %).
    full = experiments["full_6dof"]
    assert full["predicted"]["median_position_cm"] < full["inscribed"]["median_position_cm"]
    before = (out / "experiments" / "full_6dof.json").stat().st_mtime_ns
    assert main(["eval", "paper", "--output", str(out), "--quick"]) == 0  # resumes
    assert (out / "experiments" / "full_6dof.json").stat().st_mtime_ns == before
