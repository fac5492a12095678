"""Pose stage: iris ellipse -> 3D iris centre, gaze normal, confidence (see core.py)."""
