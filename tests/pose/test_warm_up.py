"""``warm_up`` compiles every kernel a request takes, with the request's argument types.

A kernel that a request calls with other types (a read-only view, a non-contiguous stack)
is compiled on that request: seconds of a server's first answer. Run in a fresh process,
so that no earlier test has compiled anything first.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, numpy as np, numba.core.registry
import importlib, pkgutil, service
from service.pose.estimate import estimate_pose, warm_up
warm_up()
mods = [importlib.import_module(m.name) for m in pkgutil.walk_packages(service.__path__, "service.")
        if m.name.startswith(("service.geometry", "service.pose"))]
kernels = {f"{m.__name__}.{k}": v for m in mods for k, v in vars(m).items()
           if isinstance(v, numba.core.registry.CPUDispatcher)}
assert len(kernels) > 20, kernels  # the check sees the kernels
before = {k: len(v.signatures) for k, v in kernels.items()}
from bench.session import DRIFT_DEG, DRIFT_M, ROOT, Session
from service.pose.session import align_session
from service.pose.types import LocationPrior, PoseOptions
from service.scene.scene_map import load_scene_map
from tooling.venue import VenueWalk, make_venue
scene = load_scene_map(ROOT / "scene_maps" / "tabletop.json")
rng = np.random.default_rng(0)
for s in [Session(scene, rng) for _ in range(8)]:
    align_session(s.frames, s.session_up)
    align_session(s.frames, None)
    for f, view in zip(s.frames, s.views):  # alone: no prior, gravity, orientation, reach
        R = view.cam_from_world.R
        estimate_pose(f.problem)
        estimate_pose(f.problem, gravity=R @ np.array([0.0, 0.0, -1.0]))
        estimate_pose(f.problem, orientation_prior=R.T)
        estimate_pose(f.problem, PoseOptions(orientation_prior_sigma_deg=2.0), R.T)
        estimate_pose(f.problem, location=LocationPrior(view.cam_from_world.inverse().t, 1.0))
venue = make_venue(np.random.default_rng(0))
rng = np.random.default_rng(1)
for w in [VenueWalk(venue, rng, DRIFT_M, DRIFT_DEG) for _ in range(4)]:
    align_session(w.frames, w.session_up, None, w.location)
    align_session(w.frames, None, None, w.location)
print(json.dumps({k: [before[k], len(v.signatures)] for k, v in kernels.items()
                  if len(v.signatures) != before[k]}))
"""


def test_requests_after_warm_up_compile_no_kernel_again() -> None:
    """Sessions with and without up, on a bundled map and in the venue, and their frames
    alone with each kind of prior, after ``warm_up``: no kernel of the pose stage gains a
    signature."""
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, check=True)
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}
