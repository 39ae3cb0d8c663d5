"""The ``reloc`` command: the service's own subcommands, and the toolchain's added to it.

Here (what the serving image has):

* ``reloc serve`` — REST and gRPC over every scene map of a folder;
* ``reloc localize`` — send a frame to a running server and print (and draw) the answer;
* ``reloc keys new`` — a fresh API key and its keys-file line;
* ``reloc project`` — project ellipsoids given on the command line into a camera and print
  the image ellipses, their boxes and visibility as JSON (the geometry core, by hand).

Other packages add subcommands through the ``reloc.commands`` entry point: the offline
toolchain adds ``reloc map``, ``reloc capture`` and ``reloc synth`` (``tooling/cli.py``), the
training toolchain ``reloc train``, ``reloc export`` and ``reloc eval`` (``training/cli.py``).
The server never imports them; a package whose entry point cannot be imported (the serving
image has neither) simply adds nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from collections.abc import Sequence
from importlib.metadata import PackageNotFoundError, entry_points, version
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.api.access import new_key
from service.api.logs import configure as configure_logs
from service.api.serve import serve
from service.api.settings import Settings
from service.client import GrpcClient, LocalizeAnswer, RestClient, ServiceError
from service.drawing import draw_ellipses
from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids, visibility
from service.geometry.rigid import Quaternion, Rigid3
from service.help_format import Parser
from service.inference.preprocess import read_image
from service.scene.validation import read_json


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


def _serve(args: argparse.Namespace) -> int:
    overrides: dict[str, Any] = {k: v for k, v in (
        ("scenes_dir", args.scenes), ("host", args.host), ("port", args.port),
        ("grpc_port", args.grpc_port), ("api_keys_file", args.api_keys)) if v is not None}
    if args.no_rest:
        overrides["rest"] = False
    if args.no_grpc:
        overrides["grpc"] = False
    if args.watch:
        overrides["watch"] = True
    settings = Settings(**overrides)
    configure_logs(settings.log_format)
    serve(settings)
    return 0


def _keys_new(args: argparse.Namespace) -> int:
    key, line = new_key(args.name, (args.scenes or "").split(","))
    sys.stdout.write(f"key (give it to the client; it is not stored anywhere): {key}\n"
                     f"line for the keys file:\n{line}\n")
    return 0


def _localize(args: argparse.Namespace) -> int:
    frame = read_image(args.image, cv2.IMREAD_COLOR)
    fx, fy, cx, cy = _floats(args.intrinsics, (4,), "--intrinsics")
    camera = {"width": frame.shape[1], "height": frame.shape[0], "fx": fx, "fy": fy, "cx": cx,
              "cy": cy}
    detections = read_json(args.detections) if args.detections else None
    orientation = None
    if args.orientation:
        orientation = dict(zip("xyzw", _floats(args.orientation, (4,), "--orientation"),
                               strict=True))
    client: RestClient | GrpcClient = GrpcClient(args.grpc) if args.grpc else RestClient(
        args.server)
    image = Path(args.image).read_bytes()  # the predictor needs it, detections or not
    try:
        answer = client.localize(camera, detections, image, scene=args.scene,
                                 orientation=orientation,
                                 ellipse_mode="inscribed" if args.inscribed else None)
    except ServiceError as exc:
        sys.stderr.write(f"reloc: the server refused the frame: {exc}\n")
        return 1
    summary = {"status": answer.status, "failure_reason": answer.failure_reason,
               "position": answer.position, "orientation": answer.orientation,
               "quality": vars(answer.quality), "scene": answer.scene}
    if args.truth:
        summary["error"] = _error_against(answer, Path(args.truth), Path(args.image).name)
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    if args.draw:
        _draw_answer(frame, answer, Path(args.draw))
    return 0  # the server answered: whether it localized is the answer's status


def _error_against(answer: LocalizeAnswer, dataset: Path, name: str) -> dict[str, Any]:
    """The answer's camera against the pose ``dataset`` holds for the image ``name``.

    ``{"position_cm", "orientation_deg"}`` (None when not localized).

    Raises:
        ValueError: the dataset has no image of that name.
    """
    from service.geometry.rigid import rotation_angle_deg
    from service.scene.dataset import load_dataset

    posed = {im.file_name: im for im in load_dataset(dataset)}
    base = {Path(k).name: v for k, v in posed.items()}
    truth = posed.get(name) or base.get(name)
    if truth is None:
        raise ValueError(f"--truth {dataset}: no image named {name!r} in it")
    if answer.position is None or answer.orientation is None:
        return {"position_cm": None, "orientation_deg": None}
    world_from_cam = truth.cam_from_world.inverse()
    R = Quaternion.from_dict(answer.orientation).as_matrix()
    return {"position_cm": round(100 * float(np.linalg.norm(
                np.asarray(answer.position) - world_from_cam.t)), 3),
            "orientation_deg": round(rotation_angle_deg(R, world_from_cam.R), 3)}


def _draw_answer(frame: np.ndarray, answer: LocalizeAnswer, output: Path) -> None:
    """The frame with each detection's ellipse: green inliers, red outliers."""
    e = answer.ellipses
    if e:
        ellipses = Ellipse([d["ellipse"]["center"] for d in e], [d["ellipse"]["axes"] for d in e],
                           [d["ellipse"]["angle"] for d in e])
        colors = [(0, 200, 0) if d["inlier"] else (0, 0, 230) for d in e]
        draw_ellipses(frame, ellipses, [d["label"] for d in e], colors)
    if not cv2.imwrite(str(output), frame):
        raise OSError(f"could not write {output}")
    sys.stderr.write(f"wrote {output}\n")


