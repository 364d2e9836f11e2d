"""enroll: teach a robot's pose estimator a new object in minutes."""

__version__ = "0.1.0"
