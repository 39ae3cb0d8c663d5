"""``paper.md`` and the plots: every experiment's tables, the paper's rows beside ours.

Rates are in %, medians in cm (or degrees); every table's rows are on the same frames. The
paper's own figures are rows of the same tables, named by the paper's table and figure
numbers; the paired differences (predicted minus inscribed, bootstrap 95 % intervals) follow
each table. Explanations are the ``why_different`` texts, which hold no measured numbers.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from training.paper.room import RoomPlan


def _cell(m: dict[str, Any]) -> str:
    pos, rot = m.get("median_position_cm"), m.get("median_orientation_deg")
    return (f"{pos:.2f} cm / {rot:.2f}° ({100 * m['within_10cm_5deg']:.0f} %)"
            if pos is not None and np.isfinite(pos) else "—")


def _fmt(key: str, v: float | None) -> str:
    """A cell: medians and spreads as numbers (cm or degrees), rates as %."""
    if v is None:
        return "—"
    if key.startswith(("median", "std")):
        return f"{v:.2f}"
    return f"{100 * v:.1f} %"


def _rate_table(rows: dict[str, dict[str, Any]], keys: list[str],
                paper: dict[str, Any] | None = None) -> list[str]:
    """Rows of figures, each followed by the paper's row of the same name where it has one."""
    lines = ["| row | " + " | ".join(keys) + " |", "|---|" + "---:|" * len(keys)]
    for row, m in rows.items():
        lines.append(f"| {row} | " + " | ".join(_fmt(k, m.get(k)) for k in keys) + " |")
        if paper and isinstance(paper.get(row), dict):
            lines.append(f"| {row}, the paper | " + " | ".join(_fmt(k, paper[row].get(k))
                                                               for k in keys) + " |")
    return lines


def _differences(diffs: dict[str, Any], title: str) -> list[str]:
    """The paired differences (bootstrap 95 % intervals) of one comparison, as one table."""
    rows = {k: v for k, v in diffs.items() if isinstance(v, dict) and "difference" in v}
    if not rows:
        return []

    def cell(name: str, d: dict[str, Any]) -> str:
        if d.get("difference") is None:
            return "—"
        scale, unit = (1.0, "") if name.startswith("median") else (100.0, " pts")
        return (f"{scale * d['difference']:+.2f}{unit} [{scale * d['low']:+.2f}, "
                f"{scale * d['high']:+.2f}]")

    return ["", f"{title} (paired, same frames; 95 % bootstrap interval over frames):", "",
            "| difference | value [95 % interval] |", "|---|---|",
            *(f"| {name.replace('_', ' ')} | {cell(name, d)} |" for name, d in rows.items())]


LINEMOD_KEYS = ["median_position_cm", "position_within_5cm", "reprojection_within_5px",
                "reprojection_within_10px", "reprojection_within_15px", "add_within_10pct",
                "add_within_15pct", "add_within_25pct", "answered_as_served"]
NEAR_FAR_KEYS = ["localized", "median_position_cm", "within_5cm", "within_10cm",
                 "within_15cm", "within_20cm", "within_10cm_5deg"]
POSE_KEYS = ["localized", "median_position_cm", "std_position_cm", "median_orientation_deg",
             "std_orientation_deg", "within_5cm", "within_10cm", "within_10cm_5deg"]
PREDICTED_MINUS_INSCRIBED = "Predicted minus inscribed"


