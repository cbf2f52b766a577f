"""The paper's control interface (section IV.C): root, keypoint and joint-angle targets, and masks over it.

The interface is a flat goal vector made of named *elements*. A mask has one bit per element (the
paper's Bernoulli trials are per element); ``expand`` turns it into a per-dimension mask. Element names:

- ``root.pos.{x,y,z}``: target root translation. x, y: the reference root relative to the robot's
  current root, in the robot's heading frame; z: the reference root height above the floor.
- ``root.rpy.{roll,pitch,yaw}``: reference roll and pitch; yaw relative to the robot's current heading.
- ``root.lin_vel.{x,y,z}``, ``root.ang_vel.{x,y,z}``: reference root velocities in the reference's own
  heading frame, so (lin_vel.x, lin_vel.y, ang_vel.z) is a locomotion command (vx, vy, yaw rate).
- ``keypoints.<body>``: a target link position (3) relative to the robot's current root, in the robot's
  heading frame. The paper says "rotated to the local frame of the reference pose"; we use the robot's
  frame because a teleoperator's VR targets come with no reference root, so this is the only form in
  which tracking and three-point VR goals are the same quantity (OmniH2O does the same). While the robot
  tracks, the two frames coincide. Bodies: G1.tracked_bodies but the pelvis.
- ``joints.<joint>``: target joint angle of each of the 23 controlled joints.

Heading frames (yaw only) rather than the full root rotation keep roll and pitch observable through the
rpy elements and are what PHC/OmniH2O-style trackers use; the paper does not say which it used.
Keypoints and root translation say where the robot should be; velocities say how the reference moves.

Selection by name: an exact element name, a prefix at a dot boundary (``root``, ``root.lin_vel``,
``keypoints``) or an axis shorthand (``root.lin_vel.xy``, ``root.pos.xyz``).
"""

from __future__ import annotations

import dataclasses
from functools import cached_property

import numpy as np
import torch

from bfm.robot import G1, short_body_name
from bfm.rotations import quat_rotate_inverse, quat_to_rpy, wrap_angle, yaw_cross, yaw_quat

_AXES = "xyz"


def seen_velocity(points_w: torch.Tensor, velocities_w: torch.Tensor, robot) -> torch.Tensor:
    """(N, K, 3) how world points (N, K, 3) moving at velocities (N, K, 3) move as a goal gives them (relative
    to the robot's root, in its heading frame) while the robot moves too (``robot``: root_pos, root_quat,
    root_lin_vel, root_ang_vel): d/dt R^T (p - p_r) = R^T (v - v_r) - w_z x R^T (p - p_r)."""
    heading = yaw_quat(robot.root_quat)[:, None].expand(-1, points_w.shape[1], -1)
    offsets = quat_rotate_inverse(heading, points_w - robot.root_pos[:, None])
    relative = quat_rotate_inverse(heading, velocities_w - robot.root_lin_vel[:, None])
    return relative - yaw_cross(robot.root_ang_vel[:, None, 2:3], offsets)


def _turns_on_any(element_mask: torch.Tensor, elements: np.ndarray) -> torch.Tensor:
    """(N,) bool: whether each element mask (N, E) turns on any of ``elements`` (E,)."""
    return (element_mask.bool() & torch.as_tensor(elements, device=element_mask.device)).any(-1)


class MaskError(ValueError):
    """A mask of the wrong shape or type, or a name that is not an element of the interface."""


@dataclasses.dataclass(frozen=True)
class Element:
    name: str
    start: int
    width: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.start + self.width)


def _element_specs() -> list[tuple[str, int]]:
    specs = [(f"root.pos.{a}", 1) for a in _AXES]
    specs += [(f"root.rpy.{a}", 1) for a in ("roll", "pitch", "yaw")]
    specs += [(f"root.lin_vel.{a}", 1) for a in _AXES]
    specs += [(f"root.ang_vel.{a}", 1) for a in _AXES]
    specs += [(f"keypoints.{short_body_name(b)}", 3) for b in G1.tracked_bodies if b != G1.root_body]
    specs += [(f"joints.{j.removesuffix('_joint')}", 1) for j in G1.joint_names]
    return specs


