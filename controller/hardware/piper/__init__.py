"""AgileX Piper follower through ``piper_sdk`` on python-can (SocketCAN), hardware.md §2."""

from controller.hardware.piper.config import PiperFollowerConfig
from controller.hardware.piper.follower import PiperFollower

__all__ = ["PiperFollower", "PiperFollowerConfig"]
