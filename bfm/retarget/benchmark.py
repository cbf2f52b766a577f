"""The retargeter's measured choices: kinematics (Pinocchio or torch) and stage 2's solver (LM or L-BFGS).

    python -m bfm.retarget.benchmark [--frames 300] [--kinematics-frames 2000]

Single-threaded (torch and BLAS), on a slice of a fetched human capture. Figures: docs/retargeting.md.
"""

from __future__ import annotations

import time

import numpy as np
import pinocchio as pin
import scipy.optimize
import torch
import tyro
from threadpoolctl import threadpool_limits

from bfm.robot import BODY_NAMES


def _timed(fn, repeat: int = 3) -> float:
    best = np.inf
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def kinematics(frames: int) -> dict[str, float]:
    """Microseconds per frame: forward kinematics with Pinocchio (the project's per-frame loop) and the
    batched torch FK (forward; forward + autograd backward); and stage 2's point Jacobians (43 points x
    29 variables) from Pinocchio's frame Jacobians against our batched analytic ones."""
    from scipy.spatial.transform import Rotation

    from bfm.kinematics import G1Kinematics
    from bfm.retarget.kinematics import TorchG1Kinematics
    from bfm.retarget.motion import MotionObjective, MotionWeights
    from bfm.retarget.skeletons import LAFAN1

    problem = _problem(frames)
    fk = TorchG1Kinematics.from_assets()
    objective = MotionObjective(problem, LAFAN1, fk, MotionWeights())
    x = objective.initial() + np.random.default_rng(0).normal(scale=0.1, size=(frames, 29))
    xt = torch.as_tensor(x)
    with torch.no_grad():
        root_pos, root_rot, q29 = (a.numpy() for a in objective.unpack(xt))
    quat = Rotation.from_matrix(root_rot).as_quat(scalar_first=True)
    pk = G1Kinematics.from_assets(freeze_wrists=True)
    out = {"Pinocchio FK, 30 bodies (bfm.kinematics loop)": _timed(lambda: pk.body_poses(root_pos, quat, q29), 1)}
    rp, rr, q = torch.as_tensor(root_pos), torch.as_tensor(root_rot), torch.as_tensor(q29)
    with torch.no_grad():
        out["torch batched FK, 30 bodies"] = _timed(lambda: fk.body_poses(rp, rr, q, freeze_wrists=True))

    def forward_backward():
        qg = q.clone().requires_grad_(True)
        pos, _ = fk.body_poses(rp, rr, qg, freeze_wrists=True)
        pos.sum().backward()

    out["torch batched FK + autograd backward"] = _timed(forward_backward)
    jac_pin = _pinocchio_point_jacobians(pk, objective, x, root_rot)
    out["point Jacobians: Pinocchio frame Jacobians + numpy"] = _timed(
        lambda: _pinocchio_point_jacobians(pk, objective, x, root_rot), 1)
    with torch.no_grad():
        out["point Jacobians: torch, analytic (stage 2's)"] = _timed(
            lambda: objective._points(xt, objective.init_rot, jacobian=True))
        jac_torch = objective._points(xt, objective.init_rot, jacobian=True)[1].numpy()
    if np.abs(jac_pin - jac_torch).max() > 1e-9:
        raise AssertionError("the two Jacobians disagree")
    return {k: v / frames * 1e6 for k, v in out.items()}


def _pinocchio_point_jacobians(pk, objective, x: np.ndarray, root_rot: np.ndarray) -> np.ndarray:
    """Stage 2's (T, P, 3, 29) Jacobians from Pinocchio: frame Jacobians (LOCAL_WORLD_ALIGNED) of the
    points' bodies, moved to each point and to stage 2's variables (world root position, rotation
    vector through the right Jacobian, controlled joints)."""
    from bfm.retarget.kinematics import right_jacobian, skew
    from bfm.robot import G1

    model, data = pk.model, pk.data
    frames = x.shape[0]
    fids = [model.getFrameId(BODY_NAMES[b], pin.BODY) for b in objective.bodies]
    q29 = np.zeros((frames, 29))
    q29[:, G1.controlled_in_29] = x[:, 6:]
    jac = np.empty((frames, len(fids), 6, model.nv))
    pos = np.empty((frames, len(fids), 3))
    rot = np.empty((frames, len(fids), 3, 3))
    from scipy.spatial.transform import Rotation

    quat = Rotation.from_matrix(root_rot).as_quat(scalar_first=True)
    for t in range(frames):
        config = pk.configuration(x[t, :3], quat[t], q29[t])
        pin.computeJointJacobians(model, data, config)
        pin.updateFramePlacements(model, data)
        for i, f in enumerate(fids):
            jac[t, i] = pin.getFrameJacobian(model, data, f, pin.LOCAL_WORLD_ALIGNED)
            pos[t, i], rot[t, i] = data.oMf[f].translation, data.oMf[f].rotation
    slot = np.array(objective.point_slot)
    body_jac, offsets = jac[:, slot], objective.point_offset.numpy()
    lever = np.einsum("tpij,pj->tpi", rot[:, slot], offsets)
    linear = body_jac[:, :, :3] - np.einsum("tpij,tpjk->tpik", skew(torch.as_tensor(lever)).numpy(), body_jac[:, :, 3:])
    out = np.empty(linear.shape[:3] + (29,))
    out[..., :3] = np.einsum("tpij,tkj->tpik", linear[..., :3], root_rot)  # base velocity is in the base frame
    out[..., 3:6] = np.einsum("tpij,tjk->tpik", linear[..., 3:6], right_jacobian(torch.as_tensor(x[:, 3:6])).numpy())
    out[..., 6:] = linear[..., pk._q_index[G1.controlled_in_29] - 1]  # nv index = nq index - 1 (quaternion)
    return out


