"""Stage 2, motion: the G1's root translation, root orientation and joint angles over the whole clip,
optimised together (batched over frames) so that the matched links follow the scaled human's.

The paper gives the objective as matched-link distances "with additional regularization terms to avoid
aggressive behaviors and ensure temporal smoothness", without the terms. Ours is a sum of squares:
- position: weighted squared distance between the G1's matched points and the human's;
- smoothness: squared accelerations of the joints, the root position, and the root rotation's deviation
  from the human pelvis' (finite differences, per s^2);
- floor: squared depth of any foot capsule below z = 0 (made exact afterwards by lifting the root);
- contact: while the capture's foot is planted, the G1 sole's lowest point is pulled onto the floor and
  the sole points on the floor are kept from sliding;
- a weak pull to the G1's standing pose, which settles redundant joints that the targets leave free.

Solver: Levenberg-Marquardt over all frames at once. Every term but skating and smoothness involves one
frame, and those couple a frame to the next two, so the Gauss-Newton matrix is block-banded (29
variables a frame, bandwidth 86) and one LAPACK banded Cholesky solves a step for the whole clip. The
Jacobians are analytic (a revolute joint moves a point p by axis x (p - origin)); a test checks them
against torch autograd. Measured against L-BFGS over the same objective with autograd gradients, LM
reached a lower cost in a fraction of the time (docs/retargeting.md): L-BFGS's one global curvature model
fits thousands of independent per-frame problems badly.
Joint limits are bounds: each step is projected into them, and a joint held at a bound by its gradient
is frozen for that step. Root orientation is a rotation vector applied to a start taken from the human
pelvis, with the exact SO(3) right Jacobian.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import scipy.linalg
import torch
from scipy.spatial import ConvexHull
from threadpoolctl import threadpool_limits

from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, right_jacobian, rotvec_to_matrix, skew
from bfm.retarget.skeletons import SkeletonMap
from bfm.robot import BODY_NAMES, G1, JOINT_NAMES_29

# Joints are kept this far inside their limits, so that a clip stored in float32 still respects them.
LIMIT_MARGIN = 1e-5
NV = 6 + 23  # variables per frame: root position, root rotation vector, the 23 controlled joints
_BAND = 3 * NV - 1  # upper bandwidth of the Gauss-Newton matrix (frames t..t+2 coupled)
_CHUNK = 1024  # frames linearised at once: bounds the Jacobians' memory on long clips
_FLOOR_TOUCH = 0.01  # m: skating counts fully for sole points this close to the floor, fading above


@dataclasses.dataclass(frozen=True)
class MotionWeights:
    """Weights of stage 2's squared terms; each is comparable to metres squared of link error."""

    position: float = 1.0
    joint_accel: float = 2e-7  # per (rad/s^2)^2
    root_accel: float = 2e-6  # per (m/s^2)^2
    rotation_accel: float = 2e-7  # per (rad/s^2)^2 of the root rotation's deviation from the human's
    # Per m^2 of a capsule point's depth below the floor. Not stiffer: points resting on the floor leave
    # the Gauss-Newton model's active set, and a stiff penalty then stalls LM (measured on a G1-shaped
    # capture: stuck at 1.9x the true cost with 1e3, converged with 10). The lift after the fit makes the
    # floor exact; on the two fetched LAFAN1-skeleton captures it moved the root by 3.1 and 7.5 mm at most.
    floor: float = 10.0
    contact_height: float = 10.0  # per m^2 of a planted sole's lowest point above the floor
    skate: float = 0.02  # per (m/s)^2 of a planted sole point's horizontal speed
    pose_prior: float = 1e-5  # per rad^2 away from the standing pose


@dataclasses.dataclass
class MotionProblem:
    fps: float
    targets: np.ndarray  # (T, M, 3) the human's matched joints, scaled, on the G1's floor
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
    seconds: float
    loss: float
    terms: dict[str, float]
    history: list[float]


def sole_hull(points: np.ndarray) -> np.ndarray:
    """The foot capsules' end points that can be lowest: vertices of their hull in the sole's plane."""
    if np.ptp(points[:, 2]) > 1e-9:
        return points  # not coplanar: keep them all
    return points[np.sort(ConvexHull(points[:, :2]).vertices)]


