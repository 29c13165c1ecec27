"""The PX4 stand-in's land detector: landed once the body has touched the ground for a moment.

It reads the vehicle's true ground contact (PX4 infers it from thrust and motion; the stand-in does not
model that inference) and confirms it after ``confirm_s``, as PX4's land detector needs its
conditions to hold for a while. At boot the vehicle counts as landed.
"""

from __future__ import annotations

__all__ = ["LandDetector"]


class LandDetector:
    """``landed``: confirmed on the ground; ``ground_since_s``: when the contact began (None in the air)."""

    def __init__(self, confirm_s: float) -> None:
        self.confirm_s = confirm_s
        self.landed = True
        self.ground_since_s: float | None = 0.0

    def update(self, on_ground: bool, now_s: float) -> None:
        """The contact at ``now_s`` (s)."""
        if on_ground:
            if self.ground_since_s is None:
                self.ground_since_s = now_s
            self.landed = now_s - self.ground_since_s >= self.confirm_s
        else:
            self.ground_since_s = None
            self.landed = False

    def landed_for_s(self, now_s: float) -> float | None:
        """Seconds since the landing was confirmed (negative before), None in the air."""
        if self.ground_since_s is None:
            return None
        return now_s - (self.ground_since_s + self.confirm_s)
