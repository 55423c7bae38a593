"""The one-shot task (spec Part 2) on top of the world: the expert planner (``expert.py``),
its demonstrations as compact codes (``demos.py``; with perturbed actions,
``perturbed_demos.py``), the unseen-task split (``split.py``), the CASE waypoint rule
(``waypoint.py``), the one-shot episode built in one place (``episode.py``: a solvable map,
the goal image, a reference in another map) and what the simulator and reference nodes do
with it, without ROS (``session.py``).

Imports the world, never ``data`` or ``ros``.
"""