class MotionObjective:
    """Residuals, cost and Gauss-Newton system of stage 2, over x of shape (T, NV)."""

    def __init__(self, problem: MotionProblem, skeleton: SkeletonMap, fk: TorchG1Kinematics,
                 weights: MotionWeights):
        self.p, self.fk, self.w = problem, fk, weights
        self.frames = problem.targets.shape[0]
        self.fps = float(problem.fps)
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
        self.targets = t(problem.targets)
        mw = np.array([m.weight for m in skeleton.matches])
        self.sqrt_match = t(np.sqrt(weights.position * mw / mw.sum()))
        self.init_rot = t(problem.init_root_rot)
        self.planted = torch.as_tensor(np.asarray(problem.contacts, dtype=bool))
        self.default = t(G1.default_joint_pos)
        self.controlled = torch.as_tensor(G1.controlled_in_29)
        points, self.radius = foot_sole_points(str(fk.mjcf_path))
        soles = [sole_hull(p) for p in points]
        self.num_sole = len(soles[0])
        feet = [BODY_NAMES.index(f) for f in G1.feet]
        # All tracked points: matched points first, then each foot's sole points.
        body_of = ([BODY_NAMES.index(m.robot) for m in skeleton.matches]
                   + [b for b in feet for _ in range(self.num_sole)])
        offsets = [m.offset for m in skeleton.matches] + [tuple(p) for sole in soles for p in sole]
        self.bodies = sorted(set(body_of))
        self.point_slot = [self.bodies.index(b) for b in body_of]
        self.point_offset = t(np.array(offsets))
        self.num_match = len(skeleton.matches)
        ancestors = fk.ancestors()[np.array(body_of)][:, G1.controlled_in_29]
        self.point_joint_mask = t(ancestors.astype(np.float64))  # (P, 23)
        self.smooth_weight = t(np.concatenate([np.full(3, weights.root_accel), np.full(3, weights.rotation_accel),
                                               np.full(23, weights.joint_accel)]) * self.fps**4)
        lower, upper = G1.joint_lower + LIMIT_MARGIN, G1.joint_upper - LIMIT_MARGIN
        self.lower = np.concatenate([np.full(6, -np.inf), lower])
        self.upper = np.concatenate([np.full(6, np.inf), upper])
        self._touch = torch.ones(max(self.frames - 1, 0), 2, self.num_sole, dtype=torch.float64)

    def refresh(self, x: np.ndarray) -> None:
        """Fix for the next step how much each sole point's skating counts (1 on the floor, fading within
        a centimetre above), from the current iterate: a reweighted least squares, so that the cost a
        step is judged by is the one its Gauss-Newton model describes."""
        heights = []
        with torch.no_grad():
            xt = torch.as_tensor(x)
            for start in range(0, self.frames, _CHUNK):
                stop = min(start + _CHUNK, self.frames)
                points, _ = self._points(xt[start:stop], self.init_rot[start:stop], jacobian=False)
                heights.append(points[:, self.num_match:, 2].reshape(-1, 2, self.num_sole) - self.radius)
        self._touch = torch.exp(-torch.relu(torch.cat(heights)[:-1]) / _FLOOR_TOUCH)

    # --- variables ----------------------------------------------------------------------------------
    def initial(self) -> np.ndarray:
        joints = np.broadcast_to(self.p.init_joints, (self.frames, G1.num_joints))
        x = np.concatenate([self.p.init_root_pos, np.zeros((self.frames, 3)), joints], axis=1)
        return np.clip(x, self.lower, self.upper)

    def unpack(self, x: torch.Tensor, rot0: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Root position (C, 3), root rotation (C, 3, 3) and the 29 joints (C, 29, wrists 0) of frames x;
        rot0 is their start rotation (default: the first C frames')."""
        rot0 = self.init_rot[: x.shape[0]] if rot0 is None else rot0
        q29 = torch.zeros(x.shape[0], len(JOINT_NAMES_29), dtype=x.dtype).index_copy(1, self.controlled, x[:, 6:])
        return x[:, :3], rot0 @ rotvec_to_matrix(x[:, 3:6]), q29

    # --- per-frame quantities -----------------------------------------------------------------------
    def _points(self, x: torch.Tensor, rot0: torch.Tensor, jacobian: bool):
        """World points (C, P, 3) and, if asked, their Jacobians (C, P, 3, NV)."""
        _, rot, q29 = self.unpack(x, rot0)
        out = self.fk.forward(x[:, :3], rot, q29, bodies=self.bodies, freeze_wrists=True)
        pos, brot = out["body_pos"][:, self.point_slot], out["body_rot"][:, self.point_slot]
        points = pos + (brot @ self.point_offset[..., None])[..., 0]
        if not jacobian:
            return points, None
        chunk, count = points.shape[:2]
        rel = points - x[:, None, :3]
        j_rot = -skew(rel) @ (rot @ right_jacobian(x[:, 3:6]))[:, None]
        # d p / d q_j = a_j x (p - o_j) = -[p]x a_j - a_j x o_j, as one batched matmul for all points.
        axis = out["joint_axis"][:, self.controlled]  # (C, 23, 3)
        moment = torch.cross(axis, out["joint_origin"][:, self.controlled], dim=-1)
        j_q = -skew(points) @ axis.transpose(1, 2)[:, None] - moment.transpose(1, 2)[:, None]
        j_q = j_q * self.point_joint_mask[None, :, None, :]
        eye = torch.eye(3, dtype=x.dtype).expand(chunk, count, 3, 3)
        return points, torch.cat((eye, j_rot, j_q), dim=-1)

    def _frame_residuals(self, points, jac, frames: slice):
        """Per-frame residual rows (C, R) and their Jacobian (C, R, NV), except the (linear) prior."""
        m = self.num_match
        sq = self.sqrt_match[None, :, None]
        rows = [(sq * (points[:, :m] - self.targets[frames])).flatten(1)]
        jrows = [(sq[..., None] * jac[:, :m]).flatten(1, 2)] if jac is not None else []
        height = (points[:, m:, 2] - self.radius).reshape(-1, 2, self.num_sole)
        below = (height < 0).to(points.dtype)
        rows.append((np.sqrt(self.w.floor) * below * -height).flatten(1))
        lowest, k = height.min(-1)
        lifted = (self.planted[frames] & (lowest > 0)).to(points.dtype)
        rows.append(np.sqrt(self.w.contact_height) * lifted * lowest)
        if jac is not None:
            jz = jac[:, m:, 2].reshape(-1, 2, self.num_sole, NV)
            jrows.append((-np.sqrt(self.w.floor) * below[..., None] * jz).flatten(1, 2))
            jlow = torch.gather(jz, 2, k[..., None, None].expand(-1, -1, 1, NV))[:, :, 0]
            jrows.append(np.sqrt(self.w.contact_height) * lifted[..., None] * jlow)
        return torch.cat(rows, 1), (torch.cat(jrows, 1) if jac is not None else None)

    def _skate(self, points, jac, frames: slice):
        """Skating residuals between frames t and t+1 of a chunk, and their Jacobians w.r.t. each frame."""
        m = self.num_match
        sole = points[:, m:].reshape(-1, 2, self.num_sole, 3)
        planted = self.planted[frames]
        both = (planted[1:] & planted[:-1]).to(points.dtype)[..., None]
        touch = self._touch[frames.start:frames.stop - 1]
        scale = (np.sqrt(self.w.skate) * self.fps) * torch.sqrt(both * touch)[..., None]  # (C-1, 2, K, 1)
        res = (scale * (sole[1:, ..., :2] - sole[:-1, ..., :2])).flatten(1)
        if jac is None:
            return res, None, None
        js = jac[:, m:, :2].reshape(-1, 2, self.num_sole, 2, NV)
        return res, (-scale[..., None] * js[:-1]).flatten(1, 3), (scale[..., None] * js[1:]).flatten(1, 3)

    # --- cost and Gauss-Newton system ---------------------------------------------------------------
    def _smooth(self, x: torch.Tensor) -> torch.Tensor:
        return x[2:] - 2 * x[1:-1] + x[:-2]

    def cost_terms(self, x: np.ndarray) -> dict[str, float]:
        xt = torch.as_tensor(x)
        with torch.no_grad():
            terms = {"position": 0.0, "floor": 0.0, "contact_height": 0.0, "skate": 0.0}
            for start in range(0, self.frames, _CHUNK):
                stop = min(start + _CHUNK, self.frames)
                ext = min(stop + 1, self.frames)
                points, _ = self._points(xt[start:ext], self.init_rot[start:ext], jacobian=False)
                res, _ = self._frame_residuals(points[: stop - start], None, slice(start, stop))
                m3, floor = 3 * self.num_match, 2 * self.num_sole
                terms["position"] += float((res[:, :m3] ** 2).sum())
                terms["floor"] += float((res[:, m3:m3 + floor] ** 2).sum())
                terms["contact_height"] += float((res[:, m3 + floor:] ** 2).sum())
                skate, _, _ = self._skate(points, None, slice(start, ext))
                terms["skate"] += float((skate ** 2).sum())
            acc = self._smooth(xt)
            terms["smoothness"] = float((self.smooth_weight * acc**2).sum()) if self.frames >= 3 else 0.0
            terms["pose_prior"] = float(self.w.pose_prior * ((xt[:, 6:] - self.default) ** 2).sum())
        return terms

    def cost(self, x: np.ndarray) -> float:
        return sum(self.cost_terms(x).values())

    def linearize(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Gradient g (T, NV) of the cost / 2 and Gauss-Newton blocks: diagonal (T, NV, NV), first and
        second off-diagonals H[t, t+1] (T-1, NV, NV) and H[t, t+2] (T-2, NV) (diagonal matrices)."""
        xt = torch.as_tensor(x)
        frames = self.frames
        diag = torch.zeros(frames, NV, NV, dtype=xt.dtype)
        off1 = torch.zeros(max(frames - 1, 0), NV, NV, dtype=xt.dtype)
        grad = torch.zeros(frames, NV, dtype=xt.dtype)
        with torch.no_grad():
            for start in range(0, frames, _CHUNK):
                stop = min(start + _CHUNK, frames)
                ext = min(stop + 1, frames)
                points, jac = self._points(xt[start:ext], self.init_rot[start:ext], jacobian=True)
                n = stop - start
                res, jr = self._frame_residuals(points[:n], jac[:n], slice(start, stop))
                diag[start:stop] += jr.transpose(1, 2) @ jr
                grad[start:stop] += (jr.transpose(1, 2) @ res[..., None])[..., 0]
                skate, ja, jb = self._skate(points, jac, slice(start, ext))  # pairs (t, t+1), t in start..ext-2
                pairs = slice(start, ext - 1)
                diag[pairs] += ja.transpose(1, 2) @ ja
                diag[start + 1:ext] += jb.transpose(1, 2) @ jb
                off1[pairs] += ja.transpose(1, 2) @ jb
                grad[pairs] += (ja.transpose(1, 2) @ skate[..., None])[..., 0]
                grad[start + 1:ext] += (jb.transpose(1, 2) @ skate[..., None])[..., 0]
            prior = torch.zeros(NV, dtype=xt.dtype)
            prior[6:] = self.w.pose_prior
            diag += torch.diag(prior)
            grad[:, 6:] += self.w.pose_prior * (xt[:, 6:] - self.default)
            off2 = torch.zeros(max(frames - 2, 0), NV, dtype=xt.dtype)
            if frames >= 3:  # acceleration stencil (1, -2, 1) over frames (t, t+1, t+2)
                acc = self.smooth_weight * self._smooth(xt)
                stencil = (1.0, -2.0, 1.0)
                for i, ci in enumerate(stencil):
                    grad[i:frames - 2 + i] += ci * acc
                    for j, cj in enumerate(stencil):
                        if j == i:
                            diag[i:frames - 2 + i] += torch.diag(ci * cj * self.smooth_weight)
                        elif j == i + 1:
                            off1[i:frames - 2 + i] += torch.diag(ci * cj * self.smooth_weight)
                off2 += self.smooth_weight  # c0 * c2 = 1
        return grad.numpy(), diag.numpy(), off1.numpy(), off2.numpy()


_UPPER = np.triu_indices(NV)  # (a, b) with a <= b: the diagonal block's upper triangle
_ALL = np.indices((NV, NV)).reshape(2, -1)


def _banded(diag: np.ndarray, off1: np.ndarray, off2: np.ndarray) -> np.ndarray:
    """Upper banded storage (for scipy.linalg.solveh_banded): ab[BAND + i - j, j] = H[i, j] for i <= j.
    Filled as its transpose, (column j = frame t, variable b; band offset), where each frame's entries
    are one contiguous block; the transpose is Fortran-ordered, as LAPACK takes it, so it is not copied."""
    frames = diag.shape[0]
    buf = np.zeros((frames, NV, _BAND + 1))
    a, b = _UPPER
    buf[:, b, _BAND + a - b] = diag[:, a, b]  # H[t, t]
    a, b = _ALL
    buf[1:, b, _BAND - NV + a - b] = off1[:, a, b]  # H[t, t + 1], stored in frame t + 1's columns
    buf[2:, :, _BAND - 2 * NV] = off2  # H[t, t + 2], diagonal
    return buf.reshape(frames * NV, _BAND + 1).T


def fit_motion(problem: MotionProblem, skeleton: SkeletonMap, fk: TorchG1Kinematics,
               weights: MotionWeights = MotionWeights(), iterations: int = 30,
               progress: Callable[[int, float], None] | None = None,
               tolerance: float = 2e-3) -> MotionFit:
    """Levenberg-Marquardt on stage 2. ``progress(iteration, cost)``, if given, is called after each
    iteration; it stops when an accepted step lowers the cost by less than ``tolerance`` (relative)."""
    # A banded Cholesky gains little from BLAS threads, and on a busy machine they thrash (measured: 1.4 s
    # a solve with OpenBLAS' threads against 0.05 s with one, 600 frames, 2 loaded cores).
    with threadpool_limits(limits=1, user_api="blas"):
        return _fit_motion(problem, skeleton, fk, weights, iterations, progress, tolerance)


def _fit_motion(problem, skeleton, fk, weights, iterations, progress, tolerance) -> MotionFit:
    objective = MotionObjective(problem, skeleton, fk, weights)
    start = time.perf_counter()
    x = objective.initial()
    lower = np.tile(objective.lower, objective.frames)
    upper = np.tile(objective.upper, objective.frames)
    history, damping, done = [], 1e-4, 0
    for done in range(1, iterations + 1):
        objective.refresh(x)
        cost = objective.cost(x)
        history.append(cost)
        grad, diag, off1, off2 = objective.linearize(x)
        flat_x, flat_g = x.ravel(), grad.ravel()
        # A joint at a bound whose gradient pushes it out stays put this step.
        pinned = ((flat_x <= lower + 1e-12) & (flat_g > 0)) | ((flat_x >= upper - 1e-12) & (flat_g < 0))
        accepted, system = None, _banded(diag, off1, off2)
        for _ in range(4):  # raise the damping only when a backtracking line search finds no decrease
            ab = system.copy(order="F")
            ab[_BAND] += damping * ab[_BAND] + 1e-9
            ab[_BAND, pinned] = 1e12
            step = scipy.linalg.solveh_banded(ab, -np.where(pinned, 0.0, flat_g), lower=False,
                                              overwrite_ab=True, check_finite=False)
            for alpha in (1.0, 0.5, 0.25):
                trial = np.clip(flat_x + alpha * step, lower, upper).reshape(x.shape)
                trial_cost = objective.cost(trial)
                if trial_cost < cost:
                    accepted = (trial, trial_cost, alpha)
                    break
            if accepted:
                break
            damping *= 10.0
        if progress is not None:
            progress(done, cost)
        if accepted is None:
            break
        x, new_cost, alpha = accepted
        damping = max(damping / 3.0, 1e-7) if alpha == 1.0 else damping * 2.0
        if (cost - new_cost) / max(cost, 1e-30) < tolerance:
            break
    objective.refresh(x)
    cost = objective.cost(x)
    history.append(cost)
    seconds = time.perf_counter() - start
    with torch.no_grad():
        root_pos, root_rot, q29 = objective.unpack(torch.as_tensor(x))
    return MotionFit(root_pos=root_pos.numpy().copy(), root_rot=root_rot.numpy().copy(), joint_pos=q29.numpy().copy(),
                     iterations=done, seconds=seconds, loss=cost, terms=objective.cost_terms(x), history=history)
