"""Recording and live telemetry of the control loop, in a process of their own.

Kept import-light: the spawned consumer imports this package before anything else.
"""
