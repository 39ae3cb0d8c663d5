"""The ``reloc`` command line, run in-process."""

from __future__ import annotations

import json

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
