"""The ``reloc`` command: the composition root of the service and its toolchain.

Subcommands so far:

* ``reloc project`` — project ellipsoids given on the command line into a camera and print
  the image ellipses, their boxes and visibility as JSON (the geometry core, by hand).

``reloc serve``, ``reloc map ...``, ``reloc train ...`` arrive with their parts.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np

from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids, visibility
from service.geometry.rigid import Quaternion, Rigid3


def _floats(text: str, counts: tuple[int, ...], what: str) -> list[float]:
    """Parse comma-separated numbers, requiring one of ``counts`` values."""
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{what}: not a list of numbers: {text!r}") from exc
    if len(values) not in counts:
        raise argparse.ArgumentTypeError(
            f"{what}: expected {' or '.join(map(str, counts))} numbers, got {len(values)}")
    if not np.all(np.isfinite(values)):
        raise argparse.ArgumentTypeError(f"{what}: numbers must be finite")
    return values


def _ellipsoid_arg(text: str) -> Ellipsoid:
    v = _floats(text, (6, 10), "--ellipsoid")
    try:
        q = Quaternion.from_dict(dict(zip("xyzw", v[6:], strict=True))) if len(v) == 10 else None
        return Ellipsoid(v[:3], v[3:6], np.eye(3) if q is None else q.as_matrix())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--ellipsoid: {exc}") from exc


def _camera_arg(text: str) -> CameraIntrinsics:
    fx, fy, cx, cy, w, h = _floats(text, (6,), "--camera")
    try:
        return CameraIntrinsics(int(w), int(h), fx, fy, cx, cy)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--camera: {exc}") from exc


def _pose_arg(text: str) -> Rigid3:
    v = _floats(text, (7,), "--cam-from-world")
    try:
        return Rigid3.from_quaternion(Quaternion.from_dict(dict(zip("xyzw", v[:4], strict=True))),
                                      np.array(v[4:]))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--cam-from-world: {exc}") from exc


def _project(args: argparse.Namespace) -> int:
    ellipsoids = Ellipsoid.stack(args.ellipsoid)
    camera: CameraIntrinsics = args.camera
    proj = project_ellipsoids(ellipsoids, camera.K, args.cam_from_world)
    vis = visibility(proj, camera.width, camera.height)
    rows: list[dict[str, Any]] = []
    for i in range(len(ellipsoids)):
        row: dict[str, Any] = {"index": i, "projected": bool(vis.projected[i]),
                               "in_image": bool(vis.in_image[i]),
                               "truncated": bool(vis.truncated[i])}
        if vis.projected[i]:
            e = proj.ellipses[i]
            row["ellipse"] = {"center": e.center.tolist(), "axes": e.axes.tolist(),
                              "angle": float(e.angle)}
            row["box"] = vis.box[i].tolist()
        rows.append(row)
    json.dump({"ellipses": rows}, sys.stdout, indent=2)
    sys.stdout.write("\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``reloc`` (exposed for tests and docs)."""
    try:
        pkg_version = version("reloc")
    except PackageNotFoundError:  # running from a source tree that is not installed
        pkg_version = "unknown"
    parser = argparse.ArgumentParser(
        prog="reloc", description="Object-based camera relocalization with 3D-aware ellipses.")
    parser.add_argument("--version", action="version", version=f"reloc {pkg_version}")
    sub = parser.add_subparsers(dest="command", required=True)
    project = sub.add_parser(
        "project", help="project ellipsoids into a camera and print the ellipses as JSON",
        description="Project ellipsoids (world frame, metres) through P = K [R | t] with the "
                    "given cam_from_world pose and print each outline: centre, semi-axes "
                    "a >= b, angle of the a-axis from +x towards +y in [-pi/2, pi/2), its box "
                    "[x1, y1, x2, y2] and whether it is in the image or cut by its border.")
    project.add_argument("--ellipsoid", type=_ellipsoid_arg, action="append", required=True,
                         metavar="CX,CY,CZ,A,B,C[,QX,QY,QZ,QW]",
                         help="centre, semi-axes and optional orientation quaternion (its "
                              "rotation's columns are the axes in the world); repeatable")
    project.add_argument("--camera", type=_camera_arg, required=True, metavar="FX,FY,CX,CY,W,H",
                         help="pinhole intrinsics in px and the image size")
    project.add_argument("--cam-from-world", type=_pose_arg, required=True,
                         metavar="QX,QY,QZ,QW,TX,TY,TZ",
                         help="x_cam = R x_world + t, R as a unit quaternion (scalar last)")
    project.set_defaults(func=_project)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``reloc`` console script."""
    args = build_parser().parse_args(argv)
    return int(args.func(args))


if __name__ == "__main__":
    raise SystemExit(main())
