"""Plain photos to a map (``reloc capture sfm``) and COLMAP models (``reloc capture colmap``).

The photos are rendered views of a synthetic tabletop (textured board, room and objects, so
SIFT finds features); their true poses are known, and pycolmap — COLMAP itself, not code
written here — recovers them. The dataset it gives becomes a map (``reloc map build`` on the
boxes a person would draw) and held-out photos then localize through the REST service.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.rest.app import create_app
from service.api.serve import build_localizer
from service.api.settings import Settings
from service.cli import main
from service.geometry.rigid import Rigid3, rotation_angle_deg
from service.scene.dataset import PosedImage, load_dataset
from tooling.mapping.build import build_scene_map
from tooling.mapping.formats import load_boxes

pytestmark = pytest.mark.slow  # the full suite's; make check leaves it out

pytest.importorskip("pycolmap")
pytest.importorskip("moderngl")

HELD_OUT = 4  # the last views are only localized, never used for the map


def similarity(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """``b ≈ s R a + t`` (Umeyama) for points (N, 3): returns s, R, t."""
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    U, S, Vt = np.linalg.svd((b - mb).T @ (a - ma))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    s = float(np.sum(S * np.diag(D)) / np.sum((a - ma) ** 2))
    return s, R, mb - s * R @ ma


def centres(images: list[PosedImage]) -> np.ndarray:
    """Camera centres (N, 3)."""
    return np.stack([im.cam_from_world.origin_of_b_in_a for im in images])


@pytest.fixture(scope="module")
def capture(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A rendered tabletop, its photos alone in a folder, and boxes of the mapping views."""
    from tooling.synth import tabletop
    from tooling.synth.world import RenderOptions, generate

    root = tmp_path_factory.mktemp("sfm")
    options = tabletop.TabletopOptions(num_views=22, num_objects=5, seed=3)
    truth = generate(tabletop.build_world(options), tabletop.views(options),
                     RenderOptions(640, 480, 580.0, seed=3), root / "render", progress=False)
    photos = root / "photos"
    photos.mkdir()
    for image in sorted((root / "render" / "images").iterdir()):
        shutil.copy(image, photos / image.name)  # plain photos: no poses anywhere
    boxes = root / "boxes.json"
    assert main(["synth", "boxes", "--dataset", str(truth), "--output", str(boxes),
                 "--views-per-object", "5", "--seed", "1"]) == 0
    names = sorted(p.name for p in photos.iterdir())
    held = set(names[-HELD_OUT:])
    kept = [b for b in json.loads(boxes.read_text()) if Path(b["file_name"]).name not in held]
    boxes.write_text(json.dumps(kept))
    return {"root": root, "truth": truth, "photos": photos, "boxes": boxes}


def _object_size(capture: dict[str, Path], object_id: int) -> float:
    """The length a person would measure: object's map-ellipsoid diameter on the true poses."""
    truth = load_dataset(capture["truth"])
    boxes = [b for b in load_boxes(capture["boxes"], [im.file_name for im in truth])
             if b.object_id == object_id]
    scene, _, _ = build_scene_map(truth, boxes, "truth")
    return 2 * float(scene.ellipsoids.axes[0].max())


def test_photos_become_a_metric_z_up_dataset_and_a_map_that_localizes(
        capture: dict[str, Path]) -> None:
    root = capture["root"]
    size = _object_size(capture, 0)
    dataset, report = root / "sfm.json", root / "sfm_report.json"
    assert main(["capture", "sfm", "--images", str(capture["photos"]), "--output",
                 str(dataset), "--focal", "580", "--boxes", str(capture["boxes"]),
                 "--scale-object", f"0:{size:.6f}", "--report", str(report)]) == 0
    doc = json.loads(report.read_text())
    assert doc["registered"] == doc["images"] == 22 and doc["unregistered"] == []
    assert doc["mean_reprojection_error_px"] < 1.0 and doc["scale"].startswith("object 0")
    truth = {Path(im.file_name).name: im for im in load_dataset(capture["truth"])}
    images = load_dataset(dataset)
    ours = centres(images)
    true = centres([truth[Path(im.file_name).name] for im in images])
    s, R, t = similarity(ours, true)
    residual = np.linalg.norm(s * ours @ R.T + t - true, axis=1)
    assert np.median(residual) < 0.003 and residual.max() < 0.01  # m, cameras ~0.75 m away
    assert abs(s - 1) < 0.02  # metric from one object's size
    assert np.degrees(np.arccos(R[2, 2])) < 3.0  # z is up, as in the true world (yaw free)
    for im in images:
        ref = truth[Path(im.file_name).name]
        assert rotation_angle_deg(im.cam_from_world.R @ R.T, ref.cam_from_world.R) < 0.5
        np.testing.assert_allclose(im.camera.K, ref.camera.K, atol=1e-9)  # --focal, centre

    scenes = root / "scenes"
    scenes.mkdir()
    assert main(["map", "build", "--dataset", str(dataset), "--boxes", str(capture["boxes"]),
                 "--output", str(scenes / "photos.json")]) == 0
    settings = Settings(scenes_dir=scenes)
    client = TestClient(create_app(settings, build_localizer(settings)))
    errors = []
    labels = json.loads((root / "render" / "world.json").read_text())["category_id_to_label"]
    for im in [truth[n] for n in sorted(truth)[-HELD_OUT:]]:
        boxes = [{"label": labels[str(a.category_id)], "box": list(a.bbox)}
                 for a in im.annotations if a.extra.get("mask_pixels", 0) > 400]
        c = im.camera
        body = {"camera": {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy,
                           "cx": c.cx, "cy": c.cy}, "detections": boxes,
                "ellipse_mode": "inscribed"}
        out = client.post("/v1/localize", json=body).json()
        assert out["status"] == "localized", out["failure_reason"]
        found = s * R @ np.array(out["pose"]["position"]) + t
        errors.append(float(np.linalg.norm(found - im.cam_from_world.origin_of_b_in_a)))
    print(f"SfM camera centres: median {1e3 * np.median(residual):.2f} mm, max "
          f"{1e3 * residual.max():.2f} mm after a similarity; scale {s:.4f}; up off by "
          f"{np.degrees(np.arccos(R[2, 2])):.2f}°; held-out frames localized (inscribed): "
          f"{[round(100 * e, 2) for e in errors]} cm")
    assert np.median(errors) < 0.05, errors  # inscribed ellipses, a map from 5 boxes each


