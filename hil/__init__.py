"""HIL stack for bounded-input robot control over CAN (SP-SDc-ga first)."""

__version__ = "0.1.0"
