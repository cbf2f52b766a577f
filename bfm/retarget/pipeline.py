"""Human capture in, G1 clip out: parse, fit the shape (stage 1), build the targets, fit the motion
(stage 2), clear the floor, measure. ``retarget_bvh`` is what the CLI and the studio's upload call.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import scipy.ndimage
import torch
from scipy.spatial.transform import Rotation

from bfm.motion.clip import ClipError, MotionClip
from bfm.retarget.bvh import BvhError, parse_bvh
from bfm.retarget.human import HumanMotion, Units, UpAxis, from_bvh
from bfm.retarget.kinematics import TorchG1Kinematics
from bfm.retarget.motion import MotionProblem, MotionWeights, fit_motion
from bfm.retarget.report import LOW_FOOT, RetargetReport, jerk, link_errors, skating, sole_heights
from bfm.retarget.shape import ShapeFit, fit_shape, match_points
from bfm.retarget.skeletons import SkeletonMap, resolve_skeleton
from bfm.robot import G1

_FLAT_FOOT_PERCENTILE = 5  # a foot joint's height this low in the clip is taken as the foot flat on the floor
_LIFT_WINDOW = 3  # frames each side over which the floor-clearing lift is smoothed


@dataclasses.dataclass(frozen=True)
class RetargetConfig:
    """How to read the capture and how to fit it. The defaults suit LAFAN1-style captures."""

    skeleton: str = "auto"  # a mapping table's name (bfm.retarget.skeletons), a .json map, or auto
    units: Units = "auto"
    up: UpAxis = "y"
    name: str | None = None  # the clip's name (default: the file's stem)
    start: int = 0  # first frame of the capture to use
    stop: int | None = None  # one past the last frame (default: the end)
    iterations: int = 25  # stage 2 Levenberg-Marquardt iterations at most (it stops earlier once converged)
    recenter: bool = True  # start the clip at x = y = 0
    contact_speed: float = 0.3  # m/s: a foot joint slower than this (after scaling) may be planted
    contact_height: float = 0.04  # m above its flat-foot height: a foot joint lower than this may be planted
    weights: MotionWeights = MotionWeights()
    progress: bool = False  # a tqdm bar over stage 2's iterations on stderr


Progress = Callable[[int, int], None]  # (stage 2 iterations done, at most), e.g. for a job's progress bar


def retarget_bvh(source: str | bytes | Path, config: RetargetConfig | None = None,
                 kinematics: TorchG1Kinematics | None = None,
                 on_progress: Progress | None = None) -> tuple[MotionClip, RetargetReport]:
    """Retarget a BVH capture (a path, or the file's bytes or text) to the G1.

    Returns the clip in the project's format and the report. Raises BvhError (a ClipError) naming the
    problem for a malformed file or an unknown skeleton. ``on_progress`` is called after each stage-2
    iteration (stage 2 is nearly all the time)."""
    config = config or RetargetConfig()
    bvh = parse_bvh(source, name=config.name)
    where = f"BVH '{bvh.name}'"
    skeleton = resolve_skeleton(config.skeleton, bvh.names, where)
    stop = bvh.num_frames if config.stop is None else min(config.stop, bvh.num_frames)
    if stop - config.start < 2:
        raise BvhError(f"{where}: frames {config.start}..{stop} leave fewer than 2 frames to retarget")
    bvh = dataclasses.replace(bvh, motion=bvh.motion[config.start:stop])  # convert only what is used
    human = from_bvh(bvh, units=config.units, up=config.up)
    return retarget_human(human, skeleton, dataclasses.replace(config, start=0, stop=None), kinematics, on_progress)


def retarget_human(human: HumanMotion, skeleton: SkeletonMap, config: RetargetConfig,
                   kinematics: TorchG1Kinematics | None = None,
                   on_progress: Progress | None = None) -> tuple[MotionClip, RetargetReport]:
    """Both stages on a human motion (from a BVH, or any other source that builds a HumanMotion)."""
    if human.index(skeleton.root) != 0:
        raise ClipError(f"'{human.name}': the map's root '{skeleton.root}' is not the skeleton's root "
                        f"'{human.names[0]}'")
    stop = human.num_frames if config.stop is None else min(config.stop, human.num_frames)
    if stop - config.start < 2:
        raise ClipError(f"'{human.name}': frames {config.start}..{stop} leave fewer than 2 frames to retarget")
    human = human.slice(config.start, stop)
    fk = kinematics or TorchG1Kinematics.from_assets()
    t0 = time.perf_counter()
    shape = fit_shape(human, skeleton, fk)
    stage1 = time.perf_counter() - t0
    problem = build_problem(human, skeleton, shape, config)

    bar = None
    if config.progress:
        from tqdm import tqdm

        bar = tqdm(total=config.iterations, desc=f"retarget {human.name}: stage 2", unit="it", file=sys.stderr,
                   leave=False)

    def progress(done: int, cost: float) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{cost:.4g}")
        if on_progress is not None:
            on_progress(done, config.iterations)

    try:
        fit = fit_motion(problem, skeleton, fk, config.weights, config.iterations, progress=progress)
    finally:
        if bar is not None:
            bar.close()

    # Clear the floor exactly: lift the root wherever a foot capsule is below z = 0 (the floor term leaves
    # millimetres; the lift is reported), by a smooth envelope of the needed lift so that it adds no jerk.
    _, height = sole_heights(fk, fit.root_pos, fit.root_rot, fit.joint_pos)
    needed = np.maximum(-height.min(axis=(1, 2)), 0.0)
    lift = smooth_envelope(np.where(needed > 0, needed + 1e-6, 0.0), _LIFT_WINDOW)  # +1 um survives float32
    root_pos = fit.root_pos.copy()
    root_pos[:, 2] += lift
    quat = Rotation.from_matrix(fit.root_rot).as_quat(scalar_first=True)
    clip = MotionClip(name=config.name or human.name, fps=human.fps, root_pos=root_pos, root_quat=quat,
                      joint_pos=fit.joint_pos,
                      source=f"retargeted to the G1 by bfm.retarget from {human.source} (map '{skeleton.name}')")
    report = measure(clip, problem, skeleton, shape, fk, stage1, fit, lift)
    return clip, report


def smooth_envelope(x: np.ndarray, half: int) -> np.ndarray:
    """A smooth curve never below x: the moving average of x's moving maximum over the same window
    (each average includes the maximum over a window that contains the frame itself)."""
    size = 2 * half + 1
    peak = scipy.ndimage.maximum_filter1d(x, size=size, mode="nearest")
    return scipy.ndimage.uniform_filter1d(peak, size=size, mode="nearest")


def build_problem(human: HumanMotion, skeleton: SkeletonMap, shape: ShapeFit, config: RetargetConfig) -> MotionProblem:
    """The scaled human's matched joints on the G1's floor, the capture's foot contacts, and a start."""
    positions = human.positions(shape.bone_scale, shape.root_scale)  # (T, J, 3)
    match_idx = [human.index(m.human) for m in skeleton.matches]
    # Put the human's flat feet at the G1's flat-foot heights (one vertical shift for the clip).
    foot_joints = [*skeleton.left_foot, *skeleton.right_foot]
    flat = {j: np.percentile(positions[:, human.index(j), 2], _FLAT_FOOT_PERCENTILE) for j in foot_joints}
    robot_height = {m.human: shape.robot_rest_points[i, 2] for i, m in enumerate(skeleton.matches)}
    shifts = [robot_height[j] - flat[j] for j in foot_joints if j in robot_height]
    shift = float(np.mean(shifts)) if shifts else -min(flat.values())
    positions[..., 2] += shift
    if config.recenter:
        positions[..., :2] -= positions[0, 0, :2]
    rest_height = {j: robot_height.get(j, flat[j] + shift) for j in foot_joints}
    contacts = detect_contacts(positions, human, skeleton, rest_height, config)

    # Start: the G1 pelvis follows the human pelvis, turned by their relative rotation at rest.
    root_world = human.rotations[:, 0]
    init_rot = root_world @ shape.human_rest_rot[0].T
    offset = shape.robot_rest_root_pos - shape.human_rest_root_pos  # in the rest (= G1 pelvis) frame
    init_pos = positions[:, 0] + init_rot @ offset
    return MotionProblem(fps=human.fps, targets=positions[:, match_idx], contacts=contacts,
                         init_root_pos=init_pos, init_root_rot=init_rot, init_joints=G1.default_joint_pos)


def detect_contacts(positions: np.ndarray, human: HumanMotion, skeleton: SkeletonMap,
                    rest_height: dict[str, float], config: RetargetConfig) -> np.ndarray:
    """(T, 2) planted feet: any joint of the foot both slow and near its flat-foot height."""
    out = np.zeros((positions.shape[0], 2), dtype=bool)
    for f, joints in enumerate((skeleton.left_foot, skeleton.right_foot)):
        for joint in joints:
            p = positions[:, human.index(joint)]
            speed = np.linalg.norm(np.gradient(p, 1.0 / human.fps, axis=0), axis=-1)
            out[:, f] |= (speed < config.contact_speed) & (p[:, 2] < rest_height[joint] + config.contact_height)
        out[:, f] = _drop_flicker(out[:, f])
    return out


def _drop_flicker(mask: np.ndarray) -> np.ndarray:
    """Fill one-frame gaps, then remove one-frame contacts (edges padded with their own values)."""
    padded = np.pad(mask, 2, mode="edge")
    cleaned = scipy.ndimage.binary_opening(scipy.ndimage.binary_closing(padded))
    return cleaned[2:-2]


def measure(clip: MotionClip, problem: MotionProblem, skeleton: SkeletonMap, shape: ShapeFit,
            fk: TorchG1Kinematics, stage1_seconds: float, fit, lift: np.ndarray) -> RetargetReport:
    """The report, on the clip as stored (float32)."""
    root_pos = clip.root_pos.astype(np.float32).astype(np.float64)
    quat = clip.root_quat.astype(np.float32).astype(np.float64)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    root_rot = Rotation.from_quat(quat, scalar_first=True).as_matrix()
    joints = clip.joint_pos.astype(np.float32).astype(np.float64)
    controlled = joints[:, G1.controlled_in_29]
    violations = int(((controlled < G1.joint_lower) | (controlled > G1.joint_upper)).sum())
    violations += int((np.abs(np.delete(joints, G1.controlled_in_29, axis=1)) > 0).sum())  # wrists must be 0
    with torch.no_grad():
        points = match_points(fk, skeleton, torch.as_tensor(root_pos), torch.as_tensor(root_rot),
                              torch.as_tensor(joints)).numpy()
    errors = link_errors(points, problem.targets, skeleton)
    sole, height = sole_heights(fk, root_pos, root_rot, joints)
    depth = np.maximum(-height.min(axis=(1, 2)), 0.0)
    low = height.min(-1) < LOW_FOOT
    return RetargetReport(
        name=clip.name, source=clip.source, skeleton=skeleton.name, frames=clip.num_frames, fps=clip.fps,
        rest_error_m=shape.mean_rest_error, group_scales=shape.group_scale, root_scale=shape.root_scale,
        stage1_seconds=stage1_seconds,
        mean_link_error_m=errors["mean"], p95_link_error_m=errors["p95"], max_link_error_m=errors["max"],
        link_error_m=errors["per_link"], joint_limit_violations=violations,
        foot_penetration_max_m=float(depth.max()), foot_penetration_mean_m=float(depth.mean()),
        lift_max_m=float(lift.max()), contact_fraction=float(problem.contacts.mean()),
        foot_skating_mps=skating(sole, height, problem.contacts, clip.fps),
        foot_skating_low_mps=skating(sole, height, low, clip.fps),
        jerk_joint=jerk(controlled, clip.fps), jerk_link=jerk(points, clip.fps),
        target_jerk_link=jerk(problem.targets, clip.fps),
        stage2_seconds=fit.seconds, stage2_fps=clip.num_frames / max(fit.seconds, 1e-9),
        iterations=fit.iterations, loss_terms=fit.terms,
    )
