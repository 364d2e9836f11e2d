"""Intel RealSense camera backend (SR300 by default; D400 cameras work too). Needs pyrealsense2,
imported only when a camera is connected or searched for."""

from enroll.devices.realsense.camera import RealSenseCamera, find_cameras
from enroll.devices.realsense.config import RealSenseConfig

__all__ = ["RealSenseCamera", "RealSenseConfig", "find_cameras"]
