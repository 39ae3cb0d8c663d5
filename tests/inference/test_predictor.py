"""The ellipse predictor at run time: exact decoding, and the server path = the training path."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from service.geometry.crop import crop_from_image
from service.geometry.ellipse import Ellipse
from service.geometry.multibin import MultiBin
from service.inference.predictor import EllipsePredictor, decode_ellipses
from service.inference.preprocess import read_image, to_rgb
from training.data.crops import Sample, make_crop
from training.export.onnx_export import export_ellipse_net
from training.models.ellipse_net import EllipseNet, EllipseNetConfig
from training.train_predictor import predict_in_image


def random_ellipses(rng: np.random.Generator, n: int) -> Ellipse:
    return Ellipse(rng.uniform([100, 80], [540, 400], (n, 2)), rng.uniform(15, 90, (n, 2)),
                   rng.uniform(-np.pi / 2, np.pi / 2, n))


def test_decoding_inverts_the_crop_map_exactly(rng: np.random.Generator) -> None:
    truth = random_ellipses(rng, 50)
    size, mb = 96, MultiBin(6, 0.3)
    H = crop_from_image(truth.box() + rng.normal(0, 3, (50, 4)), size, 0.1)
    in_crop = truth.transform(H)
    _, corrections, best = mb.encode(in_crop.angle)
    scores = np.eye(mb.num_bins)[best]
    out = decode_ellipses(in_crop.center / size, in_crop.axes / size, scores, corrections, H,
                          size, mb)
    np.testing.assert_allclose(out.as_params(), truth.as_params(), atol=1e-8)


def test_server_predictions_equal_the_training_path(tmp_path: Path,
                                                    rng: np.random.Generator) -> None:
    torch.manual_seed(3)
    net = EllipseNet(EllipseNetConfig(input_size=64, num_objects=2, num_bins=4, width=8)).eval()
    path = export_ellipse_net(net, tmp_path / "p", {"object_ids": [11, 12],
                                                   "labels": ["mug", "duck"],
                                                   "margin": 0.1, "overlap": 0.2})
    image = tmp_path / "frame.png"
    cv2.imwrite(str(image), rng.integers(0, 255, (480, 640, 3), dtype=np.uint8))
    truth = random_ellipses(rng, 3)
    boxes = truth.box() + rng.normal(0, 4, (3, 4))
    heads = [0, 1, 0]
    crops = [make_crop(Sample(image, truth[i], heads[i]), 64, MultiBin(4, 0.2), None,
                       margin=0.1, box=boxes[i]) for i in range(3)]
    expected = predict_in_image(net, [c for c in crops if c is not None], MultiBin(4, 0.2))
    predictor = EllipsePredictor(path, threads=1)
    frame = to_rgb(read_image(image, cv2.IMREAD_UNCHANGED))
    got = predictor.predict(frame, boxes, [11, 12, 11])
    every = predictor.predict_heads(frame, boxes)
    assert every.shape == (3, 2)
    np.testing.assert_allclose(every[np.arange(3), [0, 1, 0]].center, got.center)
    np.testing.assert_allclose(got.center, expected.center, atol=1e-2)
    np.testing.assert_allclose(got.axes, expected.axes, atol=1e-2)
    np.testing.assert_allclose(np.cos(2 * (got.angle - expected.angle)), 1.0, atol=1e-4)
    assert predictor.info.object_ids == (11, 12) and predictor.info.input_size == 64


def test_a_model_exported_before_uint8_inputs_still_serves_the_same(
        tmp_path: Path, rng: np.random.Generator) -> None:
    """Float (B, 3, S, S) graphs without ``input_format`` (exports before the lite nets)."""
    import json

    torch.manual_seed(5)
    net = EllipseNet(EllipseNetConfig(input_size=64, num_objects=1, backbone="small",
                                      width=8)).eval()
    meta = {"object_ids": [3], "labels": ["mug"], "margin": 0.1, "overlap": 0.2}
    new = export_ellipse_net(net, tmp_path / "new", meta)
    old = tmp_path / "old"
    old.mkdir()
    torch.onnx.export(net, (torch.rand(2, 3, 64, 64),), str(old / "model.onnx"),
                      input_names=["crops"], output_names=["center", "axes", "bin_scores",
                                                           "corrections"],
                      opset_version=17, dynamo=False, dynamic_axes={"crops": {0: "b"}})
    old_meta = {k: v for k, v in json.loads((tmp_path / "new" / "model.json").read_text()
                                            ).items() if k != "input_format"}
    (old / "model.json").write_text(json.dumps(old_meta))
    frame = rng.integers(0, 255, (480, 640, 3), dtype=np.uint8)
    boxes = random_ellipses(rng, 4).box()
    a = EllipsePredictor(new, threads=1)
    b = EllipsePredictor(old / "model.onnx", threads=1)
    assert (a.info.input_format, b.info.input_format) == ("uint8_nhwc", "float_nchw")
    got, want = a.predict(frame, boxes, [3] * 4), b.predict(frame, boxes, [3] * 4)
    np.testing.assert_allclose(got.as_params(), want.as_params(), atol=1e-3)