#: The service's own subcommands: parsed without the plugins, so that ``reloc serve`` imports
#: no toolchain module (the plugins' parsers import their packages, torch included).
OWN_COMMANDS = frozenset({"project", "serve", "keys", "localize"})


def build_parser(plugins: bool = True) -> argparse.ArgumentParser:
    """The argument parser of ``reloc`` (exposed for tests and docs).

    ``plugins``: also the subcommands of the ``reloc.commands`` entry point.
    """
    try:
        pkg_version = version("reloc")
    except PackageNotFoundError:  # running from a source tree that is not installed
        pkg_version = "unknown"
    parser = Parser(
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
    srv = sub.add_parser("serve", help="serve REST and gRPC (settings also from RELOC_* env)")
    srv.add_argument("--scenes", type=Path, help="folder of scene maps (default: scene_maps/)")
    srv.add_argument("--host", help="bind address (default 127.0.0.1)")
    srv.add_argument("--port", type=int, help="REST port (default 8000)")
    srv.add_argument("--grpc-port", type=int, help="gRPC port (default 50051)")
    srv.add_argument("--no-rest", action="store_true", help="do not serve REST")
    srv.add_argument("--no-grpc", action="store_true", help="do not serve gRPC")
    srv.add_argument("--watch", action="store_true",
                     help="reload maps, models and keys when their files change (also: kill "
                          "-HUP)")
    srv.add_argument("--api-keys", type=Path, metavar="FILE",
                     help="require API keys: NAME:SHA256HEX[:scene,...] lines (reloc keys new)")
    srv.set_defaults(func=_serve)
    keys = sub.add_parser("keys", help="API keys for reloc serve --api-keys")
    keys_cmds = keys.add_subparsers(dest="keys_command", required=True)
    new = keys_cmds.add_parser("new", help="print a fresh random key and its keys-file line")
    new.add_argument("name", help="who the key is for (letters, digits, _.@-)")
    new.add_argument("--scenes", help="comma-separated scenes the key may use (default: all)")
    new.set_defaults(func=_keys_new)
    loc = sub.add_parser("localize", help="send a frame to a running server, print the pose")
    loc.add_argument("image", type=Path, help="the frame (JPEG or PNG); its size is the camera's")
    loc.add_argument("--intrinsics", required=True, metavar="FX,FY,CX,CY", help="px")
    loc.add_argument("--scene", help="scene name (optional when the server has one)")
    loc.add_argument("--detections", help="JSON list of {label, box?, ellipse?, score?}: your "
                     "own detector's, sent with the image (the server then skips its detector; "
                     "boxes still get the predicted ellipses, which need the image)")
    loc.add_argument("--inscribed", action="store_true",
                     help="ellipse_mode inscribed: the axis-aligned ellipse of each box")
    loc.add_argument("--orientation", metavar="QX,QY,QZ,QW", help="world_from_cam prior")
    loc.add_argument("--server", default="http://127.0.0.1:8000", help="REST base URL")
    loc.add_argument("--grpc", metavar="HOST:PORT", help="use gRPC at this target instead")
    loc.add_argument("--draw", help="save the frame with the answer's ellipses (PNG)")
    loc.add_argument("--truth", metavar="DATASET", help="a posed dataset holding this image "
                     "(by file name): also print the answer's error against its pose")
    loc.set_defaults(func=_localize)
    if plugins:
        _add_plugin_commands(sub)
    return parser


def _add_plugin_commands(sub: Any) -> None:
    """Subcommands registered by other packages under the ``reloc.commands`` entry point."""
    for ep in entry_points(group="reloc.commands"):
        try:
            register = ep.load()
        except ImportError as exc:  # that package is not installed here
            logging.getLogger(__name__).debug("reloc.commands %s unavailable: %s", ep.name, exc)
            continue
        register(sub)


#: Exit statuses: a usage error (argparse's own) and bad data (files, values, a failed build).
USAGE_ERROR, DATA_ERROR = 2, 1


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``reloc`` console script.

    Exit status 0 on success, 1 (:data:`DATA_ERROR`) for bad input files or values, with a
    message on stderr and no traceback, and 2 (:data:`USAGE_ERROR`, argparse's) for a
    command line that does not parse.
    """
    argv = _negative_values(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    args = build_parser(plugins=command not in OWN_COMMANDS).parse_args(argv)
    try:
        return int(args.func(args))
    except FileNotFoundError as exc:
        sys.stderr.write(f"reloc: error: {exc.filename}: no such file or folder\n")
        return DATA_ERROR
    except (ValueError, OSError, argparse.ArgumentTypeError) as exc:  # DocumentError too
        sys.stderr.write(f"reloc: error: {exc}\n")
        return DATA_ERROR
    except ImportError as exc:  # an optional extra that this command needs
        sys.stderr.write(f"reloc: error: {exc}: this command needs an optional extra "
                         "(pip install -e '.[train]', '.[synth]' or '.[sfm]')\n")
        return USAGE_ERROR


_NUMBER_LIST = re.compile(r"^-\d*\.?\d+(e[-+]?\d+)?(,[-+]?[\d.e+-]*)*$", re.IGNORECASE)


def _negative_values(argv: Sequence[str]) -> list[str]:
    """``--opt -0.04,0,1`` as ``--opt=-0.04,0,1``.

    Argparse takes a value that starts with a minus sign and holds commas for an option.
    """
    out: list[str] = []
    for arg in argv:
        if out and out[-1].startswith("--") and "=" not in out[-1] and _NUMBER_LIST.match(arg):
            out[-1] = f"{out[-1]}={arg}"
        else:
            out.append(arg)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
