"""Stage 2, motion: the G1's root translation, root orientation and joint angles over the whole clip,
optimised together (batched over frames) so the matched links follow the scaled human's.

The paper gives the objective as matched-link distances "with additional regularization terms to avoid
aggressive behaviors and ensure temporal smoothness", without the terms. Ours, each a mean over frames:
- position: weighted squared distance between the G1's matched points and the human's (m^2);
- smoothness: squared accelerations of joints, root position and root rotation (finite differences);
- floor: squared depth of any foot capsule below z = 0, weighted heavily;
- contact: while the capture's foot is planted, the G1 sole's lowest point is pulled onto the floor and
  the sole points near the floor are kept from sliding;
- a weak pull to the G1's standing pose, which settles redundant joints the targets leave free.
Joint limits are not a penalty: they are bounds of the L-BFGS-B solver, so every iterate respects them.
Root orientation is a rotation vector applied to a start taken from the human's pelvis, so it has no
singularity near the solution.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import scipy.optimize
import torch

from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, points_on_bodies, rotvec_to_matrix
from bfm.retarget.skeletons import SkeletonMap
from bfm.robot import BODY_NAMES, G1, JOINT_NAMES_29

# Joints are kept this far inside their limits, so that a clip stored in float32 still respects them.
LIMIT_MARGIN = 1e-5


@dataclasses.dataclass(frozen=True)
class MotionWeights:
    """Weights of stage 2's terms (see the module docstring); units make each comparable to m^2."""

    position: float = 1.0
    joint_accel: float = 2e-7  # per (rad/s^2)^2
    root_accel: float = 2e-6  # per (m/s^2)^2
    rotation_accel: float = 2e-7  # per (1/s^2)^2 of the rotation matrix' entries
    floor: float = 1e3  # per m^2 of penetration
    contact_height: float = 10.0  # per m^2 of the planted sole's height
    skate: float = 0.05  # per (m/s)^2 of a planted sole point's horizontal speed
    pose_prior: float = 1e-4  # per rad^2 away from the standing pose


@dataclasses.dataclass
class MotionProblem:
    fps: float
    targets: np.ndarray  # (T, M, 3) the human's matched joints, scaled, floor-aligned
    contacts: np.ndarray  # (T, 2) bool, feet planted in the capture (G1.feet order)
    init_root_pos: np.ndarray  # (T, 3)
    init_root_rot: np.ndarray  # (T, 3, 3)
    init_joints: np.ndarray  # (23,) or (T, 23) in G1.joint_names order


@dataclasses.dataclass
class MotionFit:
    root_pos: np.ndarray  # (T, 3)
    root_rot: np.ndarray  # (T, 3, 3)
    joint_pos: np.ndarray  # (T, 29) wrists 0
    iterations: int
    evaluations: int
    seconds: float
    loss: float
    terms: dict[str, float]


