"""``make recipe``: the bring-your-own-scene recipe, as documented, with the defaults.

Runs the ``sh recipe`` blocks of ``docs/bring-your-own-scene.md`` (:mod:`tooling.recipe`) on
the rendered stand-in photos with the default training settings (~45 min here) and writes
what they give — the capture's check, the held-out evaluation, the time of each step — to
``bench/results/recipe.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from bench.common import write_results
from tooling.recipe import ROOT, run_recipe


def main(argv: list[str] | None = None) -> None:
    """``make recipe``: the recipe with the default settings; its figures as results."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--work", type=Path, default=ROOT / "data" / "recipe",
                        help="working folder (default data/recipe)")
    args = parser.parse_args(argv)
    steps = run_recipe(args.work)
    failed = [s for s in steps if s.status != 0]
    if failed:
        raise SystemExit(f"the recipe failed at:\n{failed[0].block}\n{failed[0].output[-3000:]}")
    report = json.loads((args.work / "eval.json").read_text())
    sfm = json.loads((args.work / "dataset.report.json").read_text())
    localize = steps[-1].output
    doc = {"steps": [{"first_line": s.block.strip().splitlines()[0], "seconds":
                      round(s.seconds, 1)} for s in steps], "eval": report, "sfm": sfm,
           "localize_output": localize[-2000:]}
    pose = report.get("pose", {}).get("predicted", {})
    det = report.get("detector", {})
    lines = ["## The bring-your-own-scene recipe, as documented, with the defaults", "",
             f"SfM: {sfm['registered']} of {sfm['images']} photos registered, verified: "
             f"{sfm['verified']}, scale {sfm['scale']}.", "",
             f"Held-out photos ({report.get('views')}): detector recall "
             f"{det.get('recall', float('nan')):.3f}, precision "
             f"{det.get('precision', float('nan')):.3f}; predicted ellipses, no prior: "
             f"localized {100 * pose.get('localized', 0):.0f} %, median "
             f"{pose.get('median_position_cm', float('nan')):.2f} cm, "
             f"{pose.get('median_orientation_deg', float('nan')):.2f}°.", "",
             "| step | seconds |", "|---|---:|"]
    lines += [f"| `{s['first_line'][:70]}` | {s['seconds']} |" for s in doc["steps"]]
    print(write_results("recipe", "make recipe", doc, "\n".join(lines) + "\n"))


if __name__ == "__main__":
    main()
