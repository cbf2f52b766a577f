"""Stage 1, shape: fit the human skeleton to the G1 at rest by per-segment scales.

This is the analogue of the paper's SMPL shape fit (after H2O): there, SMPL's shape parameters are
optimised so that selected links of SMPL in the robot's rest pose lie on the robot's. A BVH skeleton has
no shape space, so its bones are scaled instead, one scale per group of bones (left and right share).
The paper does not say how the human is put in the robot's rest pose; SMPL-based code sets SMPL's pose by
hand. We solve for it: the human's rest rotations are fitted together with the scales, starting from the
capture's frame that is closest to the G1's rest pose, with a weak pull towards that frame so that
joints that no matched link constrains (spine curvature, a leaf's twist) stay natural.

The G1's rest pose is the zero pose with the elbows at pi/2: at zero the G1's forearms point forward,
at pi/2 the arms hang straight, which makes bone lengths well determined.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from bfm.retarget.human import HumanMotion
from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, points_on_bodies, rotvec_to_matrix
from bfm.retarget.skeletons import SkeletonMap
from bfm.robot import BODY_NAMES, JOINT_NAMES_29

G1_REST_JOINTS = np.zeros(len(JOINT_NAMES_29))
G1_REST_JOINTS[[JOINT_NAMES_29.index(f"{s}_elbow_joint") for s in ("left", "right")]] = np.pi / 2

_CANDIDATE_FRAMES = 64  # frames of the capture tried as the starting rest pose
_POSE_PRIOR = 1e-5  # m^2 per rad^2 of rest rotation away from the starting frame: a tie-breaker only
_SCALE_PRIOR = 1e-5  # m^2 per (log scale away from the mean log scale)^2


@dataclasses.dataclass
class ShapeFit:
    skeleton: SkeletonMap
    bone_scale: np.ndarray  # (J,) scale of each joint's offset from its parent (the root's is 1)
    group_scale: dict[str, float]
    root_scale: float  # scale of the root's path (the legs' height ratio at rest)
    rest_error: np.ndarray  # (M,) matched-link distances at rest after the fit, m
    human_rest_rot: np.ndarray  # (J, 3, 3) local rotations of the fitted rest pose (root: world)
    human_rest_root_pos: np.ndarray  # (3,)
    robot_rest_root_pos: np.ndarray  # (3,) the G1 pelvis at rest, feet flat on z = 0, identity rotation
    robot_rest_points: np.ndarray  # (M, 3)

    @property
    def mean_rest_error(self) -> float:
        w = np.array([m.weight for m in self.skeleton.matches])
        return float((w * self.rest_error).sum() / w.sum())


def match_points(fk: TorchG1Kinematics, skeleton: SkeletonMap, root_pos: torch.Tensor, root_rot: torch.Tensor,
                 joints: torch.Tensor, freeze_wrists: bool = True) -> torch.Tensor:
    """World positions (T, M, 3) of the G1 points matched by the skeleton map."""
    bodies = sorted({BODY_NAMES.index(m.robot) for m in skeleton.matches})
    pos, rot = fk.body_poses(root_pos, root_rot, joints, bodies=bodies, freeze_wrists=freeze_wrists)
    slot = [bodies.index(BODY_NAMES.index(m.robot)) for m in skeleton.matches]
    offsets = torch.as_tensor(np.array([m.offset for m in skeleton.matches]), dtype=pos.dtype)
    return pos[:, slot] + (rot[:, slot] @ offsets[..., None])[..., 0]


def robot_rest(fk: TorchG1Kinematics, skeleton: SkeletonMap) -> tuple[np.ndarray, np.ndarray]:
    """The G1 at rest standing on z = 0: its root position and the matched points (M, 3)."""
    from bfm.robot import G1

    joints = torch.as_tensor(G1_REST_JOINTS, dtype=torch.float64)[None]
    eye = torch.eye(3, dtype=torch.float64)[None]
    zero = torch.zeros(1, 3, dtype=torch.float64)
    feet = [BODY_NAMES.index(f) for f in G1.feet]
    pos, rot = fk.body_poses(zero, eye, joints, bodies=feet, freeze_wrists=True)
    points, radius = foot_sole_points(str(fk.mjcf_path))
    lowest = float(points_on_bodies(pos, rot, torch.as_tensor(points))[..., 2].min())
    root = np.array([0.0, 0.0, radius - lowest])
    matched = match_points(fk, skeleton, torch.as_tensor(root)[None], eye, joints)[0].numpy()
    return root, matched


class _HumanRestModel(torch.nn.Module):
    """Differentiable joint positions of the human skeleton for one pose, with grouped bone scales."""

    def __init__(self, human: HumanMotion, skeleton: SkeletonMap, start_rot: np.ndarray, start_scale: float):
        super().__init__()
        self.parents = [int(p) for p in human.parents]
        self.offsets = torch.as_tensor(human.rest_offsets, dtype=torch.float64)
        self.start_rot = torch.as_tensor(start_rot, dtype=torch.float64)
        self.groups = list(skeleton.scale_groups)
        # Bones outside every group take the mean scale of the groups.
        self.group_of = [-1] * len(self.parents)
        for g, joints in enumerate(skeleton.scale_groups.values()):
            for joint in joints:
                self.group_of[human.index(joint)] = g
        self.rotvec = torch.nn.Parameter(torch.zeros(len(self.parents), 3, dtype=torch.float64))
        self.root_pos = torch.nn.Parameter(torch.zeros(3, dtype=torch.float64))
        self.log_scale = torch.nn.Parameter(torch.full((len(self.groups),), np.log(start_scale), dtype=torch.float64))

    def rotations(self) -> torch.Tensor:
        return self.start_rot @ rotvec_to_matrix(self.rotvec)

    def bone_scale(self) -> torch.Tensor:
        padded = torch.cat((self.log_scale, self.log_scale.mean()[None]))
        return torch.exp(padded[torch.as_tensor(self.group_of)])

    def positions(self, scaled: bool = True) -> torch.Tensor:
        rots = self.rotations()
        offsets = self.offsets * (self.bone_scale()[:, None] if scaled else 1.0)
        world, pos = [], []
        for j, p in enumerate(self.parents):
            if p < 0:
                world.append(rots[j])
                pos.append(self.root_pos)
            else:
                world.append(world[p] @ rots[j])
                pos.append(pos[p] + world[p] @ offsets[j])
        return torch.stack(pos)


def _kabsch(source: np.ndarray, target: np.ndarray, weight: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Rotation and scale taking centred source points onto centred target points, and the residual."""
    w = weight[:, None] / weight.sum()
    src = source - (w * source).sum(0)
    dst = target - (w * target).sum(0)
    u, _, vt = np.linalg.svd((w * src).T @ dst)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    scale = np.sqrt((w * dst**2).sum() / max((w * src**2).sum(), 1e-12))
    residual = float((w * ((scale * src @ rot.T - dst) ** 2).sum(1, keepdims=True)).sum())
    return rot, float(scale), residual