def _problem(frames: int, start: int = 300):
    from bfm.assets import fetch_human_bvh
    from bfm.retarget.bvh import parse_bvh
    from bfm.retarget.human import from_bvh
    from bfm.retarget.kinematics import TorchG1Kinematics
    from bfm.retarget.pipeline import RetargetConfig, build_problem
    from bfm.retarget.shape import fit_shape
    from bfm.retarget.skeletons import LAFAN1

    bvh = parse_bvh(fetch_human_bvh(progress=False)[0])
    human = from_bvh(bvh).slice(start, start + frames)
    shape = fit_shape(human, LAFAN1, TorchG1Kinematics.from_assets())
    return build_problem(human, LAFAN1, shape, RetargetConfig())


def solvers(frames: int) -> dict[str, dict[str, float]]:
    """Stage 2 on the same objective: LM with the banded solve, and L-BFGS-B with autograd gradients."""
    from bfm.retarget.kinematics import TorchG1Kinematics
    from bfm.retarget.motion import MotionObjective, MotionWeights, fit_motion
    from bfm.retarget.skeletons import LAFAN1

    fk = TorchG1Kinematics.from_assets()
    problem = _problem(frames)
    objective = MotionObjective(problem, LAFAN1, fk, MotionWeights())

    def score(x: np.ndarray) -> tuple[float, float]:
        objective.refresh(x)
        with torch.no_grad():
            points, _ = objective._points(torch.as_tensor(x), objective.init_rot, jacobian=False)
        err = np.linalg.norm(points[:, : objective.num_match].numpy() - problem.targets, axis=-1).mean()
        return objective.cost(x), float(err)

    out = {}
    start = time.perf_counter()
    fit = fit_motion(problem, LAFAN1, fk, MotionWeights())
    seconds = time.perf_counter() - start
    x_lm = np.concatenate([fit.root_pos, np.zeros((frames, 3)), fit.joint_pos[:, objective.controlled.numpy()]], 1)
    # The root rotation of the fit is stored as a matrix; rebuild its rotation vector for scoring.
    from scipy.spatial.transform import Rotation

    x_lm[:, 3:6] = Rotation.from_matrix(np.einsum("tji,tjk->tik", problem.init_root_rot, fit.root_rot)).as_rotvec()
    cost, err = score(x_lm)
    out["Levenberg-Marquardt (ours)"] = {"seconds": seconds, "iterations": fit.iterations, "cost": cost,
                                         "mean_link_error_m": err}
    objective.refresh(objective.initial())
    lower, upper = np.tile(objective.lower, frames), np.tile(objective.upper, frames)

    def fun(flat):
        xt = torch.as_tensor(flat.reshape(frames, -1)).requires_grad_(True)
        points, _ = objective._points(xt, objective.init_rot, jacobian=False)
        res, _ = objective._frame_residuals(points, None, slice(0, frames))
        skate, _, _ = objective._skate(points, None, slice(0, frames))
        loss = (res**2).sum() + (skate**2).sum() + (objective.smooth_weight * objective._smooth(xt) ** 2).sum()
        loss = loss + objective.w.pose_prior * ((xt[:, 6:] - objective.default) ** 2).sum()
        loss.backward()
        return float(loss.detach()), xt.grad.numpy().ravel()

    for budget in (1.0, 4.0):
        start = time.perf_counter()
        result = scipy.optimize.minimize(
            fun, objective.initial().ravel(), jac=True, method="L-BFGS-B", bounds=scipy.optimize.Bounds(lower, upper),
            options={"maxiter": 100000, "maxfun": 100000, "ftol": 0, "gtol": 0},
            callback=_deadline(start + budget * seconds))
        elapsed = time.perf_counter() - start
        cost, err = score(result.x.reshape(frames, -1))
        out[f"L-BFGS-B + autograd, {budget:g}x LM's time"] = {"seconds": elapsed, "iterations": int(result.nit),
                                                              "cost": cost, "mean_link_error_m": err}
        objective.refresh(objective.initial())
    return out


def _deadline(when: float):
    def callback(intermediate_result):
        if time.perf_counter() > when:
            raise StopIteration

    return callback


def main(frames: int = 300, kinematics_frames: int = 2000) -> None:
    """Kinematics speed per frame and the stage 2 solvers compared on a fetched human capture.

    Args:
        frames: Frames of the capture for the solver comparison.
        kinematics_frames: Frames timed per kinematics implementation.
    """
    torch.set_num_threads(1)
    with threadpool_limits(limits=1, user_api="blas"):
        print(f"kinematics, microseconds per frame ({kinematics_frames} frames, {len(BODY_NAMES)} bodies):")
        for name, us in kinematics(kinematics_frames).items():
            print(f"  {name:52s} {us:8.1f}")
        print(f"stage 2 solvers on {frames} frames of a fetched human capture:")
        for name, row in solvers(frames).items():
            print(f"  {name:36s} {row['seconds']:7.2f} s  {row['iterations']:5d} it  cost {row['cost']:.4f}  "
                  f"mean link error {row['mean_link_error_m'] * 100:.2f} cm")


if __name__ == "__main__":
    tyro.cli(main)
