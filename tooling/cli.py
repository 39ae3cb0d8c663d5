"""``reloc map``, ``reloc capture``, ``reloc synth``: the offline toolchain's commands.

They are added to ``reloc`` through the ``reloc.commands`` entry point (``pyproject.toml``),
as the training commands are, so the server's own code never imports this package (the
serving image does not have it):

* ``reloc map build`` — a scene map from box annotations in >= 3 posed views;
* ``reloc map annotate`` — ground-truth ellipses and boxes for every image of a dataset;
* ``reloc map show`` — a PNG of a map (and its outlines over one image);
* ``reloc map update`` — objects that moved, rebuilt from the scene's own predictor;
* ``reloc map attach`` — name a map's models and its floor, without editing its JSON;
* ``reloc capture ar|sfm|colmap`` — a posed-image dataset from AR poses, from plain photos
  (structure from motion, pycolmap) or from an existing COLMAP model;
* ``reloc synth tabletop|room`` — render a synthetic posed dataset with ground truth;
  ``reloc synth boxes`` — the boxes a person would draw in it, for ``reloc map build``;
  ``reloc synth measure`` — an object's size, as a tape measure would give it.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from service.help_format import deprecated
from service.scene.dataset import load_dataset, save_dataset
from service.scene.scene_map import load_scene_map, save_scene_map
from tooling.mapping import build as map_build
from tooling.mapping.annotate import annotate_dataset
from tooling.mapping.ar_poses import load_ar_poses
from tooling.mapping.build import BuildOptions, build_scene_map
from tooling.mapping.formats import load_boxes
from tooling.mapping.show import show_map


def register(sub: Any) -> None:
    """Add the map, capture and synth commands to the ``reloc`` subparsers."""
    _add_map_commands(sub)
    _add_capture_commands(sub)
    _add_synth_commands(sub)


def _add_capture_commands(sub: Any) -> None:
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


def _add_synth_commands(sub: Any) -> None:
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
    from service.pipeline.models import load_scene_models
    from tooling.mapping.update import update_objects

    ids = None
    if args.objects is not None:
        try:
            ids = [int(v) for v in args.objects.split(",") if v.strip()]
        except ValueError as exc:
            raise ValueError(f"--objects must be ID,ID,... got {args.objects!r}") from exc
    scene = load_scene_map(args.map)
    updated, moved = update_objects(scene, load_scene_models(scene, 0),
                                    load_dataset(args.dataset), ids)
    if not moved:
        sys.stderr.write("no object moved: every object's predicted ellipses match its "
                         "projection (median IoU >= 0.6)\n")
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

def _capture_ar(args: argparse.Namespace) -> int:
    images = load_ar_poses(args.poses)
    save_dataset(images, args.output)
    sys.stderr.write(f"wrote {args.output}: {len(images)} posed images (OpenCV axes, z-up "
                     "world)\n")
    return 0

def _capture_sfm(args: argparse.Namespace) -> int:
    # Imported here: the "sfm" extra (pycolmap).
    from tooling.mapping.sfm import (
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

def _synth(args: argparse.Namespace) -> int:
    # Imported here: the "synth" extra (moderngl, trimesh, pybullet, scikit-image).
    from tooling.synth import room, tabletop
    from tooling.synth.world import RenderOptions, generate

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
    from tooling.synth.boxes import BoxOptions, pick_boxes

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
    update.add_argument("--objects", help="moved object ids: ID,ID,... (default: found from "
                        "the frames, each object whose predicted ellipses no longer match its "
                        "projection)")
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
