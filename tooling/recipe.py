"""The bring-your-own-scene recipe, run from its documentation's own code blocks.

``docs/bring-your-own-scene.md`` holds the recipe as fenced blocks marked ``sh recipe``.
:func:`run_recipe` runs them in order, as written, each in ``bash`` with ``errexit``, the
shell variables the blocks assign carried from one block to the next; the docs and the
commands therefore cannot drift apart. ``tests/test_recipe.py`` runs it with quick training
flags; ``make recipe`` (``bench/recipe.py``) runs it with the defaults and writes its figures
to ``bench/results/recipe.{md,json}``.
"""

from __future__ import annotations

import os
import re
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "bring-your-own-scene.md"
BLOCK = re.compile(r"^```sh recipe\n(.*?)^```", re.MULTILINE | re.DOTALL)
ASSIGNED = re.compile(r"^([A-Z][A-Z0-9_]*)=", re.MULTILINE)


def recipe_blocks(doc: Path = DOC) -> list[str]:
    """The recipe's shell blocks, in document order."""
    return BLOCK.findall(doc.read_text())


@dataclass(frozen=True)
class Step:
    """One block's run: its text, exit status, output and seconds."""

    block: str
    status: int
    output: str
    seconds: float


def run_recipe(work: Path, train_flags: str = "", blocks: list[str] | None = None,
               timeout_s: float = 7200.0) -> list[Step]:
    """Run the blocks as written in ``bash -eo pipefail`` from the checkout's folder.

    Stops at the first block that fails (its step is the last one returned). ``WORK`` and
    ``TRAIN_FLAGS`` are set in the environment; every variable a block assigns is handed
    on to the next block.
    """
    state = work / ".recipe-state.sh"
    work.mkdir(parents=True, exist_ok=True)
    state.write_text("")
    env = {**os.environ, "WORK": str(work), "TRAIN_FLAGS": train_flags}
    steps = []
    for block in blocks if blocks is not None else recipe_blocks():
        names = sorted(set(ASSIGNED.findall(block)))
        keep = "".join(f'declare -p {n} >> "{state}" 2>/dev/null || true\n' for n in names)
        script = f'set -eo pipefail\nsource "{state}"\n{block}\n{keep}'
        start = time.perf_counter()
        done = subprocess.run(["bash", "-c", script], cwd=ROOT, env=env, text=True,
                              capture_output=True, timeout=timeout_s)
        steps.append(Step(block, done.returncode, done.stdout + done.stderr,
                          time.perf_counter() - start))
        if done.returncode != 0:
            break
    return steps
