"""Named control modes as masks over the control interface (paper section V.B).

- tracking: every element (whole-body motion tracking).
- vr: the three VR bodies' keypoints (head/torso and both hands), OmniH2O-style three-point teleoperation.
- locomotion: planar root velocity and yaw rate (the command), plus base height and roll / pitch, which a
  locomotion command implies (stay upright at walking height).
- root_only, keypoints_only, joints_only: one group of the interface each.
Any custom mask: ``mode_mask(["root.lin_vel.xy", "keypoints.left_hand"])``.
"""

from __future__ import annotations

import functools

import numpy as np

from bfm.interface import INTERFACE, ControlInterface, MaskError
from bfm.robot import G1, short_body_name

MODES: dict[str, tuple[str, ...]] = {
    "tracking": ("root", "keypoints", "joints"),
    "vr": tuple(f"keypoints.{short_body_name(b)}" for b in G1.vr_bodies),
    "locomotion": ("root.lin_vel.xy", "root.ang_vel.z", "root.pos.z", "root.rpy.roll", "root.rpy.pitch"),
    "root_only": ("root",),
    "keypoints_only": ("keypoints",),
    "joints_only": ("joints",),
}


def mode_mask(mode: str | list[str] | tuple[str, ...], interface: ControlInterface = INTERFACE) -> np.ndarray:
    """Element mask of a named mode, or of a list of element / group names."""
    if isinstance(mode, str):
        if mode == "none":
            return np.zeros(interface.num_elements, dtype=bool)
        if mode not in MODES:
            raise MaskError(f"unknown control mode '{mode}'; modes are {sorted(MODES)} (or give element names)")
        return _named_mask(mode, interface).copy()
    return interface.select(list(mode))


@functools.lru_cache(maxsize=64)
def _named_mask(mode: str, interface: ControlInterface) -> np.ndarray:
    """A named mode's mask, matched once: the studio's tick asks for its modes' masks every step."""
    return interface.select(MODES[mode])


def mode_of(mask: np.ndarray, interface: ControlInterface = INTERFACE) -> str:
    """The named mode whose mask ``mask`` is, else "custom"."""
    for name in MODES:
        if np.array_equal(mode_mask(name, interface), mask):
            return name
    return "custom"
