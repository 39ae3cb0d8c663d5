"""The ``reloc`` command line, run in-process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.cli import main


def test_project_prints_the_projected_ellipses(capsys: pytest.CaptureFixture[str]) -> None:
    # A sphere of radius 0.2 two metres in front of the camera, and one behind it.
    code = main(["project", "--ellipsoid", "0,0,0,0.2,0.2,0.2", "--ellipsoid", "0,0,-4,1,1,1",
                 "--camera", "600,600,319.5,239.5,640,480",
                 "--cam-from-world", "0,0,0,1,0,0,2"])
    assert code == 0
    rows = json.loads(capsys.readouterr().out)["ellipses"]
    assert rows[0]["projected"] and rows[0]["in_image"] and not rows[0]["truncated"]
    radius = 600 * 0.2 / np.sqrt(4 - 0.04)
    np.testing.assert_allclose(rows[0]["ellipse"]["axes"], [radius, radius])
    np.testing.assert_allclose(rows[0]["ellipse"]["center"], [319.5, 239.5], atol=1e-9)
    assert rows[1] == {"index": 1, "projected": False, "in_image": False, "truncated": False}


@pytest.mark.parametrize(
    ("args", "message"),
    [(["--ellipsoid", "0,0,0,1,1"], "expected 6 or 10 numbers"),
     (["--ellipsoid", "0,0,0,1,1,-1"], "semi-axes must be > 0"),
     (["--ellipsoid", "0,0,0,1,1,1,0,0,0,3"], "unit norm"),
     (["--camera", "600,600,1,1,0,480"], "width and height"),
     (["--cam-from-world", "0,0,0,1,0,0,x"], "not a list of numbers")],
)
def test_bad_arguments_are_reported(args: list[str], message: str,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    base = {"--ellipsoid": "0,0,0,1,1,1", "--camera": "600,600,319.5,239.5,640,480",
            "--cam-from-world": "0,0,0,1,0,0,5"}
    base[args[0]] = args[1]
    argv = ["project"] + [x for kv in base.items() for x in kv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_negative_numbers_in_comma_lists(capsys: pytest.CaptureFixture[str]) -> None:
    # `--ellipsoid -0.04,...` once failed with "expected one argument"
    code = main(["project", "--ellipsoid", "-0.04,0,0,0.3,0.2,0.1", "--camera",
                 "600,600,319.5,239.5,640,480", "--cam-from-world", "0,0,0,1,-0.1,0,2"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    assert out["ellipses"][0]["projected"]


# --- hostile files (the third review), through the command line as a user runs it -------

def test_deeply_nested_json_is_an_error_not_a_traceback(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path
    nested = folder / "nested.json"
    nested.write_text("[" * 100_000 + "]" * 100_000)
    for argv in (["map", "build", "--dataset", str(nested), "--boxes", str(nested),
                  "--output", str(folder / "m.json")],
                 ["capture", "ar", "--poses", str(nested), "--output", str(folder / "d.json")]):
        assert main(argv) == 1
        err = capsys.readouterr().err
        assert "nested too deeply" in err and str(nested) in err and "Traceback" not in err


@pytest.mark.slow
def test_a_file_of_countless_bad_boxes_prints_a_bounded_error(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path
    coco = {"images": [{"id": 1, "file_name": "a.jpg", "width": 640, "height": 480}],
            "categories": [{"id": 1, "name": "mug"}],
            "annotations": [{"id": i, "image_id": 1, "category_id": 1, "bbox": [0, 0, -1, 5]}
                            for i in range(200_000)]}
    boxes = folder / "coco.json"
    boxes.write_text(json.dumps(coco))
    dataset = folder / "d.json"
    dataset.write_text(json.dumps([{"file_name": "a.jpg", "width": 640, "height": 480,
                                    "K": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
                                    "R": np.eye(3).tolist(), "t": [0, 0, 1]}]))
    assert main(["map", "build", "--dataset", str(dataset), "--boxes", str(boxes),
                 "--output", str(folder / "m.json")]) == 1
    err = capsys.readouterr().err
    assert "200000 problem(s)" in err and "and 199980 more" in err and len(err) < 5000


def test_capture_ar_refuses_what_no_capture_holds(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path
    good = {"file_name": "f/000.jpg", "width": 1920, "height": 1440,
            "intrinsics": [1400.0, 1400.0, 960.0, 720.0],
            "world_from_cam": np.eye(4).tolist()}
    cases = {"[]": "non-empty", json.dumps([{**good, "intrinsics": [1e308, 1e308, 960, 720]}]):
             "focal lengths", json.dumps([{**good, "file_name": "../../etc/x.jpg"}]):
             "inside the capture", json.dumps([{**good, "file_name": "a\u0000b.jpg"}]): "NUL",
             json.dumps([good, good]): "listed twice",
             json.dumps([{**good, "column_major": "yes"}]): "true or false"}
    for text, message in cases.items():
        poses = folder / "poses.json"
        poses.write_text(text)
        assert main(["capture", "ar", "--poses", str(poses),
                     "--output", str(folder / "d.json")]) == 1, message
        assert message in capsys.readouterr().err


def test_a_broken_labelme_file_is_named(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "labelme"
    folder.mkdir()
    (folder / "b.json").write_text("{not json")
    dataset = folder.parent / "d.json"
    dataset.write_text("[]")
    assert main(["map", "build", "--dataset", str(dataset), "--boxes", str(folder),
                 "--output", str(folder.parent / "m.json")]) == 1
    assert "b.json" in capsys.readouterr().err
