"""The detector adapter on generated ONNX graphs of each layout, and its letterbox."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from service.inference.detector import Detector, letterbox_matrix, map_boxes


def constant_graph(path: Path, outputs: dict[str, np.ndarray], input_hw: tuple[int, int],
                   meta: dict[str, object] | None) -> Path:
    """An ONNX graph that ignores its image and returns fixed tensors (our planted answer)."""
    h, w = input_hw
    nodes = [helper.make_node("Shape", ["images"], ["shape"])]  # uses the input
    outs = []
    for name, value in outputs.items():
        nodes.append(helper.make_node("Constant", [], [name],
                                      value=numpy_helper.from_array(value, name + "_value")))
        dtype = TensorProto.INT64 if value.dtype == np.int64 else TensorProto.FLOAT
        outs.append(helper.make_tensor_value_info(name, dtype, list(value.shape)))
    outs.append(helper.make_tensor_value_info("shape", TensorProto.INT64, [4]))
    graph = helper.make_graph(nodes, "planted", [helper.make_tensor_value_info(
        "images", TensorProto.FLOAT, [1, 3, h, w])], outs)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.mkdir(parents=True, exist_ok=True)
    onnx.save(model, str(path / "model.onnx"))
    if meta is not None:
        (path / "model.json").write_text(json.dumps(meta))
    return path / "model.onnx"


FRAME = np.zeros((480, 640, 3), np.uint8)


def test_letterbox_maps_the_frame_into_the_input_centred() -> None:
    A = letterbox_matrix(640, 480, (320, 320))
    # the frame's outer edges land on the input's, rows padded by 40 px above and below
    corners = np.array([[-0.5, -0.5, 1.0], [639.5, 479.5, 1.0]]) @ A.T
    np.testing.assert_allclose(corners[:, :2], [[-0.5, 39.5], [319.5, 279.5]], atol=1e-12)
    boxes = np.array([[10.0, 20.0, 110.0, 220.0]])
    A_inv = np.asarray(np.linalg.inv(A), np.float64)
    np.testing.assert_allclose(map_boxes(map_boxes(boxes, A), A_inv), boxes)


def test_yolo_layout_is_decoded_nms_and_thresholded(tmp_path: Path) -> None:
    labels = ["mug", "duck", "ball"]
    # candidates in input px (cx, cy, w, h) + 3 class scores; input 320x320, frame 640x480
    cands = np.array([
        [100, 140, 40, 60, 0.9, 0.0, 0.1],   # mug
        [102, 141, 42, 58, 0.7, 0.0, 0.0],   # same mug, lower: suppressed by NMS
        [102, 141, 42, 58, 0.0, 0.6, 0.0],   # a duck at the same place: other class, kept
        [250, 200, 30, 30, 0.0, 0.0, 0.2],   # below the threshold
    ], np.float32)
    path = constant_graph(tmp_path / "yolo", {"output0": cands.T[None].copy()}, (320, 320),
                          {"kind": "detector", "layout": "yolo", "input_size": [320, 320],
                           "labels": labels, "score_threshold": 0.3})
    found = Detector(path, threads=1).detect(FRAME)
    assert found.labels == ("mug", "duck")
    np.testing.assert_allclose(found.scores, [0.9, 0.6], rtol=1e-6)
    A = letterbox_matrix(640, 480, (320, 320))
    expected = map_boxes(np.array([[80, 110, 120, 170], [81, 112, 123, 170]], float),
                         np.asarray(np.linalg.inv(A), np.float64))
    np.testing.assert_allclose(found.boxes, expected, atol=1e-4)
    # the transposed YOLO output (1, N, 4 + C) decodes the same
    path_t = constant_graph(tmp_path / "yolo_t", {"output0": cands[None].copy()}, (320, 320),
                            json.loads((tmp_path / "yolo" / "model.json").read_text()))
    again = Detector(path_t, threads=1).detect(FRAME)
    np.testing.assert_allclose(again.boxes, found.boxes)


def test_boxes_scores_labels_layout_and_stretch(tmp_path: Path) -> None:
    boxes = np.array([[[10, 20, 50, 80], [100, 100, 120, 130], [0, 0, 5, 5]]], np.float32)
    scores = np.array([[0.5, 0.95, 0.1]], np.float32)
    classes = np.array([[1, 0, 0]], np.int64)
    path = constant_graph(tmp_path / "bsl", {"boxes": boxes, "scores": scores,
                                             "labels": classes}, (240, 320),
                          {"kind": "detector", "layout": "boxes_scores_labels",
                           "input_size": [320, 240], "labels": ["can", "book"],
                           "resize": "stretch"})
    found = Detector(path, threads=1).detect(np.zeros((960, 1280, 3), np.uint8))
    assert found.labels == ("can", "book")  # best first; 0.1 is under the default 0.3
    A = letterbox_matrix(1280, 960, (320, 240), stretch=True)
    np.testing.assert_allclose(found.boxes, map_boxes(np.asarray(boxes[0, [1, 0]], np.float64),
                                                     np.asarray(np.linalg.inv(A), np.float64)),
                               atol=1e-4)


def test_outputs_are_found_by_name_whatever_their_order(tmp_path: Path) -> None:
    # torchvision's exported detectors return boxes, labels, scores (in that order)
    outputs: dict[str, np.ndarray] = {"boxes": np.array([[10, 20, 50, 80]], np.float32),
               "labels": np.array([1], np.int64), "scores": np.array([0.9], np.float32)}
    meta: dict[str, object] = {"kind": "detector", "layout": "boxes_scores_labels",
                               "input_size": [640, 480], "labels": ["can", "book"]}
    found = Detector(constant_graph(tmp_path / "tv", outputs, (480, 640), meta)).detect(FRAME)
    assert found.labels == ("book",) and found.scores.tolist() == pytest.approx([0.9])
    renamed = {"dets": outputs["boxes"], "cls": outputs["labels"], "conf": outputs["scores"]}
    meta["outputs"] = {"boxes": "dets", "scores": "conf", "labels": "cls"}
    again = Detector(constant_graph(tmp_path / "named", renamed, (480, 640), meta)).detect(FRAME)
    np.testing.assert_allclose(again.boxes, found.boxes)
    meta["outputs"] = {"boxes": "nope", "scores": "conf", "labels": "cls"}
    with pytest.raises(ValueError, match="no output named"):
        Detector(constant_graph(tmp_path / "bad", renamed, (480, 640), meta))


@pytest.mark.parametrize(("meta", "message"), [
    (None, "kind"),
    ({"kind": "detector", "layout": "ssd", "input_size": [320, 320], "labels": ["a"]},
     "unknown layout"),
    ({"kind": "detector", "layout": "yolo", "labels": ["a"]}, "input_size"),
    ({"kind": "ellipse_predictor"}, "not a detector"),
])
def test_bad_contracts_are_clear_errors(tmp_path: Path, meta: dict[str, object] | None,
                                        message: str) -> None:
    out = np.zeros((1, 5, 3), np.float32)
    path = constant_graph(tmp_path / "m", {"output0": out}, (320, 320), meta)
    with pytest.raises(ValueError, match=message):
        Detector(path, threads=1)


def test_a_file_that_is_not_onnx(tmp_path: Path) -> None:
    bad = tmp_path / "model.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="not a loadable ONNX model"):
        Detector(bad)
    with pytest.raises(FileNotFoundError):
        Detector(tmp_path / "missing.onnx")
