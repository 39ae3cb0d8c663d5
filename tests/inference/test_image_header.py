"""Image sizes from headers, without decoding; a bomb is refused before it is decoded."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.rest.app import create_app
from service.api.serve import build_localizer
from service.api.settings import Settings
from service.inference.image_header import image_size
from tests.fixtures.api import ROOT, frame


@pytest.mark.parametrize("ext", [".png", ".jpg"])
@pytest.mark.parametrize(("w", "h", "channels"), [(640, 480, 3), (17, 5, 1), (3, 1000, 4)])
def test_sizes_match_what_opencv_decodes(ext: str, w: int, h: int, channels: int) -> None:
    if ext == ".jpg" and channels == 4:
        channels = 3
    image = np.random.default_rng(w).integers(0, 255, (h, w, channels), dtype=np.uint8)
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1] if w == 17 and ext == ".jpg" else []
    data = cv2.imencode(ext, image, params)[1].tobytes()
    assert image_size(data) == (w, h)


@pytest.mark.parametrize("data", [b"", b"GIF89a....", b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff",
                                  b"\xff\xd8\x00\x00\x00\x00", b"\xff\xd8\xff\xda\x00\x02"])
def test_truncated_or_other_formats_give_none(data: bytes) -> None:
    assert image_size(data) is None


def test_a_decompression_bomb_is_refused_from_its_header(
        monkeypatch: pytest.MonkeyPatch) -> None:
    big = cv2.imencode(".png", np.zeros((3000, 3000), np.uint8))[1].tobytes()
    assert len(big) < 100_000  # small on the wire, 9 Mpx once decoded
    settings = Settings(scenes_dir=ROOT / "scene_maps", max_image_pixels=1_000_000,
                        warm_up=False)
    client = TestClient(create_app(settings, build_localizer(settings)))

    def no_decoding(*_: object) -> None:
        raise AssertionError("the bomb was decoded")

    monkeypatch.setattr("service.api.images.cv2.imdecode", no_decoding)
    _, body = frame()
    body.pop("detections")
    r = client.post("/v1/localize", json={**body, "image": base64.b64encode(big).decode()})
    assert r.status_code == 413 and r.json()["code"] == "image_too_large"
    assert "3000x3000" in r.json()["detail"]
