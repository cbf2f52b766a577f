"""Mapping tables from human skeletons to the G1: which human joint matches which G1 link (a point on it),
which bones share a scale in the shape fit, and which joints are the feet.

The paper names no links ("selected links"). We match the joints that exist on both bodies at the same
anatomical place: hips, knees, ankles, the ball of the foot, shoulders, elbows, hands, and the base of
the neck (a point on the G1 torso, which carries the head). Left and right share every scale (the G1 is
symmetric). Another BVH skeleton is one more table here, or a JSON file with the same fields
(``SkeletonMap.from_json``); an SMPL / AMASS source would add an ``smpl`` table over SMPL's joint names.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from bfm.retarget.bvh import BvhError
from bfm.robot import BODY_NAMES


@dataclasses.dataclass(frozen=True)
class LinkMatch:
    human: str  # a joint of the human skeleton
    robot: str  # a G1 body (bfm.robot.BODY_NAMES)
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the matched point in the G1 body's frame, m
    weight: float = 1.0


@dataclasses.dataclass(frozen=True, eq=False)
class SkeletonMap:
    name: str
    root: str
    matches: tuple[LinkMatch, ...]
    # group -> joints whose bone (the offset from their parent) the group's scale multiplies
    scale_groups: dict[str, tuple[str, ...]]
    left_foot: tuple[str, ...]  # human joints of each foot, ankle first, for contact detection
    right_foot: tuple[str, ...]

    def __post_init__(self) -> None:
        unknown = sorted({m.robot for m in self.matches} - set(BODY_NAMES))
        if unknown:
            raise ValueError(f"skeleton map '{self.name}': unknown G1 bodies {unknown} (see bfm.robot.BODY_NAMES)")
        grouped = [j for joints in self.scale_groups.values() for j in joints]
        if len(grouped) != len(set(grouped)):
            raise ValueError(f"skeleton map '{self.name}': a joint is in two scale groups")

    @property
    def required_joints(self) -> set[str]:
        grouped = {j for joints in self.scale_groups.values() for j in joints}
        return {self.root, *grouped, *self.left_foot, *self.right_foot} | {m.human for m in self.matches}

    def missing(self, names: list[str]) -> list[str]:
        return sorted(self.required_joints - set(names))

    def check(self, names: list[str], where: str) -> None:
        missing = self.missing(names)
        if missing:
            raise BvhError(f"{where}: the '{self.name}' skeleton map needs joints {missing} that the file "
                           f"does not have (it has {names[:8]}{'...' if len(names) > 8 else ''})")

    @classmethod
    def from_json(cls, path: str | Path) -> SkeletonMap:
        """A map from a JSON file: {name, root, matches: [{human, robot, offset?, weight?}], scale_groups:
        {group: [joints]}, left_foot: [ankle, toe...], right_foot: [...]}."""
        data = json.loads(Path(path).read_text())
        try:
            return cls(
                name=data["name"], root=data["root"],
                matches=tuple(LinkMatch(m["human"], m["robot"], tuple(m.get("offset", (0.0, 0.0, 0.0))),
                                        float(m.get("weight", 1.0))) for m in data["matches"]),
                scale_groups={g: tuple(j) for g, j in data["scale_groups"].items()},
                left_foot=tuple(data["left_foot"]), right_foot=tuple(data["right_foot"]),
            )
        except KeyError as exc:
            raise ValueError(f"skeleton map {path}: missing field {exc.args[0]}") from None


def _sided(pairs: list[tuple[str, str, tuple[float, float, float], float]]) -> tuple[LinkMatch, ...]:
    out = []
    for human, robot, offset, weight in pairs:
        for side, sign in (("Left", 1.0), ("Right", -1.0)):
            x, y, z = offset
            out.append(LinkMatch(human.format(side=side), robot.format(side=side.lower()), (x, sign * y, z), weight))
    return tuple(out)


# LAFAN1 (Ubisoft La Forge, 22 joints, bones along each joint's local x). The ball of the foot sits on
# the G1 sole's plane 10 cm ahead of the ankle (the sole's capsules reach 13-14 cm); the base of the neck
# sits 5 cm above the G1's shoulder joints, as a human's does after scaling (LAFAN1: 6 cm at 0.73 scale).
LAFAN1 = SkeletonMap(
    name="lafan1",
    root="Hips",
    matches=_sided([
        ("{side}UpLeg", "{side}_hip_roll_link", (0.0, 0.0, 0.0), 1.0),
        ("{side}Leg", "{side}_knee_link", (0.0, 0.0, 0.0), 1.0),
        ("{side}Foot", "{side}_ankle_roll_link", (0.0, 0.0, 0.0), 1.0),
        ("{side}Toe", "{side}_ankle_roll_link", (0.10, 0.0, -0.035), 1.0),
        ("{side}Arm", "{side}_shoulder_roll_link", (0.0, 0.0, 0.0), 1.0),
        ("{side}ForeArm", "{side}_elbow_link", (0.0, 0.0, 0.0), 1.0),
        ("{side}Hand", "{side}_wrist_yaw_link", (0.0, 0.0, 0.0), 1.0),
    ]) + (LinkMatch("Neck", "torso_link", (0.0, 0.0, 0.28), 0.5),),
    scale_groups={
        "hips": ("LeftUpLeg", "RightUpLeg"), "thigh": ("LeftLeg", "RightLeg"), "shin": ("LeftFoot", "RightFoot"),
        "foot": ("LeftToe", "RightToe"),
        # One scale for the spine's bones, the chest's bones to the clavicles and the neck's base: with a
        # scale each, the spine could trade length for curvature and the fit would not be unique.
        "torso": ("Spine", "Spine1", "Spine2", "LeftShoulder", "RightShoulder", "Neck"), "head": ("Head",),
        "clavicle": ("LeftArm", "RightArm"),
        "upper_arm": ("LeftForeArm", "RightForeArm"), "forearm": ("LeftHand", "RightHand"),
    },
    left_foot=("LeftFoot", "LeftToe"),
    right_foot=("RightFoot", "RightToe"),
)

SKELETONS: dict[str, SkeletonMap] = {LAFAN1.name: LAFAN1}


def resolve_skeleton(spec: str | SkeletonMap, names: list[str], where: str) -> SkeletonMap:
    """The map named (or a JSON path, or a map itself), or the first table whose joints the file has."""
    if isinstance(spec, SkeletonMap):
        skeleton = spec
    elif spec == "auto":
        for skeleton in SKELETONS.values():
            if not skeleton.missing(names):
                return skeleton
        known = "; ".join(f"{s.name} (missing {s.missing(names)[:6]})" for s in SKELETONS.values())
        raise BvhError(f"{where}: unknown skeleton: no mapping table matches its joints {names[:8]}"
                       f"{'...' if len(names) > 8 else ''}. Known tables: {known}. Add a table in "
                       "bfm/retarget/skeletons.py or pass a JSON map (SkeletonMap.from_json)")
    elif spec in SKELETONS:
        skeleton = SKELETONS[spec]
    elif spec.endswith(".json"):
        skeleton = SkeletonMap.from_json(spec)
    else:
        raise ValueError(f"unknown skeleton map '{spec}': use auto, {', '.join(SKELETONS)} or a .json file")
    skeleton.check(names, where)
    return skeleton
