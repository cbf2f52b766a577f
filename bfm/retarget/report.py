"""What a retargeted clip is worth: matched-link error, joint limits, feet against the floor, smoothness.

Every number is measured on the clip as it is stored (float32), with the G1's own kinematics (wrists
frozen) and its foot capsules, so it says what a tracker trained on the clip will be given.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from bfm.retarget.kinematics import TorchG1Kinematics, foot_sole_points, points_on_bodies
from bfm.retarget.skeletons import SkeletonMap
from bfm.robot import BODY_NAMES, G1

LOW_FOOT = 0.001  # m: a G1 sole point this close to the floor counts as touching it


@dataclasses.dataclass
class RetargetReport:
    name: str
    source: str
    skeleton: str
    frames: int
    fps: float
    # stage 1
    rest_error_m: float  # mean matched-link distance at rest after the shape fit
    group_scales: dict[str, float]
    root_scale: float
    stage1_seconds: float
    # stage 2
    mean_link_error_m: float  # mean matched-link distance over frames and links (weighted as fitted)
    p95_link_error_m: float
    max_link_error_m: float
    link_error_m: dict[str, float]  # per matched human joint
    joint_limit_violations: int  # (frame, joint) entries outside the G1's limits; must be 0
    foot_penetration_max_m: float  # deepest foot capsule point below the floor, over all frames
    foot_penetration_mean_m: float
    lift_max_m: float  # the largest per-frame root lift applied after the fit to clear the floor
    contact_fraction: float  # share of foot-frames planted in the capture
    foot_skating_mps: float  # mean horizontal speed of the planted sole's lowest point (capture's contacts)
    foot_skating_low_mps: float  # the same over frames where the G1's own sole is on the floor (< 1 mm)
    jerk_joint: float  # mean |d3q/dt3| over frames and the 23 joints, rad/s^3
    jerk_link: float  # mean |d3x/dt3| of the matched points, m/s^3
    target_jerk_link: float  # the same for the scaled human's matched joints (the input), m/s^3
    stage2_seconds: float
    stage2_fps: float  # frames solved per second of stage 2 wall time
    iterations: int
    loss_terms: dict[str, float] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def summary(self) -> str:
        lines = [
            f"clip {self.name}: {self.frames} frames at {self.fps:.1f} fps, skeleton map '{self.skeleton}'",
            f"  stage 1 (shape): rest error {self.rest_error_m * 1000:.2f} mm, root scale {self.root_scale:.3f}, "
            f"{self.stage1_seconds:.1f} s",
            "    scales: " + ", ".join(f"{k} {v:.3f}" for k, v in self.group_scales.items()),
            f"  stage 2 (motion): {self.iterations} iterations, {self.stage2_seconds:.1f} s, "
            f"{self.stage2_fps:.0f} frames/s",
            f"  matched-link error: mean {self.mean_link_error_m * 100:.2f} cm, p95 "
            f"{self.p95_link_error_m * 100:.2f} cm, max {self.max_link_error_m * 100:.2f} cm",
            "    per link (cm): " + ", ".join(f"{k} {v * 100:.1f}" for k, v in self.link_error_m.items()),
            f"  joint-limit violations: {self.joint_limit_violations}",
            f"  foot penetration: max {self.foot_penetration_max_m * 1000:.2f} mm, mean "
            f"{self.foot_penetration_mean_m * 1000:.3f} mm "
            f"(after a root lift of at most {self.lift_max_m * 1000:.2f} mm)",
            f"  foot skating while planted: {self.foot_skating_mps:.3f} m/s (capture's contacts, "
            f"{self.contact_fraction * 100:.0f}% of foot-frames), "
            f"{self.foot_skating_low_mps:.3f} m/s (G1 sole within 1 mm)",
            f"  jerk: joints {self.jerk_joint:.0f} rad/s^3, links {self.jerk_link:.1f} m/s^3 "
            f"(human input {self.target_jerk_link:.1f} m/s^3)",
        ]
        return "\n".join(lines)


def jerk(x: np.ndarray, fps: float) -> float:
    """Mean magnitude of the third finite difference (per s^3); x is (T, ...) with vectors on the last axis
    when ndim > 2, scalars otherwise."""
    if x.shape[0] < 4:
        return 0.0
    d3 = (x[3:] - 3 * x[2:-1] + 3 * x[1:-2] - x[:-3]) * fps**3
    return float(np.abs(d3).mean() if d3.ndim == 2 else np.linalg.norm(d3, axis=-1).mean())


def sole_heights(fk: TorchG1Kinematics, root_pos: np.ndarray, root_rot: np.ndarray, joint_pos: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """World sole points (T, 2, K, 3) and their lowest heights (T, 2, K) (capsule radius taken off)."""
    points, radius = foot_sole_points(str(fk.mjcf_path))
    feet = [BODY_NAMES.index(f) for f in G1.feet]
    with torch.no_grad():
        pos, rot = fk.body_poses(torch.as_tensor(root_pos), torch.as_tensor(root_rot), torch.as_tensor(joint_pos),
                                 bodies=feet, freeze_wrists=True)
        sole = points_on_bodies(pos, rot, torch.as_tensor(points)).numpy()
    return sole, sole[..., 2] - radius


def skating(sole: np.ndarray, height: np.ndarray, planted: np.ndarray, fps: float) -> float:
    """Mean horizontal speed of each planted foot's lowest sole point between consecutive planted frames."""
    both = planted[1:] & planted[:-1]  # (T-1, 2)
    if not both.any():
        return 0.0
    lowest = height[:-1].argmin(-1)  # (T-1, 2)
    t, f = np.nonzero(both)
    k = lowest[t, f]
    step = sole[t + 1, f, k, :2] - sole[t, f, k, :2]
    return float(np.linalg.norm(step, axis=-1).mean() * fps)


def link_errors(points: np.ndarray, targets: np.ndarray, skeleton: SkeletonMap) -> dict[str, float | dict]:
    dist = np.linalg.norm(points - targets, axis=-1)  # (T, M)
    w = np.array([m.weight for m in skeleton.matches])
    return {
        "mean": float((dist * w).sum(-1).mean() / w.sum()),
        "p95": float(np.percentile(dist, 95)),
        "max": float(dist.max()),
        "per_link": {m.human: float(dist[:, i].mean()) for i, m in enumerate(skeleton.matches)},
    }
