"""The playing field's dimensions, shared by the matplotlib views and the Foxglove scene.

A RoboCup small-size league (SSL) Division B field, centred on the world origin with +x
along its length: the frame the daemon's poses are in.
"""

from __future__ import annotations

__all__ = [
    "CENTER_CIRCLE_RADIUS_M",
    "DEFENSE_DEPTH_M",
    "DEFENSE_WIDTH_M",
    "FIELD_BOUNDARY_M",
    "FIELD_LENGTH_M",
    "FIELD_WIDTH_M",
    "GOAL_DEPTH_M",
    "GOAL_WIDTH_M",
    "ROBOT_SIZE_M",
]

# RoboCup SSL rules (2023), Division B: 9 m x 6 m between the field lines, 0.3 m run-off
# beyond them, goals 1 m wide, defence areas 1 m x 2 m, centre circle 0.5 m radius. The
# paper's robots played the smaller fields of their time; only the outline is drawn, so any
# size works: change these for another field.
FIELD_LENGTH_M = 9.0
FIELD_WIDTH_M = 6.0
FIELD_BOUNDARY_M = 0.3
GOAL_WIDTH_M = 1.0
GOAL_DEPTH_M = 0.18
DEFENSE_DEPTH_M = 1.0
DEFENSE_WIDTH_M = 2.0
CENTER_CIRCLE_RADIUS_M = 0.5
ROBOT_SIZE_M = 0.18
"""SSL maximum robot diameter [m]: the length of the pose triangle."""
