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
from dataclasses import asdict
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


def write_config(folder: Path, config: Any) -> None:
    """Write a run's dataclass ``config`` as ``config.json``; on resume the same run.

    Epochs may grow. A setting added since the folder's run was written counts as the value
    older runs had (the config class's ``LEGACY``: name -> value).

    Raises:
        ValueError: the folder holds a run with another configuration.
    """
    path = folder / "config.json"
    new = asdict(config)
    if path.exists():
        old = json.loads(path.read_text())
        legacy = getattr(config, "LEGACY", {})
        changed = sorted(k for k in set(old) | set(new)
                         if k != "epochs" and old.get(k, legacy.get(k)) != new.get(k))
        if changed:
            raise ValueError(f"{folder} holds a run with other settings ({', '.join(changed)}): "
                             "use a new output folder")
    path.write_text(json.dumps(new, indent=2) + "\n")


def held_out_images(images: Iterable[Path], val_every: int) -> set[Path]:
    """The held-out images: every ``val_every``-th of a dataset's images, sorted by path.

    The one split of the project: both trainers, ``reloc eval`` and the paper's experiments
    take it from *all* the dataset's images, so that a frame is held out by all or by none
    (counted among the annotated images only, the predictor's stride would drift from the
    others' wherever frames show no object).
    """
    return set(sorted(set(images))[::val_every])


def held_out_split(items: list[T], image_of: Callable[[T], Path], val_every: int,
                   images: Iterable[Path] | None = None) -> tuple[list[T], list[T]]:
    """Training and held-out items, split by :func:`held_out_images` of ``images``.

    ``images`` are all the dataset's images (default: those of ``items``).
    """
    held = held_out_images((image_of(i) for i in items) if images is None else images,
                           val_every)
    return ([i for i in items if image_of(i) not in held],
            [i for i in items if image_of(i) in held])


def epoch_order(rng: np.random.Generator, num_items: int, min_items: int) -> np.ndarray:
    """One epoch's item indices: a permutation, repeated until there are ``min_items``.

    A small training set (a user's 40 photos) thus still gets enough optimizer steps per
    epoch for the default epochs to train a network; a large one is one pass.
    """
    count = max(num_items, min_items)
    reps = -(-count // max(num_items, 1))
    return np.concatenate([rng.permutation(num_items) for _ in range(reps)])[:count]


def learning_rate_factor(step: int, total: int, warmup: int) -> float:
    """Linear warm-up over ``warmup`` steps, then a cosine down to 1 % at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return 0.01 + 0.99 * 0.5 * (1 + float(np.cos(np.pi * progress)))


def fit(output: Path, net: Any, optimizer: Any, epochs: int, seed: int, num_items: int,
        batch: int, loss_of: Callable[[np.random.Generator, np.ndarray], Any],
        evaluate: Callable[[], dict[str, float]], describe: Callable[[dict[str, Any]], str],
        show_progress: bool = True, min_epoch_items: int = 0) -> dict[str, Any]:
    """The epoch loop both trainers share, resumable from ``output/checkpoint.pt``.

    Each epoch draws its items from ``(seed, epoch)`` (:func:`epoch_order`: at least
    ``min_epoch_items``), calls ``loss_of(rng, indices)`` per batch (a scalar tensor, or None
    to skip the batch) and steps ``optimizer`` at a learning rate warmed up over the first
    5 % of all steps (at most 200) then cosine-annealed (:func:`learning_rate_factor`), then
    logs ``evaluate()`` with the mean loss and the epoch time (:func:`append_metrics`) and
    saves the checkpoint.

    Returns:
        The last metrics line (the last logged one when nothing was left to do).
    """
    import torch

    steps_per_epoch = -(-max(num_items, min_epoch_items) // batch)
    total = max(1, epochs * steps_per_epoch)
    warmup = max(1, min(200, total // 20))
    for group in optimizer.param_groups:
        group.setdefault("initial_lr", group["lr"])
    start = 0
    ckpt = output / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, weights_only=True)
        net.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        start = int(state["epoch"])
    history = read_metrics(output)
    last: dict[str, Any] = history[-1] if history else {}
    for epoch in range(start, epochs):
        rng = np.random.default_rng([seed, epoch])
        order = epoch_order(rng, num_items, min_epoch_items)
        net.train()
        losses, t0 = [], time.perf_counter()
        starts = range(0, len(order), batch)
        for k, i in enumerate(progress(starts, len(starts), f"epoch {epoch + 1}/{epochs}",
                                       show_progress)):
            factor = learning_rate_factor(epoch * steps_per_epoch + k, total, warmup)
            for group in optimizer.param_groups:
                group["lr"] = group["initial_lr"] * factor
            loss = loss_of(rng, order[i : i + batch])
            if loss is None:
                continue
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        last = {"epoch": epoch + 1, "loss": float(np.mean(losses)) if losses else float("nan"),
                "seconds": round(time.perf_counter() - t0, 2), **evaluate()}
        append_metrics(output, last)
        torch.save({"model": net.state_dict(), "optimizer": optimizer.state_dict(),
                    "epoch": epoch + 1}, ckpt)
        if show_progress:
            sys.stderr.write(f"epoch {epoch + 1}/{epochs}: {describe(last)}\n")
    return last


def quality_warnings(metrics: dict[str, Any]) -> list[str]:
    """What makes a trained model not worth serving, from its last held-out metrics.

    A detector that finds fewer than half the held-out boxes (or whose detections are
    mostly wrong), a predictor whose ellipses are no better than the boxes' inscribed ones,
    or a run with nothing held out: each gives one sentence saying what to change.
    """
    out = []
    count = float(metrics.get("val_count", 0.0) or 0.0)
    if "val_recall" in metrics or "val_iou" in metrics or "val_count" in metrics:
        if count == 0:
            out.append("nothing was held out (val_count 0): the model's quality is unknown; "
                       "annotate more images or lower --val-every")
    if count and "val_recall" in metrics:
        recall, precision = float(metrics["val_recall"]), float(metrics["val_precision"])
        if recall < 0.5:
            out.append(f"held-out recall {recall:.2f}: the detector misses most objects; train "
                       "longer (--epochs), check the boxes (reloc map show), or add photos")
        elif precision < 0.5:
            out.append(f"held-out precision {precision:.2f}: most detections are wrong; "
                       "train longer (--epochs) or add photos")
    if count and "val_iou" in metrics:
        iou, base = float(metrics["val_iou"]), float(metrics.get("val_inscribed_iou", 0.0))
        if iou < 0.5:
            out.append(f"held-out ellipse IoU {iou:.2f}: the predictor has not learnt the "
                       "ellipses; train longer (--epochs) or check the map (reloc map show)")
        elif iou < base - 0.01:
            out.append(f"held-out ellipse IoU {iou:.3f} is below the inscribed ellipses' "
                       f"{base:.3f}: serve the boxes' inscribed ellipses instead, or train "
                       "longer")
    return out


def announce(warnings: list[str], what: str) -> None:
    """Write the warnings of a model as a banner on stderr (nothing when there are none)."""
    if not warnings:
        return
    bar = "!" * 78
    lines = [bar, f"WARNING: {what} is not fit to serve:", *(f"  - {w}" for w in warnings), bar]
    sys.stderr.write("\n".join(lines) + "\n")