def _near_far(r: dict[str, Any]) -> list[str]:
    rows = {k.replace("_", " ", 1).replace("_", " "): v for k, v in r.items()
            if k.startswith(("predicted", "inscribed")) and isinstance(v, dict)}
    for capture, part in r.get("by_capture", {}).items():
        rows.update({f"{m.replace('_', ' ')}, {capture} frames": part[m] for m in part
                     if "_" not in m})
    lines = _rate_table(rows, NEAR_FAR_KEYS, r["paper"])
    det, ell = r.get("detector") or {}, r["ellipses"]["detector"]
    lines += ["", f"Test frames {r['test_frames']}, trained on `{r['trained_on']}` "
              f"({len(r.get('splits', {}).get('train', []))} frames); {r['objects']} objects, "
              f"{r['labels']} labels. Detector recall {det.get('recall', 0):.3f}, precision "
              f"{det.get('precision', 0):.3f}; ellipse IoU on its boxes: predicted "
              f"{ell.get('predicted_iou') or 0:.3f}, inscribed "
              f"{ell.get('inscribed_iou') or 0:.3f}. The main rows are the paper's protocol "
              "(orientation known, no significance test); `as served` has the test on. "
              + _sampling(r)]
    if det.get("by_size_px"):
        lines += ["", "Detector recall by box size (geometric-mean side, frame px): " + ", ".join(
            f"{band} {found}/{total}" for band, (found, total) in det["by_size_px"].items())
            + "; by label: " + ", ".join(f"{label} {found}/{total}" for label, (found, total)
                                         in det["by_label"].items()) + "."]
    native = r.get("detector_native") or {}
    if native.get("detector"):
        nd, ne = native["detector"], native["ellipses"]
        size = "x".join(map(str, native["input_size"]))
        lines += ["", f"The same detector exported for {size} (the frames' own resolution, "
                  f"4 times the FLOPs): recall {nd['recall']:.3f}, precision {nd['precision']:.3f}"
                  f"; ellipse IoU on its boxes: predicted {ne.get('predicted_iou') or 0:.3f}, "
                  f"inscribed {ne.get('inscribed_iou') or 0:.3f}; by box size: " + ", ".join(
                      f"{band} {found}/{total}"
                      for band, (found, total) in nd["by_size_px"].items()) + "."]
    if r.get("elevation_deg"):
        e = r["elevation_deg"]
        lines += ["", "Objects seen at (deg under the horizon, median [5th, 95th percentile]): "
                  + "; ".join(f"{split} {v['p50']} [{v['p5']}, {v['p95']}]"
                              for split, v in e.items() if v) + "."]
    for setting, diffs in r.get("differences", {}).items():
        lines += _differences(diffs, f"{PREDICTED_MINUS_INSCRIBED}, {setting.strip('_')}")
    return lines


def _sampling(r: dict[str, Any]) -> str:
    """How the detector drew its training frames (runs before the setting: equally often)."""
    if r.get("detector_balanced"):
        return "The detector drew rare labels' frames more often (repeat factors)."
    return "The detector drew every frame equally often (the trainer's default)."


def _num(value: float | None, spec: str = ".2f") -> str:
    """A number formatted by ``spec``, or a dash when there is none."""
    return "—" if value is None else format(value, spec)


def _seed_runs(r: dict[str, Any], first: dict[str, Any] | None) -> list[dict[str, Any]]:
    """A seeds experiment's runs, after ``first`` (the seed-0 experiment) when present."""
    return ([{**first, "seed": first.get("seed", 0)}] if first else []) + list(r["seeds"])


def _interval(d: dict[str, Any]) -> str:
    """A paired difference and its 95 % interval: ``-1.63 [-2.32, -0.88]``."""
    return (f"{_num(d.get('difference'), '+.2f')} [{_num(d.get('low'), '+.2f')}, "
            f"{_num(d.get('high'), '+.2f')}]")


def _spread(gains: list[float]) -> list[str]:
    """The differences' mean and sd over seeds (nothing for fewer than two)."""
    if len(gains) < 2:
        return []
    return ["", f"Over {len(gains)} seeds the median-position difference is "
            f"{np.mean(gains):+.2f} cm (sd {np.std(gains, ddof=1):.2f}; each seed's "
            f"interval above is over frames)."]


def _seeds(r: dict[str, Any], first: dict[str, Any] | None) -> list[str]:
    """The hard scenario over training seeds: each seed's headline figures, then their spread.

    ``first``: the ``near_far_hard`` result (seed 0), shown as the first row when present.
    """
    runs = _seed_runs(r, first)
    lines = ["The near-trained models retrained with other seeds, tested on the same far "
             "frames (the paper's protocol: orientation known, no significance test).", "",
             "| seed | predicted median cm | inscribed median cm | predicted minus inscribed "
             "[95 %] | within 10 cm, predicted / inscribed | true boxes, predicted / "
             "inscribed median cm | detector recall | recall at 640x480 |",
             "|---:|---:|---:|---|---|---|---:|---:|"]
    gains = []
    for run in runs:
        p, i = run["predicted"], run["inscribed"]
        d = run["differences"]["paper_protocol"]["median_position_cm"]
        if d.get("difference") is not None:
            gains.append(d["difference"])
        tp, ti = run.get("predicted_true_boxes", {}), run.get("inscribed_true_boxes", {})
        native = (run.get("detector_native") or {}).get("detector") or {}
        lines.append(f"| {run['seed']} | {_num(p['median_position_cm'])} | "
                     f"{_num(i['median_position_cm'])} | {_interval(d)} | "
                     f"{_num(p['within_10cm'], '.1%')} / {_num(i['within_10cm'], '.1%')} | "
                     f"{_num(tp.get('median_position_cm'))} / "
                     f"{_num(ti.get('median_position_cm'))} | "
                     f"{_num((run.get('detector') or {}).get('recall'), '.3f')} | "
                     f"{_num(native.get('recall'), '.3f')} |")
    return lines + _spread(gains)


