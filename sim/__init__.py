"""racbot simulator: the robot's plant, its simulated HOSTMOT-4 card, fake brain and vision.

Everything here exists so that the daemon's unchanged code can run, be tested and be
benchmarked without the robot.
"""
