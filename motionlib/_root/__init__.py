"""Stubborn: humanoid motion tracking for the Unitree G1 (29 DoF)."""

__version__ = "0.1.0"