def _easy_seeds(r: dict[str, Any], first: dict[str, Any] | None) -> list[str]:
    """The easy scenario over training seeds: each seed's near and far rows, then the spread.

    ``first``: the ``near_far_easy`` result (seed 0), shown first when present.
    """
    runs = _seed_runs(r, first)
    lines = ["The models trained on near + far, retrained with other seeds, tested on the same "
             "held-out frames of both captures (the paper's protocol: orientation known, no "
             "significance test).", "",
             "| seed | test frames | predicted median cm | inscribed median cm | within 10 cm, "
             "predicted / inscribed | predicted minus inscribed, all test frames [95 %] |",
             "|---:|---|---:|---:|---|---|"]
    gains = []
    for run in runs:
        d = run["differences"]["paper_protocol"]["median_position_cm"]
        if d.get("difference") is not None:
            gains.append(d["difference"])
        for capture, part in run.get("by_capture", {}).items():
            p, i = part["predicted"], part["inscribed"]
            lines.append(f"| {run['seed']} | {capture} ({p['frames']}) | "
                         f"{_num(p['median_position_cm'])} | {_num(i['median_position_cm'])} | "
                         f"{_num(p['within_10cm'], '.1%')} / {_num(i['within_10cm'], '.1%')} | "
                         f"{_interval(d)} |")
    return lines + _spread(gains)


#: The labels the room's near capture shows least (the can in 8 of 250 frames, the bunny 16).
RARE_LABELS = ("bunny", "can")


def _sampling_rows(seeds: list[dict[str, Any]],
                   variants: list[tuple[str, dict[int, dict[str, Any]]]]) -> list[str]:
    """Per seed, a row per detector training variant (name, rows by seed) that has it."""
    lines = ["| seed | detector training | recall / precision | at 640x480 | "
             + " | ".join(RARE_LABELS) + " | predicted median cm |",
             "|---:|---|---|---|" + "---:|" * len(RARE_LABELS) + "---:|"]
    for seed in [run["seed"] for run in seeds]:
        for variant, rows in variants:
            row = rows.get(seed)
            if not row:
                continue
            d = row.get("detector") or {}
            n = (row.get("detector_native") or {}).get("detector") or {}
            rare = " | ".join("{}/{}".format(*d.get("by_label", {}).get(label, ["—", "—"]))
                              for label in RARE_LABELS)
            lines.append(f"| {seed} | {variant} | {_num(d.get('recall'), '.3f')} / "
                         f"{_num(d.get('precision'), '.3f')} | "
                         f"{_num(n.get('recall'), '.3f')} / {_num(n.get('precision'), '.3f')}"
                         f" | {rare} | {_num(row['predicted']['median_position_cm'])} |")
    return lines


def _by_seed(result: dict[str, Any] | None) -> dict[int, dict[str, Any]]:
    """A seeds experiment's rows by seed (empty when it did not run)."""
    return {s["seed"]: s for s in (result or {}).get("seeds", [])}


def _balanced_seeds(r: dict[str, Any], results: dict[str, dict[str, Any]]) -> list[str]:
    """The hard scenario with rare labels' frames drawn more often, beside equal draws.

    The equal rows are the same seeds' ``near_far_hard`` and ``near_far_hard_seeds``.
    """
    plain = {0: results.get("near_far_hard")} | _by_seed(results.get("near_far_hard_seeds"))
    return ["The hard scenario again, the detector drawing the frames of rare labels more "
            "often (repeat factors, `reloc train detector --balance`), beside the same seed "
            "with every frame drawn equally often (the rows above). Recall / precision at "
            "320x240 and at 640x480; found of the far boxes of the rarest labels (at "
            "320x240); the predicted median (the paper's protocol). Each run trains its own "
            "predictor too: the pose column differs by both networks' training, the "
            "detector columns by the detector's alone.", "",
            *_sampling_rows(r["seeds"], [("equal", {k: v for k, v in plain.items() if v}),
                                         ("balanced", _by_seed(r))])]