class ControlInterface:
    """Names, slices and sizes of the goal vector; the one definition masks, goals and networks use."""

    def __init__(self) -> None:
        elements, start = [], 0
        for name, width in _element_specs():
            elements.append(Element(name, start, width))
            start += width
        self.elements: tuple[Element, ...] = tuple(elements)
        self.goal_dim = start
        self.keypoint_bodies = tuple(b for b in G1.tracked_bodies if b != G1.root_body)
        self._by_name = {e.name: e for e in self.elements}
        self._segments: dict[str, slice] = {}

    def element(self, name: str) -> Element:
        if name not in self._by_name:
            raise MaskError(f"'{name}' is not an element of the control interface")
        return self._by_name[name]

    @property
    def num_elements(self) -> int:
        return len(self.elements)

    @property
    def element_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.elements)

    @cached_property
    def placing_elements(self) -> np.ndarray:
        """Element mask of the goals that say where the robot should be on the floor (root x, y and yaw,
        and every keypoint, which is relative to the robot's root); the others (velocities, height, tilt,
        joints) hold wherever the robot stands."""
        return self.select(["root.pos.x", "root.pos.y", "root.rpy.yaw", "keypoints"])

    def places(self, element_mask: torch.Tensor) -> torch.Tensor:
        """(N,) bool: whether each mask (N, E) turns on any goal that says where the robot should be."""
        return _turns_on_any(element_mask, self.placing_elements)

    @cached_property
    def posing_elements(self) -> np.ndarray:
        """Element mask of the goals that say where the robot should be or which pose it should take (the
        placing elements and the joints): each of them tells where in its motion the clip is."""
        return self.placing_elements | self.select(["joints"])

    def poses(self, element_mask: torch.Tensor) -> torch.Tensor:
        """(N,) bool: whether each mask (N, E) turns on any posing element."""
        return _turns_on_any(element_mask, self.posing_elements)

    @cached_property
    def element_of_dim(self) -> torch.Tensor:
        """For each goal dimension, the index of its element."""
        return torch.as_tensor(np.repeat(np.arange(self.num_elements), [e.width for e in self.elements]))

    def segment(self, prefix: str) -> slice:
        """Contiguous goal slice of a group such as 'root', 'keypoints' or 'joints'."""
        if prefix not in self._segments:
            self._segments[prefix] = self._segment(prefix)
        return self._segments[prefix]

    def _segment(self, prefix: str) -> slice:
        idx = np.flatnonzero(self.select([prefix]))
        first, last = self.elements[idx[0]], self.elements[idx[-1]]
        return slice(first.start, last.start + last.width)

    def groups(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for e in self.elements:
            out.setdefault(e.name.split(".")[0], []).append(e.name)
        return out

    # --- masks ------------------------------------------------------------------------------------
    def _match(self, pattern: str) -> list[int]:
        if pattern in self._by_name:
            return [self.element_names.index(pattern)]
        hits = [i for i, e in enumerate(self.elements) if e.name.startswith(pattern + ".")]
        if hits:
            return hits
        head, _, axes = pattern.rpartition(".")
        if head and axes and set(axes) <= set(_AXES):
            names = [f"{head}.{a}" for a in axes]
            if all(n in self._by_name for n in names):
                return [self.element_names.index(n) for n in names]
        raise MaskError(
            f"'{pattern}' is not an element or group of the control interface; groups are "
            f"{sorted(self.groups())}, e.g. 'root.lin_vel.xy', 'keypoints.left_hand', 'joints.left_knee'"
        )

    def select(self, patterns: list[str] | tuple[str, ...]) -> np.ndarray:
        """Element mask (bool, num_elements) with the named elements on."""
        mask = np.zeros(self.num_elements, dtype=bool)
        for pattern in patterns:
            mask[self._match(pattern)] = True
        return mask

    def names_of(self, mask: np.ndarray | torch.Tensor) -> list[str]:
        mask = self.check_mask(mask)
        if mask.ndim != 1:
            raise MaskError("names_of takes one mask, not a batch")
        return [n for n, on in zip(self.element_names, mask.tolist(), strict=True) if on]

    def check_mask(self, mask, num_envs: int | None = None) -> torch.Tensor:
        """Validate a mask at a boundary: bool or 0/1 values, shape (E,) or (N, E)."""
        tensor = torch.as_tensor(np.asarray(mask) if not isinstance(mask, torch.Tensor) else mask)
        if tensor.dtype != torch.bool:
            if not torch.all((tensor == 0) | (tensor == 1)):
                raise MaskError("mask values must be 0 or 1 (or booleans)")
            tensor = tensor.to(torch.bool)
        if tensor.ndim not in (1, 2) or tensor.shape[-1] != self.num_elements:
            raise MaskError(
                f"mask must have shape ({self.num_elements},) or (N, {self.num_elements}) - one bit per "
                f"element of the control interface - got {tuple(tensor.shape)}"
            )
        if num_envs is not None and tensor.ndim == 2 and tensor.shape[0] not in (1, num_envs):
            raise MaskError(f"mask batch {tensor.shape[0]} does not match {num_envs} environments")
        return tensor

    def expand(self, element_mask: torch.Tensor) -> torch.Tensor:
        """Per-element mask (..., E) -> per-dimension mask (..., goal_dim), same dtype."""
        return element_mask.index_select(-1, self.element_of_dim.to(element_mask.device))

    def sample_masks(self, n: int, p: float, generator: torch.Generator | None = None,
                     device: str | torch.device = "cpu") -> torch.Tensor:
        """Each element on with probability p, independently (the paper's Bernoulli mask)."""
        return torch.rand((n, self.num_elements), generator=generator, device=device) < p

    # --- goals ------------------------------------------------------------------------------------
    def goal_from_reference(self, ref, robot_root_pos: torch.Tensor, robot_root_quat: torch.Tensor) -> torch.Tensor:
        """Full goal (N, goal_dim) for a reference state, as seen from the robot's current root.

        One concatenation in the elements' order (``_element_specs``): no indexing, so torch.compile
        traces it as one graph."""
        n = ref.root_pos.shape[0]
        robot_heading = yaw_quat(robot_root_quat)
        ref_heading = yaw_quat(ref.root_quat)
        delta = quat_rotate_inverse(robot_heading, ref.root_pos - robot_root_pos)
        ref_rpy = quat_to_rpy(ref.root_quat)
        robot_yaw = quat_to_rpy(robot_root_quat)[:, 2]
        keypoints = ref.body_pos[:, 1:] - robot_root_pos[:, None]
        keypoints = quat_rotate_inverse(robot_heading[:, None].expand(-1, keypoints.shape[1], -1), keypoints)
        return torch.cat((
            delta[:, :2], ref.root_pos[:, 2:3],  # root.pos: x, y from the robot's root; z absolute
            ref_rpy[:, :2], wrap_angle(ref_rpy[:, 2:3] - robot_yaw[:, None]),  # root.rpy: yaw from the robot's
            quat_rotate_inverse(ref_heading, ref.root_lin_vel),  # root.lin_vel, heading frame
            quat_rotate_inverse(ref_heading, ref.root_ang_vel),  # root.ang_vel, heading frame
            keypoints.reshape(n, -1), ref.joint_pos,
        ), dim=-1)

    def goal_rate_from_reference(self, ref, robot_root_quat: torch.Tensor, robot=None) -> torch.Tensor:
        """(N, goal_dim) how fast each element of ``goal_from_reference`` changes (per second).

        Without ``robot``, as the reference moves and the robot stays where it is: the reference's root
        velocity (root.pos), its root's angular velocity in its heading frame (root.rpy, to first order), zero for
        the velocity elements, its links' velocities in the robot's heading frame (keypoints), its joint
        velocities (joints). A goal tells where the reference is; its rate where it is going, which one frame of
        targets cannot. With ``robot`` (a state with the root's pose and velocities), as the goal is seen
        while both move (its time derivative): the robot's own root motion taken out of the elements measured
        from it (root.pos x, y, the yaw, keypoints: ``seen_velocity``).
        That is what differencing two goals gives, the localisation that places the robot doing the rest."""
        n = ref.root_pos.shape[0]
        robot_heading = yaw_quat(robot_root_quat)
        links = ref.body_lin_vel[:, 1:]
        root_rate = quat_rotate_inverse(yaw_quat(ref.root_quat), ref.root_ang_vel)
        if robot is None:
            root_vel = quat_rotate_inverse(robot_heading, ref.root_lin_vel)
            link_vel = quat_rotate_inverse(robot_heading[:, None].expand(-1, links.shape[1], -1), links)
        else:
            root_vel = seen_velocity(ref.root_pos[:, None], ref.root_lin_vel[:, None], robot)[:, 0]
            root_vel = torch.cat((root_vel[:, :2], ref.root_lin_vel[:, 2:3]), -1)  # the height is absolute
            yaw_rate = robot.root_ang_vel[:, 2:3]
            root_rate = torch.cat((root_rate[:, :2], root_rate[:, 2:3] - yaw_rate), -1)  # the yaw is relative
            link_vel = seen_velocity(ref.body_pos[:, 1:], links, robot)
        return torch.cat((
            root_vel, root_rate, torch.zeros(n, 6, dtype=ref.root_pos.dtype, device=ref.root_pos.device),
            link_vel.reshape(n, -1), ref.joint_vel,
        ), dim=-1)

    def masked(self, goal: torch.Tensor, element_mask: torch.Tensor) -> torch.Tensor:
        """Goal with masked-out dimensions set to zero."""
        return goal * self.expand(element_mask).to(goal.dtype)


INTERFACE = ControlInterface()
