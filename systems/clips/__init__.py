"""Placed clips in simulation: the clip evaluation against the true vessel and the clip bodies the
camera sees from then on (sim-only stages of the procedure diagram).

- ``evaluate.py``: pure functions (clip pose vs true centreline, docs/architecture.md "Metrics").
- ``system.py``: ``ClipEvaluator`` (gate events + arm state -> placed clips, evaluated) and
  ``ClipPoses`` (placed clips -> poses of the station's clip bodies in SceneGraph).
"""