def test_a_colmap_text_model_imports_with_colmap_pixel_centres(tmp_path: Path) -> None:
    """A model written in COLMAP's documented text format, read by pycolmap, converted."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(4)
    model = tmp_path / "model"
    model.mkdir()
    fx, fy, cx, cy = 600.0, 610.0, 319.5, 239.5  # ours (pixel centres at 0)
    (model / "cameras.txt").write_text(f"1 PINHOLE 640 480 {fx} {fy} {cx + 0.5} {cy + 0.5}\n")
    poses, lines = [], []
    for i in range(6):
        R = Rotation.from_euler("xyz", [rng.uniform(-100, -80), 0, 60 * i],
                                degrees=True).as_matrix()
        centre = np.array([np.sin(np.radians(60 * i)), -np.cos(np.radians(60 * i)), 0.5])
        pose = Rigid3(R, -R @ centre)
        poses.append(pose)
        w, x, y, z = np.roll(Rotation.from_matrix(R).as_quat(), 1)
        lines += [f"{i + 1} {w} {x} {y} {z} {' '.join(map(str, pose.t))} 1 img{i}.jpg", ""]
    (model / "images.txt").write_text("\n".join(lines) + "\n")
    points = rng.normal(size=(20, 3)) * 0.2
    (model / "points3D.txt").write_text("".join(
        f"{k + 1} {p[0]} {p[1]} {p[2]} 128 128 128 0.5\n" for k, p in enumerate(points)))
    out = tmp_path / "dataset.json"
    assert main(["capture", "colmap", "--model", str(model), "--images", str(tmp_path),
                 "--output", str(out), "--scale-distance", "img0.jpg,img3.jpg:4.0"]) == 0
    images = load_dataset(out)
    assert [im.file_name for im in images] == [f"img{i}.jpg" for i in range(6)]
    assert images[0].camera.K.tolist() == [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
    s, R, _ = similarity(centres(images), np.stack([p.origin_of_b_in_a for p in poses]))
    assert abs(s - 0.5) < 1e-9  # the two centres were 2 apart, now 4
    for im, pose in zip(images, poses, strict=True):
        assert rotation_angle_deg(im.cam_from_world.R @ R.T, pose.R) < 1e-4
    assert main(["capture", "colmap", "--model", str(tmp_path / "none"), "--images",
                 str(tmp_path), "--output", str(out)]) == 1


def test_the_flags_are_checked_before_colmap_runs(capture: dict[str, Path],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import time

    out = capture["root"] / "never.json"
    for extra, message in ((["--scale-object", "ball:0.111", "--boxes", str(capture["boxes"])],
                            "ID:METRES"),
                           (["--scale-object", "0:0.1"], "needs --boxes"),
                           (["--scale-distance", "a.jpg,b.jpg:1"], "not among the photos"),
                           (["--boxes", str(capture["root"] / "nowhere.json")],
                            "no such file")):
        start = time.perf_counter()
        assert main(["capture", "sfm", "--images", str(capture["photos"]), "--output",
                     str(out), *extra]) == 1
        assert time.perf_counter() - start < 5  # COLMAP never started
        assert message in capsys.readouterr().err
    assert not out.exists()


def test_an_unverifiable_reconstruction_is_refused_and_kept(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Rendered tabletop views COLMAP cannot pose reliably (seed 0: too little texture,
    repeated floor): refused, with the unscaled poses and the report kept."""
    from tooling.synth import tabletop
    from tooling.synth.world import RenderOptions, generate

    options = tabletop.TabletopOptions(num_views=22, seed=0)
    truth = generate(tabletop.build_world(options), tabletop.views(options),
                     RenderOptions(640, 480, 580.0, seed=0), tmp_path / "render",
                     progress=False)
    boxes = tmp_path / "boxes.json"
    assert main(["synth", "boxes", "--dataset", str(truth), "--output", str(boxes),
                 "--views-per-object", "5", "--seed", "1"]) == 0
    out = tmp_path / "d.json"
    code = main(["capture", "sfm", "--images", str(tmp_path / "render" / "images"),
                 "--output", str(out), "--boxes", str(boxes)])
    assert code == 1 and "could not be verified" in capsys.readouterr().err
    assert not out.exists() and (tmp_path / "d.unscaled.json").exists()
    report = json.loads((tmp_path / "d.report.json").read_text())
    assert report["verified"] is False and report["refused_because"]