def _starting_pose(human: HumanMotion, human_idx: list[int], target: np.ndarray, weight: np.ndarray):
    """Of the capture's frames (and the skeleton's zero pose), the one closest to the G1 rest pose up to
    a rotation and a scale: its local rotations with the root turned onto the G1's heading."""
    frames = np.unique(np.linspace(0, human.num_frames - 1, min(_CANDIDATE_FRAMES, human.num_frames)).astype(int))
    zero = dataclasses.replace(human.slice(0, 1), rotations=np.broadcast_to(np.eye(3), human.rotations[:1].shape).copy())
    candidates = [(zero, 0)] + [(human, int(f)) for f in frames]
    best = None
    for motion, f in candidates:
        points = motion.slice(f, f + 1).positions()[0, human_idx]
        rot, scale, residual = _kabsch(points, target, weight)
        if best is None or residual < best[0]:
            best = (residual, motion.rotations[f].copy(), rot, scale)
    _, rotations, rot, scale = best
    rotations[0] = rot @ rotations[0]
    return rotations, scale


def fit_shape(human: HumanMotion, skeleton: SkeletonMap, fk: TorchG1Kinematics, iterations: int = 300) -> ShapeFit:
    robot_root, target = robot_rest(fk, skeleton)
    weight = np.array([m.weight for m in skeleton.matches])
    human_idx = [human.index(m.human) for m in skeleton.matches]
    start_rot, start_scale = _starting_pose(human, human_idx, target, weight)
    model = _HumanRestModel(human, skeleton, start_rot, start_scale)
    with torch.no_grad():  # start with the matched points' centroids together
        w = torch.as_tensor(weight / weight.sum())[:, None]
        model.root_pos += (w * (torch.as_tensor(target) - model.positions()[human_idx])).sum(0)
    target_t, weight_t = torch.as_tensor(target), torch.as_tensor(weight / weight.sum())
    opt = torch.optim.LBFGS(model.parameters(), max_iter=iterations, line_search_fn="strong_wolfe",
                            tolerance_grad=1e-12, tolerance_change=1e-15)

    def closure():
        opt.zero_grad()
        err = ((model.positions()[human_idx] - target_t) ** 2).sum(-1)
        loss = (weight_t * err).sum() + _POSE_PRIOR * (model.rotvec[1:] ** 2).sum()
        loss = loss + _SCALE_PRIOR * ((model.log_scale - model.log_scale.mean()) ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        scaled = model.positions().numpy()
        unscaled = model.positions(scaled=False).numpy()
        bone_scale = model.bone_scale().numpy().copy()
        rest_rot = model.rotations().numpy()
    bone_scale[0] = 1.0
    root = human.index(skeleton.root)
    ankles = [human.index(skeleton.left_foot[0]), human.index(skeleton.right_foot[0])]
    height = scaled[root, 2] - scaled[ankles, 2].mean()
    raw_height = unscaled[root, 2] - unscaled[ankles, 2].mean()
    return ShapeFit(
        skeleton=skeleton, bone_scale=bone_scale,
        group_scale={g: float(np.exp(v)) for g, v in zip(model.groups, model.log_scale.detach().numpy())},
        root_scale=float(height / raw_height),
        rest_error=np.linalg.norm(scaled[human_idx] - target, axis=1),
        human_rest_rot=rest_rot, human_rest_root_pos=scaled[0], robot_rest_root_pos=robot_root,
        robot_rest_points=target,
    )
