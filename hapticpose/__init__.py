"""hapticpose: haptic-only object pose estimation and control for underactuated hands."""

__version__ = "0.1.0"