class MotionObjective:
    """The stage 2 loss and its gradient over the flat variable vector (root pos | rotvec | 23 joints)."""

    def __init__(self, problem: MotionProblem, skeleton: SkeletonMap, fk: TorchG1Kinematics, weights: MotionWeights):
        self.p, self.fk, self.w = problem, fk, weights
        self.frames = problem.targets.shape[0]
        as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float64)  # noqa: E731
        self.targets = as_t(problem.targets)
        mw = np.array([m.weight for m in skeleton.matches])
        self.match_weight = as_t(mw / mw.sum())
        self.init_rot = as_t(problem.init_root_rot)
        self.contacts = torch.as_tensor(problem.contacts, dtype=torch.bool)
        self.default = as_t(G1.default_joint_pos)
        self.controlled = torch.as_tensor(G1.controlled_in_29)
        feet = [BODY_NAMES.index(f) for f in G1.feet]
        matched = [BODY_NAMES.index(m.robot) for m in skeleton.matches]
        self.bodies = sorted(set(feet) | set(matched))
        self.feet_slot = [self.bodies.index(b) for b in feet]
        self.match_slot = [self.bodies.index(b) for b in matched]
        self.match_offset = as_t(np.array([m.offset for m in skeleton.matches]))
        points, self.radius = foot_sole_points(str(fk.mjcf_path))
        self.sole_points = as_t(points)

    # --- variables ----------------------------------------------------------------------------------
    def initial(self) -> np.ndarray:
        joints = np.broadcast_to(self.p.init_joints, (self.frames, G1.num_joints))
        lower, upper = self.bounds_arrays()
        joints = np.clip(joints, lower, upper)
        return np.concatenate([self.p.init_root_pos, np.zeros((self.frames, 3)), joints], axis=1).ravel()

    @staticmethod
    def bounds_arrays() -> tuple[np.ndarray, np.ndarray]:
        return G1.joint_lower + LIMIT_MARGIN, G1.joint_upper - LIMIT_MARGIN

    def bounds(self) -> scipy.optimize.Bounds:
        lower, upper = self.bounds_arrays()
        free = np.full(6, np.inf)
        return scipy.optimize.Bounds(np.tile(np.concatenate([-free, lower]), self.frames),
                                     np.tile(np.concatenate([free, upper]), self.frames))

    def unpack(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        x = x.reshape(self.frames, 6 + G1.num_joints)
        root_pos, rotvec, joints = x[:, :3], x[:, 3:6], x[:, 6:]
        root_rot = self.init_rot @ rotvec_to_matrix(rotvec)
        q29 = torch.zeros(self.frames, len(JOINT_NAMES_29), dtype=x.dtype)
        q29 = q29.index_copy(1, self.controlled, joints)
        return root_pos, root_rot, q29

    # --- loss ---------------------------------------------------------------------------------------
    def terms(self, x: torch.Tensor) -> dict[str, torch.Tensor]:
        w, fps = self.w, self.p.fps
        root_pos, root_rot, q29 = self.unpack(x)
        pos, rot = self.fk.body_poses(root_pos, root_rot, q29, bodies=self.bodies, freeze_wrists=True)
        ms = self.match_slot
        points = pos[:, ms] + (rot[:, ms] @ self.match_offset[..., None])[..., 0]
        err = ((points - self.targets) ** 2).sum(-1)
        out = {"position": w.position * (err * self.match_weight).sum(-1).mean()}
        if self.frames >= 3:
            accel = lambda a: (a[2:] - 2 * a[1:-1] + a[:-2]) * fps**2  # noqa: E731
            out["joint_accel"] = w.joint_accel * (accel(q29[:, self.controlled]) ** 2).sum(-1).mean()
            out["root_accel"] = w.root_accel * (accel(root_pos) ** 2).sum(-1).mean()
            out["rotation_accel"] = w.rotation_accel * (accel(root_rot) ** 2).sum((-1, -2)).mean()
        sole = points_on_bodies(pos[:, self.feet_slot], rot[:, self.feet_slot], self.sole_points)  # (T, 2, K, 3)
        height = sole[..., 2] - self.radius
        out["floor"] = w.floor * (torch.relu(-height) ** 2).sum((-1, -2)).mean()
        lowest = height.min(-1).values  # (T, 2)
        planted = self.contacts.to(x.dtype)
        out["contact_height"] = w.contact_height * (planted * torch.relu(lowest) ** 2).sum(-1).mean()
        if self.frames >= 2:
            both = (self.contacts[1:] & self.contacts[:-1]).to(x.dtype)[..., None]
            speed2 = (((sole[1:, ..., :2] - sole[:-1, ..., :2]) * fps) ** 2).sum(-1)
            near = torch.exp(-torch.relu(height[:-1]) / 0.01).detach()  # points on the floor count fully
            out["skate"] = w.skate * (both * near * speed2).sum((-1, -2)).mean()
        out["pose_prior"] = w.pose_prior * ((q29[:, self.controlled] - self.default) ** 2).sum(-1).mean()
        return out

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        xt = torch.as_tensor(x, dtype=torch.float64).requires_grad_(True)
        loss = sum(self.terms(xt).values())
        loss.backward()
        return float(loss.detach()), xt.grad.numpy().astype(np.float64)


def fit_motion(problem: MotionProblem, skeleton: SkeletonMap, fk: TorchG1Kinematics,
               weights: MotionWeights = MotionWeights(), iterations: int = 400, progress=None) -> MotionFit:
    """Solve stage 2 with L-BFGS-B. ``progress`` (a tqdm bar, or None) advances once per iteration."""
    objective = MotionObjective(problem, skeleton, fk, weights)
    start = time.perf_counter()
    calls = [0]

    def fun(x):
        calls[0] += 1
        return objective(x)

    def callback(*_):
        if progress is not None:
            progress.update(1)

    result = scipy.optimize.minimize(
        fun, objective.initial(), jac=True, method="L-BFGS-B", bounds=objective.bounds(), callback=callback,
        options={"maxiter": iterations, "maxcor": 20, "ftol": 1e-13, "gtol": 1e-10, "maxfun": 3 * iterations},
    )
    seconds = time.perf_counter() - start
    with torch.no_grad():
        xt = torch.as_tensor(result.x, dtype=torch.float64)
        root_pos, root_rot, q29 = objective.unpack(xt)
        terms = {k: float(v) for k, v in objective.terms(xt).items()}
    return MotionFit(root_pos=root_pos.numpy(), root_rot=root_rot.numpy(), joint_pos=q29.numpy(),
                     iterations=int(result.nit), evaluations=calls[0], seconds=seconds, loss=float(result.fun),
                     terms=terms)
