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
import scipy.optimize
import torch
from scipy.spatial.transform import Rotation

from bfm.retarget.human import HumanMotion
from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, points_on_bodies, right_jacobian, skew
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


class _HumanRestModel:
    """The human skeleton in one pose with grouped bone scales, and the Jacobian of its joint positions.

    Parameters (flat): a rotation vector per joint applied after its starting rotation (the root's is its
    world rotation), the root position, and one log scale per group; bones outside every group take
    the mean log scale."""

    def __init__(self, human: HumanMotion, skeleton: SkeletonMap, start_rot: np.ndarray, start_scale: float):
        self.parents = [int(p) for p in human.parents]
        self.offsets = human.rest_offsets.copy()
        self.start_rot = start_rot
        self.groups = list(skeleton.scale_groups)
        self.group_of = np.full(len(self.parents), -1)
        for g, joints in enumerate(skeleton.scale_groups.values()):
            for joint in joints:
                self.group_of[human.index(joint)] = g
        count = len(self.parents)
        self.flat0 = np.concatenate([np.zeros(3 * count + 3), np.full(len(self.groups), np.log(start_scale))])
        # ancestors[k, j]: joint j is a strict ancestor of joint k
        self.ancestors = np.zeros((count, count), dtype=bool)
        for k in range(count):
            j = self.parents[k]
            while j >= 0:
                self.ancestors[k, j] = True
                j = self.parents[j]

    def unpack(self, flat: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        count = len(self.parents)
        return flat[: 3 * count].reshape(count, 3), flat[3 * count: 3 * count + 3], flat[3 * count + 3:]

    def bone_scale(self, flat: np.ndarray) -> np.ndarray:
        logs = self.unpack(flat)[2]
        return np.exp(np.append(logs, logs.mean())[self.group_of])

    def forward(self, flat: np.ndarray, scaled: bool = True):
        """Joint positions (J, 3), world rotations (J, 3, 3), local rotations and the scaled offsets."""
        rotvec, root, _ = self.unpack(flat)
        local = self.start_rot @ Rotation.from_rotvec(rotvec).as_matrix()
        offsets = self.offsets * (self.bone_scale(flat)[:, None] if scaled else 1.0)
        world, pos = np.empty_like(local), np.empty((len(self.parents), 3))
        for j, p in enumerate(self.parents):
            if p < 0:
                world[j], pos[j] = local[j], root
            else:
                world[j] = world[p] @ local[j]
                pos[j] = pos[p] + world[p] @ offsets[j]
        return pos, world, offsets

    def jacobian(self, flat: np.ndarray, joints: list[int]) -> np.ndarray:
        """d positions[joints] / d flat, (3 len(joints), len(flat))."""
        rotvec, _, logs = self.unpack(flat)
        pos, world, offsets = self.forward(flat)
        count, groups = len(self.parents), len(self.groups)
        jac = np.zeros((len(joints), 3, len(flat)))
        frame_jr = world @ right_jacobian(torch.as_tensor(rotvec)).numpy()  # (J, 3, 3)
        bone = np.zeros((count, 3))  # each bone's world vector
        for j, p in enumerate(self.parents):
            if p >= 0:
                bone[j] = world[p] @ offsets[j]
        cross = skew(torch.as_tensor(pos[:, None] - pos[None])).numpy()  # [p_k - p_j]x, (J, J, 3, 3)
        for row, k in enumerate(joints):
            jac[row, :, 3 * count: 3 * count + 3] = np.eye(3)
            for j in np.flatnonzero(self.ancestors[k]):
                jac[row, :, 3 * j: 3 * j + 3] = -cross[k, j] @ frame_jr[j]
            for i in np.append(np.flatnonzero(self.ancestors[k]), k):
                if self.parents[i] < 0:
                    continue
                g = self.group_of[i]
                if g >= 0:
                    jac[row, :, 3 * count + 3 + g] += bone[i]
                else:
                    jac[row, :, 3 * count + 3:] += bone[i][:, None] / groups
        return jac.reshape(3 * len(joints), len(flat))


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
    zero = dataclasses.replace(human.slice(0, 1),
                               rotations=np.broadcast_to(np.eye(3), human.rotations[:1].shape).copy())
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


def fit_shape(human: HumanMotion, skeleton: SkeletonMap, fk: TorchG1Kinematics, iterations: int = 100) -> ShapeFit:
    robot_root, target = robot_rest(fk, skeleton)
    weight = np.array([m.weight for m in skeleton.matches])
    human_idx = [human.index(m.human) for m in skeleton.matches]
    start_rot, start_scale = _starting_pose(human, human_idx, target, weight)
    model = _HumanRestModel(human, skeleton, start_rot, start_scale)
    count, groups = len(model.parents), len(model.groups)
    flat = model.flat0.copy()
    w = weight / weight.sum()  # start with the matched points' centroids together
    flat[3 * count: 3 * count + 3] = (w[:, None] * (target - model.forward(flat)[0][human_idx])).sum(0)
    sqrt_w = np.sqrt(w)[:, None]
    centre = np.eye(groups) - 1.0 / groups

    def fun(x: np.ndarray, prior: float) -> np.ndarray:
        rotvec, _, logs = model.unpack(x)
        return np.concatenate(((sqrt_w * (model.forward(x)[0][human_idx] - target)).ravel(),
                               np.sqrt(prior * _POSE_PRIOR) * rotvec[1:].ravel(),
                               np.sqrt(prior * _SCALE_PRIOR) * (centre @ logs)))

    def jac(x: np.ndarray, prior: float) -> np.ndarray:
        positions = np.repeat(sqrt_w, 3)[:, None] * model.jacobian(x, human_idx)
        pose = np.zeros((3 * (count - 1), len(x)))
        pose[:, 3:3 * count] = np.sqrt(prior * _POSE_PRIOR) * np.eye(3 * (count - 1))
        scale = np.zeros((groups, len(x)))
        scale[:, 3 * count + 3:] = np.sqrt(prior * _SCALE_PRIOR) * centre
        return np.concatenate((positions, pose, scale))

    # Two passes: with the priors, which pick the natural solution where the links leave a choice, then
    # with them 100 times weaker, so they cost the fit nothing measurable where it is exact.
    for prior in (1.0, 0.01):
        flat = scipy.optimize.least_squares(fun, flat, jac=jac, args=(prior,), method="lm", xtol=1e-12,
                                            ftol=1e-12, gtol=1e-12, max_nfev=iterations).x
    scaled = model.forward(flat)[0]
    unscaled = model.forward(flat, scaled=False)[0]
    bone_scale = model.bone_scale(flat)
    rest_rot = model.start_rot @ Rotation.from_rotvec(model.unpack(flat)[0]).as_matrix()
    bone_scale[0] = 1.0
    root = human.index(skeleton.root)
    ankles = [human.index(skeleton.left_foot[0]), human.index(skeleton.right_foot[0])]
    height = scaled[root, 2] - scaled[ankles, 2].mean()
    raw_height = unscaled[root, 2] - unscaled[ankles, 2].mean()
    return ShapeFit(
        skeleton=skeleton, bone_scale=bone_scale,
        group_scale={g: float(np.exp(v)) for g, v in zip(model.groups, model.unpack(flat)[2], strict=True)},
        root_scale=float(height / raw_height),
        rest_error=np.linalg.norm(scaled[human_idx] - target, axis=1),
        human_rest_rot=rest_rot, human_rest_root_pos=scaled[0], robot_rest_root_pos=robot_root,
        robot_rest_points=target,
    )