#: The experiments whose detectors train on mosaics, by share (smaller first).
MOSAIC_EXPERIMENTS = ("near_far_hard_mosaic", "near_far_hard_mosaic75")


def _mosaic_share(result: dict[str, Any]) -> float:
    """The share of mosaics of a seeds experiment's detectors (0 without)."""
    return float(next((s.get("detector_mosaic") for s in result["seeds"]), None) or 0.0)


def _mosaic_seeds(r: dict[str, Any], results: dict[str, dict[str, Any]]) -> list[str]:
    """The balanced hard scenario with mosaics, beside each seed's balanced run.

    Also beside the mosaic experiments of a smaller share, when they ran.
    """
    share = _mosaic_share(r)
    smaller = [res for name in MOSAIC_EXPERIMENTS
               if (res := results.get(name)) and 0 < _mosaic_share(res) < share]
    default = RoomPlan().detector_epochs
    epochs = next((s["epochs"]["detector"] for s in r["seeds"] if "epochs" in s), None)
    longer = f" --epochs {epochs}" if epochs and epochs != default else ""
    return [f"The balanced hard scenario again, {_num(share, '.0%')} of the detector's "
            "examples a 2x2 mosaic of near frames (`reloc train detector --balance --mosaic "
            f"{share}{longer}`): objects at a quarter to three quarters of their zoomed size, "
            "among real neighbours. Beside each seed's balanced run; the predictors are the "
            "same seeds' (same configuration), so every column differs by the detector "
            "alone" + (f", here trained for {epochs} epochs instead of "
                       f"{default}." if longer else "."), "",
            *_sampling_rows(r["seeds"], [
                ("balanced", _by_seed(results.get("near_far_hard_balanced"))),
                *((f"balanced + mosaic {_mosaic_share(res)}", _by_seed(res))
                  for res in smaller),
                (f"balanced + mosaic {share}", _by_seed(r))])]


def _choice_seeds(r: dict[str, Any], first: dict[str, Any] | None) -> list[str]:
    """Each ellipsoid's predictor over training seeds: its predicted rates, then their spread.

    ``first``: the ``ellipsoid_choice`` result (seed 0), the first row when present.
    """
    runs: list[dict[str, Any]] = (
        [{"seed": 0, "variants": {v: m["predicted"] for v, m in first["variants"].items()
                                  if v != "demo_predictor"}}] if first else [])
    runs += list(r["seeds"])
    keys = ("reprojection_within_5px", "position_within_5cm", "add_within_10pct")
    lines = ["Each variant's predictor retrained with other seeds, tested on the same mask "
             "boxes (significance test off).", "",
             "| ellipsoid | seed | " + " | ".join(keys) + " |", "|---|---:|---:|---:|---:|"]
    spread = []
    for variant in runs[0]["variants"] if runs else []:
        values = {k: [run["variants"][variant][k] for run in runs] for k in keys}
        lines += [f"| {variant} | {run['seed']} | "
                  + " | ".join(_fmt(k, run["variants"][variant][k]) for k in keys) + " |"
                  for run in runs]
        if len(runs) > 1:
            spread.append(f"{variant} {_fmt(keys[0], float(np.mean(values[keys[0]])))} "
                          f"(sd {_fmt(keys[0], float(np.std(values[keys[0]], ddof=1)))})")
    if spread:
        lines += ["", f"Within 5 px over {len(runs)} seeds, mean (sd): " + ", ".join(spread)
                  + "."]
    return lines


