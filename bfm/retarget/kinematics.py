"""Differentiable forward kinematics of the G1 in torch, batched over frames, for the retargeting fits.

Built from the same Pinocchio model as ``bfm.kinematics`` (which loops frames and has no gradients);
a test checks the two agree to 1e-6 m. Each revolute joint's local rotation is
``P @ Rot(axis, q) = P + sin(q) P K + (1 - cos(q)) P K^2`` (Rodrigues, with P the joint placement and
K the axis' cross matrix), so a joint costs two broadcast multiply-adds and one batched matmul.
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

from bfm.robot import BODY_NAMES, FROZEN_JOINTS, JOINT_NAMES_29

_AXIS_OF = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


def _cross_matrix(axis: np.ndarray) -> np.ndarray:
    x, y, z = axis
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class TorchG1Kinematics:
    """World poses of the G1's 30 bodies (BODY_NAMES order) from a floating base and 29 joint angles."""

    def __init__(self, mjcf_path: str | Path, dtype: torch.dtype = torch.float64):
        model = pin.buildModelFromMJCF(str(mjcf_path))
        self.mjcf_path = Path(mjcf_path)
        self.dtype = dtype
        names = list(model.names)
        if model.joints[1].shortname() != "JointModelFreeFlyer":
            raise ValueError(f"{mjcf_path}: the G1 model must have a floating base as its first joint")
        self._parent: list[int] = []  # index into the revolute joints, -1 = the floating base
        self._q_column: list[int] = []  # column in the 29-joint order
        place, place_k, place_k2, trans, axes = [], [], [], [], []
        for i in range(2, model.njoints):
            joint = model.joints[i]
            kind = joint.shortname()
            if kind in _AXIS_OF:
                axis = np.array(_AXIS_OF[kind])
            elif kind == "JointModelRevoluteUnaligned":
                axis = np.asarray(joint.extract().axis, dtype=float)
            else:
                raise ValueError(f"{mjcf_path}: joint '{names[i]}' is {kind}; only revolute joints are supported")
            k = _cross_matrix(axis)
            axes.append(axis)
            p = model.jointPlacements[i]
            place.append(p.rotation)
            place_k.append(p.rotation @ k)
            place_k2.append(p.rotation @ k @ k)
            trans.append(p.translation)
            self._parent.append(int(model.parents[i]) - 2)
            self._q_column.append(JOINT_NAMES_29.index(names[i]))
        as_tensor = functools.partial(torch.as_tensor, dtype=dtype)
        self._place, self._place_k, self._place_k2 = (as_tensor(np.array(a)) for a in (place, place_k, place_k2))
        self._trans = as_tensor(np.array(trans))
        self._axis = as_tensor(np.array(axes))
        self._order = torch.as_tensor(np.argsort(self._q_column))  # pinocchio order -> JOINT_NAMES_29
        # Bodies: the frame of each body, as (revolute joint index or -1, rotation, translation).
        self._body_joint, body_rot, body_trans = [], [], []
        for body in BODY_NAMES:
            frame = model.frames[model.getFrameId(body, pin.BODY)]
            self._body_joint.append(int(frame.parentJoint) - 2)
            body_rot.append(frame.placement.rotation)
            body_trans.append(frame.placement.translation)
        self._body_rot, self._body_trans = as_tensor(np.array(body_rot)), as_tensor(np.array(body_trans))
        self.frozen_columns = [JOINT_NAMES_29.index(j) for j in FROZEN_JOINTS]

    @classmethod
    @functools.cache
    def from_assets(cls) -> TorchG1Kinematics:
        from bfm.assets import require_assets

        return cls(require_assets().robot_xml)

    def forward(
        self, root_pos: torch.Tensor, root_rot: torch.Tensor, joint_pos_29: torch.Tensor,
        bodies: list[int] | None = None, freeze_wrists: bool = False,
    ) -> dict[str, torch.Tensor]:
        """Poses of ``bodies`` (indices into BODY_NAMES, default all 30): ``body_pos`` (T, B, 3) and
        ``body_rot`` (T, B, 3, 3); and of the 29 joints, in JOINT_NAMES_29 order: ``joint_origin`` and
        ``joint_axis`` (T, 29, 3, world). root_rot is (T, 3, 3), joints (T, 29). Frozen wrists skip their
        joint terms (their angle is taken as 0)."""
        s, c = torch.sin(joint_pos_29), torch.cos(joint_pos_29)
        frozen = set(self.frozen_columns) if freeze_wrists else set()
        rots: list[torch.Tensor] = []
        poss: list[torch.Tensor] = []
        for i, parent in enumerate(self._parent):
            col = self._q_column[i]
            if col in frozen:
                local = self._place[i]
            else:
                local = (self._place[i] + s[:, col, None, None] * self._place_k[i]
                         + (1.0 - c[:, col, None, None]) * self._place_k2[i])
            parent_rot = root_rot if parent < 0 else rots[parent]
            parent_pos = root_pos if parent < 0 else poss[parent]
            rots.append(parent_rot @ local)
            poss.append(parent_pos + parent_rot @ self._trans[i])
        body_pos, body_rot = [], []
        for b in range(len(BODY_NAMES)) if bodies is None else bodies:
            j = self._body_joint[b]
            rot = root_rot if j < 0 else rots[j]
            pos = root_pos if j < 0 else poss[j]
            body_pos.append(pos + rot @ self._body_trans[b])
            body_rot.append(rot @ self._body_rot[b])
        order = self._order
        joint_rot = torch.stack(rots, 1)[:, order]
        return {
            "body_pos": torch.stack(body_pos, 1), "body_rot": torch.stack(body_rot, 1),
            "joint_origin": torch.stack(poss, 1)[:, order],
            "joint_axis": (joint_rot @ self._axis[order][..., None])[..., 0],
        }

    def body_poses(
        self, root_pos: torch.Tensor, root_rot: torch.Tensor, joint_pos_29: torch.Tensor,
        bodies: list[int] | None = None, freeze_wrists: bool = False,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(T, B, 3) positions and (T, B, 3, 3) rotations of ``bodies`` (see ``forward``)."""
        out = self.forward(root_pos, root_rot, joint_pos_29, bodies, freeze_wrists)
        return out["body_pos"], out["body_rot"]

    def ancestors(self) -> np.ndarray:
        """(30, 29) bool: joint j (JOINT_NAMES_29 order) moves body b (BODY_NAMES order)."""
        mask = np.zeros((len(BODY_NAMES), len(JOINT_NAMES_29)), dtype=bool)
        for b, j in enumerate(self._body_joint):
            while j >= 0:
                mask[b, self._q_column[j]] = True
                j = self._parent[j]
        return mask


@functools.cache
def foot_sole_points(mjcf_path: str) -> tuple[np.ndarray, float]:
    """The G1 feet's collision capsules as end points (2, K, 3) in each foot body's frame (G1.feet order),
    and their radius. A capsule's lowest point is its lower end point minus the radius, whatever the
    foot's orientation, so these points give exact floor penetration."""
    import mujoco

    from bfm.robot import G1

    model = mujoco.MjModel.from_xml_path(mjcf_path)
    feet, radii = [], set()
    for foot in G1.feet:
        body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, foot)
        points = []
        for g in np.flatnonzero(model.geom_bodyid == body):
            if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
                continue  # visual only
            if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_CAPSULE:
                raise ValueError(f"{mjcf_path}: foot geom {g} is not a capsule; only capsule feet are supported")
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, model.geom_quat[g])
            half = rot.reshape(3, 3)[:, 2] * model.geom_size[g, 1]
            points += [model.geom_pos[g] + half, model.geom_pos[g] - half]
            radii.add(round(float(model.geom_size[g, 0]), 9))
        feet.append(np.array(points))
    if len(radii) != 1:
        raise ValueError(f"{mjcf_path}: foot capsules of several radii {sorted(radii)} are not supported")
    return np.stack(feet), radii.pop()


def rotvec_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of rotation vectors (..., 3), smooth (and with finite gradients) at 0."""
    theta2 = (v * v).sum(-1, keepdim=True)[..., None]
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    k = torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), -1).reshape(v.shape[:-1] + (3, 3))
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a * k + b * (k @ k)


def points_on_bodies(pos: torch.Tensor, rot: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """World positions (T, B, K, 3) of points (B, K, 3) fixed in bodies with poses (T, B, 3) and (T, B, 3, 3)."""
    return pos[:, :, None] + torch.einsum("tbij,bkj->tbki", rot, points)


def skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack((zero, -z, y, z, zero, -x, -y, x, zero), -1).reshape(v.shape[:-1] + (3, 3))


def right_jacobian(v: torch.Tensor) -> torch.Tensor:
    """J_r(v) of SO(3): exp(v + dv) = exp(v) exp(J_r(v) dv) to first order."""
    theta2 = (v * v).sum(-1)[..., None, None]
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    a = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / theta**2)
    b = torch.where(small, 1.0 / 6.0 - theta2 / 120.0, (theta - torch.sin(theta)) / theta**3)
    k = skew(v)
    return torch.eye(3, dtype=v.dtype) - a * k + b * (k @ k)
