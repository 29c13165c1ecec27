"""sewerdrone: autonomous manhole detection and shaft descent for a small inspection drone."""

__version__ = "0.1.0"
