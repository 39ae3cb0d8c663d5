"""AR sessions of a map as a tracker reports them: requests of ``POST /v1/localize/session``.

A session frame like ARKit's and ARCore's (y up, metric) is placed at a random yaw and offset
from the map; views of the map (:func:`tooling.views.frames_of`) keep one or two objects
each, and every frame carries the tracker's exact camera pose in that session frame, in
OpenCV or OpenGL camera axes. ``python -m tooling.sessions`` writes the example of the
OpenAPI document and of docs/api.md, ``examples/localize_session_demo.json`` (a link to the
copy the server ships, ``service/api/rest/examples/``): three frames of the demo map, one
object each, the axes of ARKit.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from service.geometry.rigid import CV_FROM_GL, Quaternion, Rigid3, basis_with_last
from service.scene.scene_map import SceneMap, load_scene_map
from tooling.views import FOCAL, HEIGHT, WIDTH, Frame, frames_of

ROOT = Path(__file__).resolve().parents[1]
#: ARKit's and ARCore's session frames: y up.
SESSION_UP = (0.0, 1.0, 0.0)


@dataclass(frozen=True)
class SessionCase:
    """A session request and its truth.

    Attributes:
        request: the JSON body of ``POST /v1/localize/session``.
        views: the frames' views (their ``cam_from_world`` is the truth, OpenCV axes).
        map_from_session: the true alignment.
    """

    request: dict[str, Any]
    views: list[Frame]
    map_from_session: Rigid3


def session_from_map(scene: SceneMap, rng: np.random.Generator) -> Rigid3:
    """A y-up session frame at a random yaw about the map's up and a random offset (m)."""
    up = np.asarray(scene.up, float)
    x = basis_with_last(up)[:, 0]  # a horizontal axis of the map
    R_ms = np.column_stack([x, up, np.cross(x, up)])  # session axes in the map; y = up
    yaw = Rotation.from_rotvec(rng.uniform(-np.pi, np.pi) * np.asarray(scene.up)).as_matrix()
    return Rigid3(yaw @ R_ms, rng.normal(0, 1.0, 3)).inverse()


def _pose(rigid: Rigid3) -> dict[str, Any]:
    """``{position, orientation}`` of a pose (the REST fields)."""
    return {"position": [round(float(v), 6) for v in rigid.t],
            "orientation": {k: round(v, 8) for k, v in
                            Quaternion.from_matrix(rigid.R).as_dict().items()}}


def session_case(scene: SceneMap, seed: int, frames: int = 3, per_frame: int = 1,
                 camera_axes: str = "opengl", with_up: bool = True) -> SessionCase:
    """A session of ``frames`` views keeping ``per_frame`` objects each (exact ellipses + 1 px).

    Each frame keeps objects the session has not seen yet where it can, as a user walking
    along a shelf would.

    Args:
        scene: the map.
        seed: the views, the session frame and the noise.
        frames: how many frames.
        per_frame: objects kept a frame.
        camera_axes: ``opencv`` or ``opengl`` (ARKit's ``camera.transform``).
        with_up: send ``session_up``.
    """
    rng = np.random.default_rng(seed)
    views = frames_of(scene, frames, rng)
    s_from_m = session_from_map(scene, rng)
    camera = {"width": WIDTH, "height": HEIGHT, "fx": FOCAL, "fy": FOCAL,
              "cx": (WIDTH - 1) / 2, "cy": (HEIGHT - 1) / 2}
    out: list[dict[str, Any]] = []
    used: set[int] = set()
    for v in views:
        pose = s_from_m * v.cam_from_world.inverse()  # session_from_cam, OpenCV axes
        if camera_axes == "opengl":
            pose = Rigid3(pose.R @ CV_FROM_GL, pose.t)
        e = v.ellipses
        order = sorted(range(len(e)), key=lambda i: int(v.objects[i]) in used)  # new first
        keep = order[:per_frame]
        used.update(int(v.objects[i]) for i in keep)
        detections = [{"label": scene.label(int(v.labels[i])),
                       "ellipse": {"center": [round(float(c), 3) for c in e.center[i]],
                                   "axes": [round(float(a), 3) for a in e.axes[i]],
                                   "angle": round(float(e.angle[i]), 5)}}
                      for i in keep]
        out.append({"camera": camera, "session_from_camera": _pose(pose),
                    "detections": detections})
    request: dict[str, Any] = {"scene": scene.name, "camera_axes": camera_axes,
                               "frames": out}
    if with_up:
        request["session_up"] = list(SESSION_UP)
    return SessionCase(request, views, s_from_m.inverse())


def main(argv: list[str] | None = None) -> None:
    """Write the example session of the demo map (``--output``)."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--output", type=Path,
                        default=ROOT / "service" / "api" / "rest" / "examples" /
                        "localize_session_demo.json")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    case = session_case(load_scene_map(ROOT / "scene_maps" / "demo.json"), args.seed)
    args.output.write_text(json.dumps(case.request, indent=1) + "\n")
    sys.stdout.write(f"wrote {args.output}\n")


if __name__ == "__main__":
    main()
