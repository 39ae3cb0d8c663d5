"""AR sessions: one alignment of a tracker's session frame to the map, from several frames.

An AR app tracks its camera in a *session* frame of its own (ARKit, ARCore, odometry): frame
``i`` comes with ``session_from_cam_i`` (``x_session = R x_cam + t``, OpenCV camera axes).
What it needs is ``map_from_session`` (``x_map = R x_session + t``); the camera of frame ``i``
is then at ``map_from_cam_i = map_from_session ∘ session_from_cam_i`` in the map. Frames that
each see one or two objects — too few alone — give the alignment together.

Hypotheses (:func:`align_session`):

* with ``session_up`` (the session frame's up, e.g. ``[0, 1, 0]`` for ARKit): the alignment
  keeps it, 4 degrees of freedom (a yaw about the map's up, and a translation). Two
  ellipse–ellipsoid pairs of distinct objects, from any frames (a generalized camera), give
  the yaw in closed form: each pair places its object in the session frame (P1E with that
  frame's gravity, ``session_up`` seen from its camera), and the two objects' offset there
  must turn onto their offset in the map (:func:`_two_pair_alignments`); P1E at that yaw then
  places each pair's camera. Where nothing so found passes the test, the pairs are placed
  again at 8 yaws of the session (an elongated object's depth depends on the yaw it is seen
  at) and searched once more (:data:`~.hypotheses.PLACED_SEARCH`). Sessions without two
  such pairs fall back to every pair over
  the yaw grid :data:`~service.pose.solvers.gravity.YAW_GRID`
  (:func:`~service.pose.solvers.gravity.gravity_one_ellipse`);
* without it, 6 degrees of freedom: each frame with two or more detections is posed on its
  own (P3P, P2E; no significance test) and lifted to the session: its best pose, and the
  distinct ones it cannot tell from it (:func:`~service.pose.estimate.pose_candidates`: two
  objects of one label swapped, the P3P ambiguities), for the other frames to choose among;
  and three pairs of distinct objects from any frames: each placed at the depth its
  ellipse's size gives, then aligned (:func:`_three_pair_alignments`), which is all there is
  where no frame poses alone (one detection each), and what finds a venue's alignment,
  where a frame of two detections cannot tell its objects from their many namesakes.

Every hypothesis is scored on every frame at once (a centre pre-score, then the exact
ellipse IoU of the best :data:`EXACT` per hypothesis batch, summed over frames), the best
whose every camera is plausible (:func:`_by_plausibility`) is refined jointly on all frames'
inliers (4 or 6 parameters; the residuals: each of 16 boundary points per detected ellipse,
its distance in pixels to the projected outline, evaluated by one compiled kernel,
:func:`~service.pose.scoring.session_residuals`; a fit that falls short of the
significance test is fitted again from what it overlaps loosely, and while none passes,
the next distinct hypotheses are, up to ``_Search.tries``: :func:`_tested`), and it is
answered only when:

* its spread (the last camera's: ``position_std_m``, ``orientation_std_deg``) is within
  the caller's limits (:data:`MAX_POSITION_STD_M`, :data:`MAX_ORIENTATION_STD_DEG` by
  default), else ``insufficient_evidence``: an answer that cannot say where it is within
  an AR session's tolerance makes no claim;
* its evidence over all frames is more than chance (:func:`session_log10_nfa`: the
  single-frame a-contrario test of :mod:`service.pose.significance` over the detections of
  every frame, the tests counted over all frames' pairs and yaws), so that a session is no
  easier to fool than a frame;
* every frame's camera is plausible (in front of its inliers, outside every ellipsoid, above
  the map's floor, below its ceiling);
* no distinct alignment explains the detections nearly as well (``ambiguous``, with the
  single-frame ``ambiguity_ratio``; a rival refined onto the answer's neighbourhood that
  explains more detections and misfits less becomes the answer, :func:`_rival`);
* the same search with every label ignored finds no other assignment that fits clearly
  better (``labels_inconsistent``; without ``session_up`` only for answers of at most
  :data:`FREE_BLIND_INLIERS` inliers), and the frames flipped left-right do not fit clearly
  better either (``implausible_pose``: a mirrored session), both on the
  :data:`CHECK_FRAMES` frames of most detections;
* with ``session_up``, neither the answer refined in 6 degrees with a significant tilt, nor
  (where that refinement leaves doubt) a free 6-degree alignment that explains them better,
  turns the session's up away from the map's by more than the tolerance of the gravity
  prior (``prior_inconsistent``, :func:`_up_contradicted`);
* no frame that the alignment leaves without an inlier localizes on its own elsewhere
  than the alignment puts it (``prior_inconsistent``: the tracker's pose of that frame
  contradicts its image; :func:`_tracker_contradicted`).

The answer is refined once more with the tracker's drift (:func:`_drift_fit`,
:func:`_refine_with_drift`): every earlier frame's session pose gets a small correction
under an odometry random-walk prior, the last frame's staying the reference (with
``session_up`` its tilt is a parameter of the fit too, so that it does not bias the
alignment, and the answer's last camera takes the fitted tilt), so that the frames' drift
neither tilts the alignment's yaw nor hides from its spread; every frame is then re-matched
at its corrected camera. The rivals of the ambiguity test are fitted so too (rigid fits of
a drifted session are decimetres apart and misfit alike); the significance test and the
other checks compare rigid fits (the tracker's poses as given, recent frames weighing
more).

The modules, each importing only those above it:

* :mod:`~service.pose.session.frames`: the request's frames, the report, and the frames
  stacked for the compiled kernels;
* :mod:`~service.pose.session.hypotheses`: the two-pair, three-pair and lifted hypotheses,
  their centre pre-score and exact scores;
* :mod:`~service.pose.session.fit`: the rigid fit, the fit with the tracker's drift, their
  covariance and the answer's spread;
* :mod:`~service.pose.session.search`: hypotheses fitted and tested in turn, grown, weighed
  against rivals; the significance test;
* :mod:`~service.pose.session.checks`: the up, tracker, label and mirror checks;
* :mod:`~service.pose.session.align`: :func:`align_session`, the use case.
"""

from service.pose.session.align import (
    MAX_ORIENTATION_STD_DEG,
    MAX_POSITION_STD_M,
    align_session,
)
from service.pose.session.frames import MAX_FRAMES, SessionFrame, SessionReport

__all__ = [
    "MAX_FRAMES",
    "MAX_ORIENTATION_STD_DEG",
    "MAX_POSITION_STD_M",
    "SessionFrame",
    "SessionReport",
    "align_session",
]
