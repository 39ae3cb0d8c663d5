"""The detector: targets and decoding agree, it learns, it exports, it counts matches right."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import onnxruntime as ort
import pytest
import torch

from training.data.augment import AugmentOptions
from training.data.crops import ImageCache
from training.data.detections import (
    DetectionSample,
    balanced_pool,
    centernet_targets,
    make_mosaic,
)
from training.export.onnx_export import export_detector
from training.models.detector import (
    DetectorConfig,
    DetectorWithDecoding,
    build_detector,
    decode_peaks,
    detector_loss,
)
from training.train_detector import match_counts


def random_boxes(rng: np.random.Generator, n: int, size: tuple[int, int]) -> np.ndarray:
    c = rng.uniform([20, 20], [size[0] - 20, size[1] - 20], (n, 2))
    wh = rng.uniform(12, 60, (n, 2))
    return np.concatenate([c - wh / 2, c + wh / 2], 1)


def test_perfect_heads_decode_to_the_target_boxes(rng: np.random.Generator) -> None:
    size = (160, 128)
    boxes = random_boxes(rng, 5, size)
    classes = rng.integers(0, 3, 5)
    t = centernet_targets(np.zeros((128, 160, 3), np.uint8), boxes, classes, size, 3)
    assert t.mask.sum() == 5
    logits = torch.logit(torch.tensor(t.heatmap).clamp(1e-6, 1 - 1e-6))[None]
    out, scores, labels = decode_peaks(logits, torch.tensor(t.size)[None],
                                       torch.tensor(t.offset)[None], 5)
    order = np.lexsort(boxes.T[::-1])
    found = out[0].numpy().astype(float)
    np.testing.assert_allclose(found[np.lexsort(found.T[::-1])], boxes[order], atol=1e-3)
    assert sorted(labels[0].tolist()) == sorted(classes.tolist())
    np.testing.assert_allclose(scores[0].numpy(), 1.0, atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("arch", ["lite", "centernet-small"])
def test_it_learns_a_few_frames_and_exports_the_same_boxes(tmp_path: Path, arch: str,
                                                          rng: np.random.Generator) -> None:
    torch.manual_seed(0)
    size = (96, 64)
    images, targets = [], []
    for _ in range(4):
        img = np.full((64, 96, 3), 40, np.uint8)
        boxes = random_boxes(rng, 2, size)
        for b in boxes.astype(int):
            img[b[1] : b[3], b[0] : b[2]] = (230, 200, 30)
        t = centernet_targets(img, boxes, np.zeros(2, np.int64), size, 1)
        images.append(img)
        targets.append(t)
    x = torch.tensor(np.stack(images)).permute(0, 3, 1, 2).float() / 255
    heatmap, sizes, offset, mask = (torch.tensor(np.stack([getattr(t, k) for t in targets]))
                                    for k in ("heatmap", "size", "offset", "mask"))
    stacked = (heatmap, sizes, offset, mask)
    net = build_detector(DetectorConfig(96, 64, 1, width=16 if arch == "lite" else 8,
                                        max_detections=10, arch=arch))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    net.train()
    first = detector_loss(net(x), *stacked)["total"].item()
    for _ in range(40):
        opt.zero_grad()
        loss = detector_loss(net(x), *stacked)["total"]
        loss.backward()
        opt.step()
    assert detector_loss(net(x), *stacked)["total"].item() < 0.5 * first
    model = DetectorWithDecoding(net).eval()
    path = export_detector(model, tmp_path / "det", {"labels": ["box"]})
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    with torch.no_grad():
        want = [t.numpy() for t in model(x[:1])]
    pixels = np.stack(images[:1])  # the graph takes (1, H, W, 3) uint8 as the server has it
    got = session.run(["boxes", "scores", "labels"], {"images": pixels})
    np.testing.assert_allclose(got[1], want[1], atol=1e-4)
    strong = want[1][0] > 0.05  # ordering among near-zero scores may differ
    np.testing.assert_allclose(got[0][0][strong], want[0][0][strong], atol=1e-3)


def test_match_counts_is_one_to_one_and_per_class() -> None:
    truth = np.array([[0, 0, 10, 10], [20, 20, 30, 30]], float)
    classes = np.array([0, 1])
    pred = np.array([[0, 0, 10, 11], [0, 0, 10, 10], [20, 20, 30, 30], [50, 50, 60, 60]], float)
    # the second prediction duplicates a matched box; the third has the wrong class
    assert match_counts(pred, np.array([0, 0, 0, 0]), truth, classes) == (1, 4, 2)
    assert match_counts(pred[[0, 2]], np.array([0, 1]), truth, classes) == (2, 2, 2)


def test_balanced_pool_repeats_a_rare_labels_frames() -> None:
    def frame(*classes: int) -> DetectionSample:
        return DetectionSample(Path("f.png"), np.zeros((len(classes), 4)),
                               np.array(classes, np.int64))

    # label 0 in 16 frames, label 1 in 1 (16 times rarer), label 2 nowhere; one empty frame
    samples = [frame(0) for _ in range(15)] + [frame(0, 1), frame()]
    pool = balanced_pool(samples, 3)
    counts = np.bincount(pool, minlength=len(samples))
    assert counts[15] == 4  # sqrt(16): the rare label's frame, though it also shows label 0
    assert set(counts[:15]) == {1} and counts[16] == 1
    assert sum(1 in samples[j].classes for j in pool) == 4
    assert np.array_equal(balanced_pool([frame(), frame()], 3), [0, 1])


def test_a_mosaic_keeps_each_object_where_its_pixels_land(tmp_path: Path) -> None:
    """Four frames, each one white square on black: every target box lies on white pixels,
    and the objects come out smaller than letterboxing a frame alone would make them."""
    samples = []
    for k in range(4):
        frame = np.zeros((240, 320, 3), np.uint8)
        x, y = 60 + 40 * k, 50 + 30 * k
        frame[y:y + 40, x:x + 40] = 255
        path = tmp_path / f"{k}.png"
        cv2.imwrite(str(path), frame)
        samples.append(DetectionSample(path, np.array([[x - 0.5, y - 0.5, x + 39.5, y + 39.5]]),
                                       np.array([k], np.int64)))
    still = AugmentOptions(p=0.0, p_degrade=0.0, zoom=(1.0, 1.0))
    sizes, found = [], set()
    for seed in range(10):
        t = make_mosaic(samples, (320, 240), 4, np.random.default_rng(seed), ImageCache(),
                        still)
        assert t.image.shape == (240, 320, 3) and len(t.boxes) == len(t.classes) <= 4
        for box, label in zip(t.boxes, t.classes, strict=True):
            c = np.round((box[:2] + box[2:]) / 2).astype(int)
            assert 0 <= c[0] < 320 and 0 <= c[1] < 240
            assert t.image[c[1], c[0]].min() > 200, "the box's centre is not on its square"
            sizes.append(box[2] - box[0])
            found.add(int(label))
        assert t.mask.sum() == len(t.boxes)
    assert found == {0, 1, 2, 3}
    assert 0.2 * 40 < np.median(sizes) < 0.8 * 40
