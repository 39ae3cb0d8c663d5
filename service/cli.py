"""The ``reloc`` command: the composition root of the service and its toolchain.

Subcommands so far:

* ``reloc project`` — project ellipsoids given on the command line into a camera and print
  the image ellipses, their boxes and visibility as JSON (the geometry core, by hand);
* ``reloc map build`` — a scene map from box annotations in >= 3 posed views;
* ``reloc map annotate`` — ground-truth ellipses and boxes for every image of a dataset;
* ``reloc map show`` — a PNG of a map (and its outlines over one image);
* ``reloc map update`` — objects that moved, rebuilt from the scene's own predictor;
* ``reloc serve`` — REST and gRPC over every scene map of a folder;
* ``reloc localize`` — send a frame to a running server and print (and draw) the answer;
* ``reloc capture ar|sfm|colmap`` — a posed-image dataset from AR poses, from plain photos
  (structure from motion, pycolmap) or from an existing COLMAP model;
* ``reloc synth tabletop|room`` — render a synthetic posed dataset with ground truth;
  ``reloc synth boxes`` — the boxes a person would draw in it, for ``reloc map build``.

Other installed packages add subcommands through the ``reloc.commands`` entry point: the
training toolchain adds ``reloc train predictor|detector|demo``, ``reloc export`` and
``reloc eval`` (``training/cli.py``). The server never imports them; a package whose
entry point cannot be imported (e.g. the serving image, which has no training code) simply
adds nothing.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import sys
from collections.abc import Sequence
from dataclasses import replace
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
from service.geometry.camera import CameraIntrinsics
from service.geometry.ellipse import Ellipse
from service.geometry.ellipsoid import Ellipsoid, project_ellipsoids, visibility
from service.geometry.rigid import Quaternion, Rigid3
from service.help_format import Parser, deprecated
from service.mapping import build as map_build
from service.mapping.annotate import annotate_dataset
from service.mapping.build import BuildOptions, build_scene_map
from service.mapping.formats import load_boxes
from service.mapping.show import draw_ellipses, show_map
from service.scene.ar_poses import load_ar_poses
from service.scene.dataset import load_dataset, save_dataset
from service.scene.scene_map import load_scene_map, save_scene_map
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


def _map_build(args: argparse.Namespace) -> int:
    images = load_dataset(args.dataset)
    boxes = load_boxes(args.boxes, [im.file_name for im in images])
    scene, reports, skipped = build_scene_map(
        images, boxes, args.name or Path(args.output).stem,
        BuildOptions(refine=not args.no_refine, skip_bad=args.skip_bad,
                     border_tolerance_px=args.border_tolerance, support=not args.no_support,
                     support_margin_m=args.support_margin))
    save_scene_map(scene, args.output)
    fixed: list[dict[str, Any]] = [
        {"file_name": im.file_name, "max_change": float(f"{im.rotation_fix:.3g}")}
        for im in images if im.rotation_fix > 0]
    support = map_build.infer_support(scene, map_build.mapping_images(scene, images, boxes),
                                      args.support_margin)
    doc = {"map": str(args.output), "objects": [r.as_dict() for r in reports],
           "skipped": skipped, "reorthonormalized": fixed, "support": support.as_dict()}
    for problem in skipped:
        sys.stderr.write(f"skipped: {problem}\n")
    if fixed:
        worst = max(float(f["max_change"]) for f in fixed)
        sys.stderr.write(f"{len(fixed)} rotations re-orthonormalised (entries moved by at most "
                         f"{worst:.2g})\n")
    if args.report:
        Path(args.report).write_text(json.dumps(doc, indent=2) + "\n")
    for r in reports:
        held = ("" if r.held_out_box_iou is None else
                f"; held-out views {np.mean(r.held_out_box_iou):.4f}")
        sys.stderr.write(f"object {r.object_id} ({r.label}): {len(r.views)} views, {r.fit}, "
                         f"mean box IoU {np.mean(r.box_iou):.4f} (closed form "
                         f"{np.mean(r.closed_form_box_iou):.4f}){held}\n")
    sys.stderr.write(("no floor recorded (--no-support)\n" if args.no_support
                      else _support_line(support)) + f"wrote {args.output}\n")
    return 0


def _support_line(support: map_build.Support) -> str:
    """What the build inferred of the side the objects were seen from (one line)."""
    low, high = support.camera_heights
    if support.side == "above":
        return (f"cameras {low:.2f}-{high:.2f} m above the objects' bottom at "
                f"{support.object_bottom:.2f} m: floor {support.floor} m (a pose below it, "
                "where a planar layout looks like its mirror image, is refused)\n")
    if support.side == "below":
        return (f"cameras {low:.2f}-{high:.2f} m, below the objects' top at "
                f"{support.object_top:.2f} m: ceiling {support.ceiling} m\n")
    return ("the mapping cameras stood on both sides of the objects: no floor recorded "
            "(mirror-image poses from below cannot be refused)\n")


def _map_annotate(args: argparse.Namespace) -> int:
    scene = load_scene_map(args.map)
    images = annotate_dataset(scene, load_dataset(args.dataset), keep_hidden=args.keep_hidden)
    save_dataset(images, args.output)
    total = sum(len(im.annotations) for im in images)
    sys.stderr.write(f"wrote {args.output}: {len(images)} images, {total} annotations\n")
    return 0


def _map_update(args: argparse.Namespace) -> int:
    from service.mapping.update import update_objects
    from service.pipeline.models import load_scene_models

    try:
        ids = [int(v) for v in args.objects.split(",") if v.strip()]
    except ValueError as exc:
        raise ValueError(f"--objects must be ID,ID,... got {args.objects!r}") from exc
    scene = load_scene_map(args.map)
    updated, moved = update_objects(scene, load_scene_models(scene, 0),
                                    load_dataset(args.dataset), ids)
    save_scene_map(updated, args.output)
    if args.report:
        Path(args.report).write_text(json.dumps({"map": str(args.output), "objects": [
            m.as_dict() for m in moved]}, indent=2) + "\n")
    for m in moved:
        sys.stderr.write(f"object {m.object_id} ({m.label}): {len(m.views)} views, moved "
                         f"{100 * m.moved_m:.1f} cm, axes x{m.axes_ratio[0]:.2f} "
                         f"x{m.axes_ratio[1]:.2f} x{m.axes_ratio[2]:.2f} of the old ones\n")
    sys.stderr.write(f"wrote {args.output}\n")
    return 0


def _map_show(args: argparse.Namespace) -> int:
    scene = load_scene_map(args.map)
    images = load_dataset(args.dataset) if args.dataset else []
    overlay = None
    if args.image:
        if not args.dataset:
            raise ValueError("--image needs --dataset (its pose and camera come from there)")
        matches = [im for im in images if args.image in (im.file_name, Path(im.file_name).name)]
        if len(matches) != 1:
            how = "not" if not matches else "more than once"
            raise ValueError(f"--image {args.image!r}: {how} a file name (or base name) of "
                             "the dataset")
        overlay = matches[0]
    out = show_map(scene, args.output, images, overlay)
    sys.stderr.write(f"wrote {out}\n")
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


def _capture_ar(args: argparse.Namespace) -> int:
    images = load_ar_poses(args.poses)
    save_dataset(images, args.output)
    sys.stderr.write(f"wrote {args.output}: {len(images)} posed images (OpenCV axes, z-up "
                     "world)\n")
    return 0


def _capture_sfm(args: argparse.Namespace) -> int:
    # Imported here: the "sfm" extra (pycolmap).
    from service.mapping.sfm import (
        Scaling,
        SfmOptions,
        SfmRefused,
        capture_sfm,
        image_names,
        import_colmap,
    )

    folder = Path(args.images)
    if not folder.is_dir():
        raise ValueError(f"--images {folder}: not a folder")
    output = Path(args.output)
    unscaled_path = output.with_name(output.stem + ".unscaled.json")
    report_path = Path(args.report) if args.report else output.with_name(
        output.stem + ".report.json")
    # the flags are checked before COLMAP runs (against the photos, for capture sfm)
    photos = image_names(folder) if args.capture_command == "sfm" else None
    scaling = Scaling.parse(Path(args.boxes) if args.boxes else None, args.scale_object,
                            args.scale_distance, photos)

    def say(text: str) -> None:
        if not args.quiet:
            sys.stderr.write(f"[sfm] {text}\n")

    try:
        if args.capture_command == "colmap":
            unscaled, images, report = import_colmap(Path(args.model), folder, scaling)
        else:
            unscaled, images, report = capture_sfm(folder, SfmOptions(args.focal,
                                                                      seed=args.seed),
                                                   scaling, say)
    except SfmRefused as exc:
        save_dataset(exc.images, unscaled_path)
        report_path.write_text(json.dumps({"dataset": None, "unscaled": str(unscaled_path),
                                           **exc.report.as_dict()}, indent=2) + "\n")
        sys.stderr.write(f"wrote {unscaled_path} and {report_path} (not verified)\n")
        raise
    save_dataset(unscaled, unscaled_path)
    save_dataset(images, output)
    doc = {"dataset": str(output), "unscaled": str(unscaled_path), **report.as_dict()}
    report_path.write_text(json.dumps(doc, indent=2) + "\n")
    for note in report.notes:
        sys.stderr.write(f"note: {note}\n")
    sys.stderr.write(f"wrote {output}: {report.registered} of {report.images} images "
                     f"registered, {report.points} points, reprojection error "
                     f"{report.mean_reprojection_error_px:.2f} px, scale: {report.scale}, "
                     f"verified: {'yes' if report.verified else 'no'} (report {report_path})\n")
    return 0


def _keys_new(args: argparse.Namespace) -> int:
    key, line = new_key(args.name, (args.scenes or "").split(","))
    sys.stdout.write(f"key (give it to the client; it is not stored anywhere): {key}\n"
                     f"line for the keys file:\n{line}\n")
    return 0


def _localize(args: argparse.Namespace) -> int:
    frame = cv2.imread(str(args.image), cv2.IMREAD_COLOR)
    if frame is None:
        raise ValueError(f"cannot read image {args.image}")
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
    json.dump(summary, sys.stdout, indent=2)
    sys.stdout.write("\n")
    if args.draw:
        _draw_answer(frame, answer, Path(args.draw))
    return 0  # the server answered: whether it localized is the answer's status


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


def _synth(args: argparse.Namespace) -> int:
    # Imported here: the "synth" extra (moderngl, trimesh, pybullet, scikit-image).
    from service.synth import room, tabletop
    from service.synth.world import RenderOptions, generate

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError as exc:
        raise ValueError(f"--size must be WxH, got {args.size!r}") from exc
    render = RenderOptions(width, height, args.focal, args.depth, args.workers, args.seed)
    if args.world == "tabletop":
        t_opts = tabletop.TabletopOptions(args.views, args.objects, sequence=args.sequence,
                                          seed=args.seed)
        world, cameras = tabletop.build_world(t_opts), tabletop.views(t_opts)
    else:
        r_opts = room.RoomOptions(args.views, args.objects, args.capture, seed=args.seed)
        world = room.build_world(r_opts)
        cameras = room.views(world, r_opts)
    out = generate(world, cameras, render, Path(args.output), progress=not args.quiet)
    sys.stderr.write(f"wrote {out}\n")
    return 0


def _synth_measure(args: argparse.Namespace) -> int:
    images = load_dataset(args.dataset)
    boxes = [b for b in load_boxes(args.boxes, [im.file_name for im in images])
             if b.object_id == args.object]
    if not boxes:
        raise ValueError(f"--object {args.object}: no boxes of it in {args.boxes}")
    scene, _, _ = build_scene_map(images, boxes, "measure", BuildOptions(support=False))
    sys.stdout.write(f"{2 * float(scene.ellipsoids.axes[0].max()):.4f}\n")
    return 0


def _synth_boxes(args: argparse.Namespace) -> int:
    from service.synth.boxes import BoxOptions, pick_boxes

    boxes = pick_boxes(Path(args.dataset), BoxOptions(args.views_per_object, args.min_visible,
                                                      jitter_px=args.jitter, seed=args.seed))
    Path(args.output).write_text(json.dumps(boxes, indent=1) + "\n")
    per_object: dict[int, int] = {}
    for b in boxes:
        per_object[b["object_id"]] = per_object.get(b["object_id"], 0) + 1
    sys.stderr.write(f"wrote {args.output}: {len(boxes)} boxes, views per object "
                     f"{dict(sorted(per_object.items()))}\n")
    return 0


def _add_map_commands(sub: Any) -> None:
    maps = sub.add_parser("map", help="build, annotate and look at scene maps")
    cmds = maps.add_subparsers(dest="map_command", required=True)
    build = cmds.add_parser("build", help="build a scene map from boxed, posed images",
                            description=map_build.__doc__,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    build.add_argument("--dataset", required=True, help="posed-image dataset JSON")
    build.add_argument("--boxes", required=True,
                       help="box annotations: the project's JSON list, a COCO JSON file "
                            "(CVAT, Label Studio, FiftyOne) or a folder of LabelMe files")
    build.add_argument("--output", required=True, help="scene map to write")
    build.add_argument("--name", help="scene name (default: the output file's stem)")
    build.add_argument("--support-margin", type=float, default=0.05, metavar="M",
                       help="the floor (or ceiling) inferred from the mapping cameras lies "
                            "this far past the objects (m)")
    build.add_argument("--no-support", action="store_true",
                       help="record no floor or ceiling (cameras may stand on any side)")
    build.add_argument("--report", help="also write the per-object report (JSON) here")
    build.add_argument("--no-refine", action="store_true",
                       help="keep Rubino's closed form, skip the box refinement")
    build.add_argument("--skip-bad", action="store_true",
                       help="build the objects that can be built; report the others")
    build.add_argument("--border-tolerance", type=float, default=1.0, metavar="PX",
                       help="box sides this close to the image border (or past it) are "
                            "truncated: clipped, and only a lower bound on the extent")
    build.set_defaults(func=_map_build)
    annotate = cmds.add_parser("annotate", help="reproject a map into every image of a dataset")
    annotate.add_argument("--map", required=True, help="scene map JSON")
    annotate.add_argument("--dataset", required=True, help="posed-image dataset JSON")
    annotate.add_argument("--output", required=True, help="annotated dataset to write")
    annotate.add_argument("--keep-hidden", action="store_true",
                          help="also list objects behind the camera (flagged, no ellipse)")
    annotate.set_defaults(func=_map_annotate)
    show = cmds.add_parser("show", help="draw a map (and its outlines over an image) to PNG")
    show.add_argument("--map", required=True, help="scene map JSON")
    show.add_argument("--output", required=True, help="PNG to write")
    show.add_argument("--dataset", help="dataset whose cameras are drawn")
    show.add_argument("--image", help="file_name of a dataset image to overlay")
    show.set_defaults(func=_map_show)
    update = cmds.add_parser(
        "update", help="re-estimate moved objects from the scene's own models (no retraining)",
        description="Detect the moved objects in a few posed frames, predict their ellipses "
                    "with the scene's 3D-aware predictor and rebuild their ellipsoids with "
                    "Rubino's closed form; write the map with them (the others unchanged).")
    update.add_argument("--map", required=True, help="scene map JSON (with its models)")
    update.add_argument("--dataset", required=True, help="posed frames of the new layout")
    update.add_argument("--objects", required=True, help="moved object ids: ID,ID,...")
    update.add_argument("--output", required=True, help="the updated scene map to write "
                        "(over --map: the service reloads it with --watch or SIGHUP)")
    update.add_argument("--report", help="also write the per-object report (JSON) here")
    update.set_defaults(func=_map_update)
    attach = cmds.add_parser(
        "attach", help="name a map's models (and its floor) so that reloc serve uses them",
        description="Write the scene map with the detector and predictor it serves with "
                    "(paths relative to the written map) and, if given, its floor or ceiling: "
                    "what a scene folder needs, without editing JSON by hand.")
    attach.add_argument("--map", required=True, help="scene map JSON")
    attach.add_argument("--detector", help="the detector's model.onnx (reloc train detector)")
    attach.add_argument("--predictor", help="the predictor's model.onnx (reloc train "
                        "predictor)")
    attach.add_argument("--floor", type=float, help="height along up no camera is below (m)")
    attach.add_argument("--ceiling", type=float, help="height along up no camera is above (m)")
    attach.add_argument("--output", help="the map to write (default: over --map)")
    attach.set_defaults(func=_map_attach)


def _map_attach(args: argparse.Namespace) -> int:
    from service.pipeline.models import load_scene_models

    scene = load_scene_map(args.map)
    models = dict(scene.models)
    for kind in ("detector", "predictor"):
        path = getattr(args, kind)
        if path is not None:
            if not Path(path).is_file():
                raise ValueError(f"--{kind} {path}: no such file")
            models[kind] = Path(path).resolve()
    scene = replace(scene, models=models,
                    floor=scene.floor if args.floor is None else args.floor,
                    ceiling=scene.ceiling if args.ceiling is None else args.ceiling)
    load_scene_models(scene, 1)  # what reloc serve will load: the labels and heads fit
    out = save_scene_map(scene, args.output or args.map)
    sys.stderr.write(f"wrote {out}: models {', '.join(sorted(models)) or 'none'}, floor "
                     f"{scene.floor}, ceiling {scene.ceiling}\n")
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``reloc`` (exposed for tests and docs)."""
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
    _add_map_commands(sub)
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
    capture = sub.add_parser("capture", help="posed-image datasets from captures")
    capture_cmds = capture.add_subparsers(dest="capture_command", required=True)
    ar = capture_cmds.add_parser(
        "ar", help="ARKit/ARCore poses (OpenGL world_from_cam, y-up world) to a dataset",
        description="Convert a JSON list of {file_name, width, height, intrinsics [fx, fy, "
                    "cx, cy] or K, world_from_cam 4x4 [, column_major]} from an AR session "
                    "into a posed-image dataset: OpenCV camera axes, z-up world.")
    ar.add_argument("--poses", required=True, help="the AR pose list (JSON)")
    ar.add_argument("--output", required=True, help="the dataset to write")
    ar.set_defaults(func=_capture_ar)
    sfm = capture_cmds.add_parser(
        "sfm", help="structure from motion (pycolmap) over a folder of photos",
        description="Run COLMAP (pycolmap: SIFT, exhaustive matching, incremental mapping) "
                    "on a folder of photos and write the registered ones as a posed-image "
                    "dataset: z-up world (from the cameras' horizontal x axes), origin at "
                    "the sparse points' median, metric when a scale is given. The poses are "
                    "checked before they are written: two seeds must agree, and with --boxes "
                    "every box must be reproduced; exit 1 when they cannot be verified.")
    sfm.add_argument("--images", required=True, help="folder of JPEG/PNG photos")
    sfm.add_argument("--focal", type=float, help="known focal length (px), principal point at "
                     "the centre, held fixed; default: COLMAP estimates the camera")
    sfm.add_argument("--seed", type=int, default=0, help="COLMAP's random seed")
    colmap = capture_cmds.add_parser(
        "colmap", help="an existing COLMAP sparse model to a posed-image dataset",
        description="Convert a COLMAP sparse model (cameras/images/points3D, .bin or .txt) "
                    "with the same frame rules as reloc capture sfm.")
    colmap.add_argument("--model", required=True, help="the sparse model folder")
    colmap.add_argument("--images", required=True, help="the folder of its images")
    for p in (sfm, colmap):
        p.add_argument("--output", required=True, help="the dataset to write")
        p.add_argument("--scale-object", metavar="ID:METRES",
                       help="metric scale: object ID's longest dimension (needs --boxes)")
        p.add_argument("--boxes", help="box annotations (any reloc map build format; file "
                       "names relative to --images): they verify the poses (a photo whose "
                       "boxes disagree is left out) and scale them with --scale-object")
        p.add_argument("--scale-distance", metavar="A,B:METRES",
                       help="metric scale: the distance between the cameras of images A and B")
        p.add_argument("--report", help="the reconstruction report (JSON; default: "
                       "OUTPUT.report.json); the unscaled poses go to OUTPUT.unscaled.json")
        p.add_argument("--quiet", action="store_true", help="no progress lines")
        p.set_defaults(func=_capture_sfm)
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
    loc.set_defaults(func=_localize)
    synth = sub.add_parser("synth", help="render synthetic posed datasets with ground truth")
    worlds = synth.add_subparsers(dest="world", required=True)
    table = worlds.add_parser("tabletop", help="5-8 objects on a board, hemisphere cameras")
    table.add_argument("--sequence", action="store_true",
                       help="a smooth orbit instead of independent views")
    rm = worlds.add_parser("room", help="8-12 objects on furniture, hand-held trajectory")
    rm.add_argument("--capture", choices=("near", "far"), default="near",
                    help="camera 0.5-1.5 m (near) or 2-4 m (far) from the aimed objects")
    bx = worlds.add_parser("boxes", help="box annotations of well-seen views, for map build")
    bx.add_argument("--dataset", required=True, help="dataset.json written by reloc synth")
    bx.add_argument("--output", required=True, help="box annotations JSON to write")
    bx.add_argument("--views-per-object", type=int, default=4, help="boxes per object")
    bx.add_argument("--min-visible", type=float, default=0.9,
                    help="mask / silhouette area, relative to the object's best view")
    bx.add_argument("--jitter", type=float, default=0.0, help="annotator noise (px, std)")
    bx.add_argument("--seed", type=int, default=0, help="seeds the choice of views")
    bx.set_defaults(func=_synth_boxes)
    measure = worlds.add_parser(
        "measure", help="an object's longest size, as a tape measure would give it",
        description="Print (metres) the longest diameter of the ellipsoid an object's boxes "
                    "give on a rendered dataset's true poses: what --scale-object of reloc "
                    "capture sfm takes, for rendered stand-in photos.")
    measure.add_argument("--dataset", required=True, help="dataset.json written by reloc synth")
    measure.add_argument("--boxes", required=True, help="its boxes (reloc synth boxes)")
    measure.add_argument("--object", type=int, required=True, help="the object id")
    measure.set_defaults(func=_synth_measure)
    for p in (table, rm):
        p.add_argument("--output", required=True, help="folder to write")
        p.add_argument("--views", type=int, default=200, help="frames")
        p.add_argument("--objects", type=int, help="objects (default: 5-8 / 8-12)")
        p.add_argument("--size", default="640x480", help="WxH px")
        p.add_argument("--focal", type=float, default=580.0, help="focal length px")
        p.add_argument("--depth", action="store_true", help="also write depth maps (mm)")
        p.add_argument("--threads", type=int, default=1, dest="workers", metavar="N",
                       help="rendering processes in parallel")
        p.add_argument("--workers", type=int, dest="workers", action=deprecated("--threads"),
                       help=argparse.SUPPRESS)
        p.add_argument("--seed", type=int, default=0, help="seeds the world and the views")
        p.add_argument("--quiet", action="store_true", help="no progress line")
        p.set_defaults(func=_synth)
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
    args = build_parser().parse_args(_negative_values(sys.argv[1:] if argv is None else argv))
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
