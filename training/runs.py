"""What every training run shares: the run folder, progress bars, metrics and curves.

A run folder holds ``config.json`` (what defines the run), ``checkpoint.pt`` (a new call with
the same folder resumes from it), ``metrics.jsonl`` (one JSON line per epoch) and
``curves.png`` (every numeric metric against the epoch, redrawn after each epoch).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

T = TypeVar("T")


def progress(items: Iterable[T], total: int, desc: str, enabled: bool = True) -> Iterator[T]:
    """A tqdm bar on stderr over ``items`` (plain iteration when disabled)."""
    if not enabled:
        yield from items
        return
    from tqdm import tqdm

    yield from tqdm(items, total=total, desc=desc, leave=False, dynamic_ncols=True)


def git_commit(folder: Path | None = None) -> str:
    """The commit of the checkout the code runs from ("unknown" outside git)."""
    here = folder or Path(__file__).resolve().parent
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True,
                             text=True, timeout=10, check=True)
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                           capture_output=True, text=True, timeout=10).stdout.strip()
    return out.stdout.strip() + ("-dirty" if dirty else "")


def read_metrics(folder: Path) -> list[dict[str, Any]]:
    """The metrics lines of a run folder (empty when none yet)."""
    path = folder / "metrics.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def append_metrics(folder: Path, line: dict[str, Any]) -> None:
    """Add one epoch's metrics and redraw ``curves.png``."""
    with (folder / "metrics.jsonl").open("a") as f:
        f.write(json.dumps(line) + "\n")
    draw_curves(read_metrics(folder), folder / "curves.png")


def draw_curves(lines: list[dict[str, Any]], path: Path) -> None:
    """One panel per metric family (loss, IoU, rates), epoch on x."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    keys = [k for k in lines[0] if k not in ("epoch", "seconds")
            and all(isinstance(line.get(k), int | float) for line in lines)]
    groups = {"loss": [k for k in keys if "loss" in k],
              "held-out": [k for k in keys if "loss" not in k and not k.endswith("count")]}
    groups = {name: ks for name, ks in groups.items() if ks}
    fig, axes = plt.subplots(1, len(groups), figsize=(5 * len(groups), 3.6), squeeze=False)
    epochs = [line["epoch"] for line in lines]
    for ax, (name, ks) in zip(axes[0], groups.items(), strict=True):
        for k in ks:
            ax.plot(epochs, [line[k] for line in lines], label=k, marker=".")
        ax.set_xlabel("epoch")
        ax.set_title(name)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_config(folder: Path, config: dict[str, Any]) -> None:
    """Write ``config.json``; on resume it must describe the same run (epochs may grow).

    Raises:
        ValueError: the folder holds a run with another configuration.
    """
    path = folder / "config.json"
    if path.exists():
        old = json.loads(path.read_text())
        changed = sorted(k for k in set(old) | set(config)
                         if k != "epochs" and old.get(k) != config.get(k))
        if changed:
            raise ValueError(f"{folder} holds a run with other settings ({', '.join(changed)}): "
                             "use a new output folder")
    path.write_text(json.dumps(config, indent=2) + "\n")


def held_out_split(items: list[T], image_of: Callable[[T], Path], val_every: int
                   ) -> tuple[list[T], list[T]]:
    """Training and held-out items: every ``val_every``-th image (by name) is held out."""
    held = set(sorted({image_of(i) for i in items})[::val_every])
    return ([i for i in items if image_of(i) not in held],
            [i for i in items if image_of(i) in held])


def fit(output: Path, net: Any, optimizer: Any, epochs: int, seed: int, num_items: int,
        batch: int, loss_of: Callable[[np.random.Generator, np.ndarray], Any],
        evaluate: Callable[[], dict[str, float]], describe: Callable[[dict[str, Any]], str],
        show_progress: bool = True) -> dict[str, Any]:
    """The epoch loop both trainers share, resumable from ``output/checkpoint.pt``.

    Each epoch draws a permutation from ``(seed, epoch)``, calls ``loss_of(rng, indices)``
    per batch (a scalar tensor, or None to skip the batch), steps ``optimizer`` with a
    cosine learning-rate schedule over ``epochs``, then logs ``evaluate()`` with the mean
    loss and the epoch time (:func:`append_metrics`) and saves the checkpoint.

    Returns:
        The last metrics line (the last logged one when nothing was left to do).
    """
    import torch

    sched = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, max(1, epochs))
    start = 0
    ckpt = output / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=True)
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        sched.T_max = max(1, epochs)  # the run may have been extended
        start = int(state["epoch"])
    history = read_metrics(output)
    last: dict[str, Any] = history[-1] if history else {}
    for epoch in range(start, epochs):
        rng = np.random.default_rng([seed, epoch])
        order = rng.permutation(num_items)
        net.train()
        losses, t0 = [], time.perf_counter()
        starts = range(0, num_items, batch)
        for i in progress(starts, len(starts), f"epoch {epoch + 1}/{epochs}", show_progress):
            loss = loss_of(rng, order[i : i + batch])
            if loss is None:
                continue
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        sched.step()
        last = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else float("nan"),
                "seconds": round(time.perf_counter() - t0, 2), **evaluate()}
        append_metrics(output, last)
        torch.save({"model": net.state_dict(), "optimizer": optimizer.state_dict(),
                    "scheduler": sched.state_dict(), "epoch": epoch + 1}, ckpt)
        if show_progress:
            sys.stderr.write(f"epoch {epoch + 1}/{epochs}: {describe(last)}\n")
    return last
