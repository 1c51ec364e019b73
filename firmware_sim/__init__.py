"""Simulated direct-drive drives and the arm they move, for the HIL stack's tests and demos."""
