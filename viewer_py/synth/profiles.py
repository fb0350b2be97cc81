"""Capture profiles: how many views, of what size, at what rate.

``tiny`` is for unit tests, ``default`` for the interactive demo on this machine,
``paper`` matches the paper's capture (6 views of 1024 x 1024 at 30 fps).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Profile:
    views: int  # number of input views (Gaussian maps per frame)
    width: int  # map width, pixels
    height: int  # map height, pixels
    fps: int  # capture rate, frames per second

    def __post_init__(self) -> None:
        for name in ("views", "width", "height", "fps"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"Profile.{name} must be a positive integer, got {v!r}")


PROFILES: dict[str, Profile] = {
    "tiny": Profile(views=2, width=64, height=64, fps=30),
    "default": Profile(views=4, width=512, height=512, fps=30),
    "paper": Profile(views=6, width=1024, height=1024, fps=30),
}


def get_profile(name: "str | Profile") -> Profile:
    """The profile called ``name`` (a :class:`Profile` is returned unchanged).

    Raises ValueError naming the valid profiles when ``name`` is unknown."""
    if isinstance(name, Profile):
        return name
    try:
        return PROFILES[name]
    except (KeyError, TypeError):
        raise ValueError(
            f"unknown profile {name!r}; valid profiles: {', '.join(sorted(PROFILES))}"
        ) from None
