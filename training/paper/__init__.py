"""The paper's experiments (§6) on the project's own worlds: ``reloc eval paper``.

* :mod:`.runner` — every experiment, resumable, then ``paper.json`` / ``paper.md``;
* :mod:`.demo` — the demo world's: ``position_prior_2deg``, ``full_6dof``, ``box_noise``,
  ``mask_fit``, ``new_configuration``, ``ellipsoid_choice`` (§6.2–6.4);
* :mod:`.room` — the room world's WatchPose pair ``near_far_easy`` / ``near_far_hard`` (§6.5);
* :mod:`.measures` — what they measure: whole objects, pose errors, summaries, paired
  differences with bootstrap intervals;
* :mod:`.report` — the tables and plots;
* :mod:`.context` — what every experiment is given.

Imports run one way: runner → demo, room → measures, report, context.
"""

from training.paper.measures import frame_errors, summary
from training.paper.runner import run_paper

__all__ = ["frame_errors", "run_paper", "summary"]