def _demo_seeds(r: dict[str, Any], results: dict[str, dict[str, Any]]) -> list[str]:
    """The demo's predictor over training seeds: ``full_6dof`` and ``position_prior_2deg``.

    Seed 0 is the demo's own predictor (those two experiments' rows), when present.
    """
    six, prior = results.get("full_6dof"), results.get("position_prior_2deg")
    runs = ([{"seed": 0, "full_6dof": six, "position_prior_2deg": prior["predicted"]}]
            if six and prior else []) + list(r["seeds"])
    lines = ["The demo's predictor retrained with other seeds as `reloc train demo` trains it "
             "(same views, split and settings), tested on the same frames and mask boxes: "
             "`full_6dof` (served solver) and `position_prior_2deg` (significance test off).",
             "", "| seed | full 6-DoF, predicted | predicted minus inscribed, median cm "
             "[95 %] | centre only | prior 2°, within 5 px | prior 2°, ADD 10 % |",
             "|---:|---|---|---|---:|---:|"]
    medians, within = [], []
    for run in runs:
        f, p = run["full_6dof"], run["position_prior_2deg"]
        d = f["differences"]["median_position_cm"]
        medians.append(f["predicted"]["median_position_cm"])
        within.append(p["reprojection_within_5px"])
        lines.append(f"| {run['seed']} | {_cell(f['predicted'])} | "
                     f"{_num(d.get('difference'), '+.2f')} [{_num(d.get('low'), '+.2f')}, "
                     f"{_num(d.get('high'), '+.2f')}] | {_cell(f['centre_only'])} | "
                     f"{_fmt('rate', p['reprojection_within_5px'])} | "
                     f"{_fmt('rate', p['add_within_10pct'])} |")
    medians = [m for m in medians if m is not None and np.isfinite(m)]
    if len(runs) > 1:
        lines += ["", f"Over {len(runs)} seeds, mean (sd): full 6-DoF predicted median "
                  + (f"{np.mean(medians):.2f} cm (sd {np.std(medians, ddof=1):.2f})"
                     if len(medians) == len(runs) else "— (a seed localized too few frames)")
                  + "; prior 2° "
                  f"within 5 px {_fmt('rate', float(np.mean(within)))} (sd "
                  f"{_fmt('rate', float(np.std(within, ddof=1)))})."]
    return lines


#: The experiments retrained with more seeds: their table, and the experiment of seed 0.
SEED_SECTIONS: dict[str, Callable[[dict[str, Any], dict[str, dict[str, Any]]], list[str]]] = {
    "near_far_hard_seeds": lambda r, results: _seeds(r, results.get("near_far_hard")),
    "near_far_easy_seeds": lambda r, results: _easy_seeds(r, results.get("near_far_easy")),
    "ellipsoid_choice_seeds": lambda r, results: _choice_seeds(
        r, results.get("ellipsoid_choice")),
    "near_far_hard_balanced": _balanced_seeds,
    "near_far_hard_mosaic": _mosaic_seeds,
    "near_far_hard_mosaic75": _mosaic_seeds,
    "demo_seeds": _demo_seeds,
}


def _new_configuration(r: dict[str, Any]) -> list[str]:
    """The moved-objects experiment's text: what the update found, and each object alone."""
    truth = r.get("true_moves_m", {})
    found = r.get("found_moved", {})
    lines = ["", "Predicted rows: the map rebuilt from the predicted ellipses; inscribed rows: "
             "the map rebuilt from the detector's boxes. With the old map: predicted "
             + _cell(r["old_map"]["predicted"]) + ", inscribed "
             + _cell(r["old_map"]["inscribed"]) + ".",
             "", f"Truly moved: objects {', '.join(map(str, r.get('truly_moved', [])))}; "
             "found by the update (median ellipse IoU with the old projection): "
             + (", ".join(f"{k} ({v:.2f})" for k, v in found.items()) or "none") + "."]
    errors = r.get("centre_error_cm", {})
    if errors:
        lines += ["", "| moved object | true move cm | centre error, predicted rebuild cm | "
                  "from boxes cm | old map cm |", "|---:|---:|---:|---:|---:|"]
        lines += [f"| {k} | {100 * truth.get(k, float('nan')):.1f} | {e['predicted']:.2f} | "
                  f"{e['from_boxes']:.2f} | {e['old_map']:.2f} |" for k, e in errors.items()]
    single = r.get("single_object", {})
    if single:
        lines += ["", "Each moved object alone, orientation exact (P1E, significance test off):",
                  "", "| object | predicted, rebuilt | inscribed, rebuilt from boxes | "
                  "predicted, old map |", "|---:|---|---|---|"]
        lines += [f"| {k} | {_cell(v['predicted'])} | {_cell(v['inscribed'])} | "
                  f"{_cell(v['predicted_old_map'])} |" for k, v in single.items()]
    return lines


