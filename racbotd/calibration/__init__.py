"""Calibrations: the moves a robot drives and the computations on what it recorded.

``racbotctl calibrate odometry`` (:mod:`racbotd.calibration.odometry`: wheel radii and
wheelbase from UMBmark squares under vision) and ``calibrate dynamics``
(:mod:`racbotd.calibration.dynamics`: mass, inertia and frictions by least squares);
:mod:`racbotd.calibration.runner` sequences the moves for both, live and in lock-step.
"""

from racbotd.calibration.dynamics import DynamicsCalibration, calibrate_dynamics, excitation_program
from racbotd.calibration.errors import CalibrationError
from racbotd.calibration.odometry import OdometryCalibration, calibrate_odometry, square_program

__all__ = [
    "CalibrationError",
    "DynamicsCalibration",
    "OdometryCalibration",
    "calibrate_dynamics",
    "calibrate_odometry",
    "excitation_program",
    "square_program",
]
