"""A human motion as the retargeter sees it: a joint tree, its offsets and per-frame local transforms,
in metres with z up. A BVH capture becomes one here; an SMPL / AMASS source would too (SMPL's joint
regressor gives the offsets, its pose parameters the local rotations), so the two stages never see a
file format.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np

from bfm.retarget.bvh import Bvh, BvhError, forward_kinematics

Units = Literal["auto", "m", "cm", "mm", "inch"]
UpAxis = Literal["y", "z"]

_UNIT_SCALE = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254}
# Y-up (BVH's usual frame, the character facing +Z, its left +X) to z up, x forward, y left: a cyclic
# permutation, so a proper rotation (det +1).
_Y_UP_TO_Z_UP = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


@dataclasses.dataclass
class HumanMotion:
    names: list[str]
    parents: np.ndarray  # (J,), parents precede children, root = -1
    rotations: np.ndarray  # (T, J, 3, 3) local; the root's is its world rotation (z up)
    translations: np.ndarray  # (T, J, 3) metres, local offsets; the root's is its world position
    fps: float
    name: str = "human"
    source: str = ""

    @property
    def num_frames(self) -> int:
        return int(self.rotations.shape[0])

    @property
    def rest_offsets(self) -> np.ndarray:
        """(J, 3) offsets of frame 0 (position channels on non-root joints are rare and near constant)."""
        return self.translations[0]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def path_to_root(self, joint: int) -> list[int]:
        out = []
        while joint >= 0:
            out.append(joint)
            joint = int(self.parents[joint])
        return out

    def positions(self, bone_scale: np.ndarray | None = None, root_scale: float = 1.0) -> np.ndarray:
        """World joint positions (T, J, 3) with each bone (joint offset) scaled and the root path scaled."""
        translations = self.translations.copy()
        if bone_scale is not None:
            translations[:, 1:] *= np.asarray(bone_scale)[None, 1:, None]
        translations[:, 0] *= root_scale
        return forward_kinematics(self.parents, self.rotations, translations)[0]

    def world_rotations(self) -> np.ndarray:
        return forward_kinematics(self.parents, self.rotations, self.translations)[1]

    def slice(self, start: int, stop: int) -> HumanMotion:
        return dataclasses.replace(self, rotations=self.rotations[start:stop],
                                   translations=self.translations[start:stop])


def longest_chain(bvh: Bvh) -> float:
    """Longest root-to-leaf path through the offsets (End Sites included), in the file's units."""
    length = np.zeros(len(bvh.joints))
    best = 0.0
    for j, joint in enumerate(bvh.joints):
        if joint.parent >= 0:
            length[j] = length[joint.parent] + np.linalg.norm(joint.offset)
        end = np.linalg.norm(joint.end_site) if joint.end_site is not None else 0.0
        best = max(best, length[j] + end)
    return float(best)


def guess_units(bvh: Bvh) -> str:
    """Metres, centimetres or millimetres from the skeleton's size (a person's longest chain is about
    0.8 to 1.3 m). Inches overlap centimetres in that test, so they must be named."""
    chain = longest_chain(bvh)
    for units, (low, high) in {"m": (0.3, 3.0), "cm": (30.0, 300.0), "mm": (300.0, 3000.0)}.items():
        if low <= chain <= high:
            return units
    raise BvhError(f"BVH '{bvh.name}': cannot guess its units from its size (longest joint chain {chain:.3g} "
                   "file units); pass units='m', 'cm', 'mm' or 'inch'")


def from_bvh(bvh: Bvh, units: Units = "auto", up: UpAxis = "y") -> HumanMotion:
    """The BVH's motion in metres, z up (x forward, y left when the file is Y-up facing +Z)."""
    unit = guess_units(bvh) if units == "auto" else units
    if unit not in _UNIT_SCALE:
        raise ValueError(f"unknown units '{units}': use auto, m, cm, mm or inch")
    if up not in ("y", "z"):
        raise ValueError(f"unknown up axis '{up}': use y or z")
    rotations, translations = bvh.local_transforms()
    translations *= _UNIT_SCALE[unit]
    if up == "y":
        rotations[:, 0] = _Y_UP_TO_Z_UP @ rotations[:, 0]
        translations[:, 0] = translations[:, 0] @ _Y_UP_TO_Z_UP.T
    return HumanMotion(names=bvh.names, parents=bvh.parents, rotations=rotations, translations=translations,
                       fps=bvh.fps, name=bvh.name, source=f"BVH {bvh.name} ({unit}, {up} up)")