def _section(name: str, r: dict[str, Any], results: dict[str, dict[str, Any]]
             ) -> list[str]:
    """One experiment's markdown section (after its heading); ``results``: all of them."""
    lines: list[str] = []
    paper = r.get("paper") or {}
    if paper:
        lines += [f"The paper: {paper['source']}.", ""]
    if name == "position_prior_2deg":
        lines += _rate_table({m: r[m] for m in ("predicted", "inscribed")}, LINEMOD_KEYS, paper)
        lines += ["", "Rates with the significance test off, as the paper's method has none; "
                  "`answered_as_served` is the share the service itself answers (test on).",
                  "", f"![position error curve]({r['plot']})"]
    elif name == "ellipsoid_choice":
        rows = {f"{v}, {m.replace('_', ' ')}": r["variants"][v][m] for v in r["variants"]
                for m in ("predicted", "inscribed", "predicted_own_boxes",
                          "inscribed_own_boxes") if m in r["variants"][v]}
        lines += _rate_table(rows, LINEMOD_KEYS[:3] + ["add_within_10pct"], {
            f"{v}, predicted": figures for v, figures in paper.items()
            if isinstance(figures, dict)})
        lines += ["", "Volume of each ellipsoid over the reconstructed one (mean): " + ", ".join(
            f"{v} {r['variants'][v]['mean_volume_ratio']:.2f}" for v in r["variants"]) + "."]
    elif name in SEED_SECTIONS:
        lines += SEED_SECTIONS[name](r, results)
    elif name.startswith("near_far"):
        lines += _near_far(r)
    elif name == "box_noise":
        lines += ["| noise half-range px | predicted | inscribed | centre only |",
                  "|---:|---|---|---|"]
        lines += [f"| {row['noise_px']:g} | {_cell(row['predicted'])} | "
                  f"{_cell(row['inscribed'])} | {_cell(row.get('centre_only', {}))} |"
                  for row in r["levels"]]
        lines += ["", f"![box noise]({r['plot']})"]
    else:
        methods = [m for m in ("predicted", "inscribed", "centre_only", "mask_fit") if m in r]
        rows = {m: r[m] for m in methods}
        if "p2e" in r:  # the paper's solver: its figures beside these rows, not the P3P ones
            rows = {f"{m}, P3P (served)": v for m, v in rows.items()}
            rows.update({m: r["p2e"][m] for m in ("predicted", "inscribed", "centre_only")
                         if m in r["p2e"]})
        lines += _rate_table(rows, POSE_KEYS, paper)
        if "p2e" in r:
            lines += ["", "Rows without a solver name: P2E alone, the paper's solver; "
                      "`P3P (served)`: the service's own choice on the same frames."]
        if name == "new_configuration":
            lines += _new_configuration(r)
        lines += _differences(r.get("differences", {}), PREDICTED_MINUS_INSCRIBED + (
            ", P3P (served)" if "p2e" in r else ""))
        if "p2e" in r:
            lines += _differences(r["p2e"].get("differences", {}),
                                  PREDICTED_MINUS_INSCRIBED + ", P2E")
        lines += _differences(r.get("differences_centre_only", {}),
                              "Predicted minus centre only (the predicted shape's share)")
    if paper.get("why_different"):
        lines += ["", f"Why ours differ: {paper['why_different']}."]
    return lines


def markdown(results: dict[str, dict[str, Any]], quick: bool) -> str:
    """paper.md: one section per experiment, the paper's figures beside ours."""
    lines = ["# The paper's experiments on the project's worlds" + (" (quick)" if quick else ""),
             "", "Medians in cm (positions) or degrees (orientations), rates in %; every row "
             "of a table on the same frames and boxes; `the paper` rows are the paper's own "
             "figures (its table numbers). `centre only` is the ablation: the predicted "
             "centre with the inscribed ellipse's axes and angle.", ""]
    for name, r in results.items():
        ran = r.get("machine")
        where = [f"Run on {ran['cpu']}, {ran['date']}.", ""] if ran else []
        lines += [f"## {name}", "", *where, *_section(name, r, results), ""]
    return "\n".join(lines)


def plot_noise(rows: list[dict[str, Any]], path: Path) -> None:
    """Fig. 8 of the paper, ours: median errors against the box noise (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    x = [r["noise_px"] for r in rows]
    for method, style in (("predicted", "o-"), ("inscribed", "s--")):
        for ax, key in ((axes[0], "median_orientation_deg"), (axes[1], "median_position_cm")):
            values = [r[method][key] for r in rows]
            ax.plot(x, [np.nan if v is None else v for v in values], style, label=method)
    axes[0].set(xlabel="box noise half-range (px)", ylabel="median orientation error (deg)")
    axes[1].set(xlabel="box noise half-range (px)", ylabel="median position error (cm)")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_cdf(result: dict[str, Any], path: Path) -> None:
    """Fig. 6 of the paper, ours: the share of tests within each position error (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for method, style in (("predicted", "o-"), ("inscribed", "s--")):
        ax.plot(range(0, 21), result[method]["position_cdf_cm"], style, label=method)
    ax.set(xlabel="position error threshold (cm)", ylabel="share of tests within",
           ylim=(0, 1.02))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
