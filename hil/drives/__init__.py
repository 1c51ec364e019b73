"""Drive profiles: how the loop talks to a rig's drives, behind one joint-I/O interface."""

from .base import DriveFault, JointIO

__all__ = ["DriveFault", "JointIO"]
