"""The README's first request, run as written (curl) against a live server.

The command is taken from the README's own ``sh`` block, so that the quick start cannot drift
from the service; the answer the README quotes (the position, the detections and inliers, the
solver) must be what the server answers, to the millimetre.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from tests.fixtures.api import ROOT, SETTINGS, running, shared_localizer

README = (ROOT / "README.md").read_text()
TRUTH = json.loads((ROOT / "examples" / "demo_frame_truth.json").read_text())


def curl_block() -> str:
    """The first ``sh`` block of the README that posts with curl."""
    blocks = re.findall(r"^```sh\n(.*?)^```", README, re.MULTILINE | re.DOTALL)
    return str(next(b for b in blocks if b.lstrip().startswith("curl")))


def quoted(name: str) -> str:
    """The README's quoted value of ``"name": ...`` after "It answers"."""
    answer = README[README.index("It answers"):]
    match = re.search(rf'"{name}": (\[[^\]]*\]|"[^"]*"|[0-9.]+)', answer)
    assert match, f"the README quotes no {name}"
    return match.group(1)


@pytest.mark.skipif(shutil.which("curl") is None, reason="curl is not installed")
def test_the_readme_request_answers_what_the_readme_says() -> None:
    with running(SETTINGS, shared_localizer()) as live:
        command = curl_block().replace("http://127.0.0.1:8000", live.rest)
        done = subprocess.run(["bash", "-c", command], cwd=ROOT, capture_output=True, text=True,
                              timeout=120)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout)
    assert out["status"] == "localized", out
    position = np.array(out["pose"]["position"])
    np.testing.assert_allclose(position, json.loads(quoted("position")), atol=1e-3)
    true_centre = re.search(r"is `(\[[^\]]*\])`", README)
    assert true_centre, "the README quotes no true camera centre"
    np.testing.assert_allclose(json.loads(true_centre.group(1)), TRUTH["position"], atol=1e-4)
    error_cm = 100 * np.linalg.norm(position - TRUTH["position"])
    stated = re.search(r"([0-9.]+) cm away", README)
    assert stated and abs(error_cm - float(stated.group(1))) < 0.1, error_cm
    quality = out["quality"]
    assert quality["num_detections"] == int(quoted("num_detections"))
    assert quality["num_inliers"] == int(quoted("num_inliers"))
    assert quality["solver"] == json.loads(quoted("solver"))
    assert abs(quality["mean_iou"] - float(quoted("mean_iou"))) < 0.002
