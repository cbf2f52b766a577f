"""The batched G1 motion-tracking environment: N worlds stepping a motion library's clips together.

Per control step (50 Hz): joint targets go to the PD actuators for ``decimation`` physics steps, with
torque injection and pushes from the randomiser; then the robot state is read back as tensors, compared
with the reference at the new time (reward, termination on mean link distance only, as the paper argues),
worlds that ended are reset by reference state initialisation, and observations are built for the next
step. Everything is batched over worlds; Python loops over worlds happen only inside resets.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import numpy as np
import torch

from bfm.interface import INTERFACE, ControlInterface
from bfm.motion.library import MotionLibrary, ReferenceState
from bfm.robot import G1
from bfm.rotations import quat_from_yaw, quat_mul, quat_rotate, quat_rotate_inverse, quat_to_rpy, wrap_angle, yaw_quat
from bfm.sim import observations as obs_terms
from bfm.sim.backend import MujocoRolloutBackend, PhysicsBackend
from bfm.sim.model import PhysicsConfig, build_model, sensor_layout
from bfm.sim.randomization import DomainRandomizer, RandomizationConfig
from bfm.sim.rewards import (
    CurriculumConfig,
    PenaltyCurriculum,
    RewardConfig,
    RewardInputs,
    RobotState,
    TerminationCurriculum,
    TerminationCurriculumConfig,
    compute_reward,
)


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    num_envs: int = 64
    physics: PhysicsConfig = PhysicsConfig()
    randomization: RandomizationConfig = RandomizationConfig()
    reward: RewardConfig = RewardConfig()
    curriculum: CurriculumConfig = CurriculumConfig()
    # The paper's single termination condition: mean distance of the tracked links to the reference (m).
    # This is the final tolerance; the termination curriculum starts looser and tightens towards it.
    termination_distance: float = 0.3
    termination_curriculum: TerminationCurriculumConfig = TerminationCurriculumConfig()
    max_episode_s: float = 20.0  # episode time limit (s): a timeout, not a termination
    # Joint targets = anchor + action_scale * action. "reference" anchors at the reference's next joint
    # positions (the policy learns a correction; far cheaper to learn on a CPU budget), "default" at the
    # standing pose. Either way the simulator receives absolute target joint positions, as in the paper.
    action_anchor: Literal["reference", "default"] = "reference"
    action_scale: float = 0.25  # rad of joint target per unit of action
    action_clip: float = 10.0  # actions are clamped to +-this before scaling
    history_length: int = 25  # steps of real proprioception (paper IV.B)
    rsi_end_margin_s: float = 0.5  # RSI never starts this close to a clip's end
    nthread: int | None = None
    # torch.compile (inductor's C++ code) of the per-step tensor work on the full batch: observations,
    # control goal, reference lookup and proprioception history. The privileged goal takes 1.4 ms instead
    # of 4.4-6.0 ms at N=256 (measured); the first step of a process compiles (~45 s, then cached on
    # disk), so it is off here (tests, the studio, short evaluations) and on in the `bfm train` commands.
    compile_tensor_ops: bool = False
    seed: int = 0  # seeds the randomisation and the clip and start time each reset draws


@dataclasses.dataclass
class StepResult:
    reward: torch.Tensor  # (N,)
    terminated: torch.Tensor  # (N,) bool: tracking failed (or the physics became unstable)
    truncated: torch.Tensor  # (N,) bool: clip or episode ended
    reward_terms: dict[str, torch.Tensor]
    unstable: torch.Tensor  # (N,) bool
    robot: RobotState  # state the reward was computed on (before resets)
    ref: ReferenceState

    @property
    def done(self) -> torch.Tensor:
        return self.terminated | self.truncated


def mean_link_distance(robot: RobotState, ref: ReferenceState) -> torch.Tensor:
    return (robot.body_pos - ref.body_pos).norm(dim=-1).mean(-1)


class TrackingEnv:
    def __init__(self, config: EnvConfig, library: MotionLibrary, backend: PhysicsBackend | None = None,
                 interface: ControlInterface = INTERFACE):
        self.cfg = config
        self.library = library
        self.interface = interface
        self.num_envs = config.num_envs
        self.dt = config.physics.control_dt
        self.device = library.device
        if backend is None:
            model = build_model(config.physics)
            backend = MujocoRolloutBackend(
                model, config.num_envs, nthread=config.nthread,
                per_env_models=config.randomization.enabled and config.randomization.randomize_dynamics,
            )
        self.backend = backend
        self.layout = sensor_layout()
        self.randomizer = DomainRandomizer(config.randomization, backend.model, seed=config.seed)
        self.curriculum = PenaltyCurriculum(config.curriculum)
        self.termination = TerminationCurriculum(config.termination_curriculum, config.termination_distance)
        self.generator = torch.Generator(device="cpu").manual_seed(config.seed)

        f32 = dict(dtype=torch.float32, device=self.device)
        self.default_joint_pos = torch.as_tensor(G1.default_joint_pos, **f32)
        self._static = dict(
            joint_lower=torch.as_tensor(G1.joint_lower, **f32), joint_upper=torch.as_tensor(G1.joint_upper, **f32),
            torque_limit=torch.as_tensor(G1.torque_limit, **f32),
            velocity_limit=torch.as_tensor(G1.velocity_limit, **f32),
            feet=torch.as_tensor(G1.tracked_index(G1.feet)),
            selected=torch.as_tensor(G1.tracked_index(G1.selected_keypoints)),
            hip_joints=torch.as_tensor(G1.joint_index(G1.hip_joints)),
        )
        n, nj = self.num_envs, G1.num_joints
        self.clip_ids = torch.zeros(n, dtype=torch.long, device=self.device)
        self.times = torch.zeros(n, **f32)
        # How far rephase_reference has moved each world's clip clock since its episode or clip began (s)
        self.clock_offset = torch.zeros(n, **f32)
        self._leg_joints = torch.as_tensor(G1.joint_index(G1.leg_joints), device=self.device)
        self.episode_steps = torch.zeros(n, dtype=torch.long, device=self.device)
        self.action = torch.zeros(n, nj, **f32)
        self.last_action = torch.zeros(n, nj, **f32)
        self.last_target_normalized = torch.zeros(n, nj, **f32)
        self.air_time = torch.zeros(n, 2, **f32)
        self.foot_contact = torch.zeros(n, 2, dtype=torch.bool, device=self.device)
        self.push_timer = np.zeros(n)
        self.pushes_applied = 0  # since construction: training logs pushes per env-minute
        # Episode step of each world's last push, -1 before its first: how long a failure came after one.
        self.last_push_step = np.full(n, -1, dtype=np.int64)
        self.frame_dim = obs_terms.real_proprio_frame_dim(nj)
        self.history = torch.zeros(n, config.history_length, self.frame_dim, **f32)
        # Where each world plays its clip: the clip's frames turned by ref_yaw about the vertical and
        # shifted by ref_shift (identity until ``keep_reference_near_robot``).
        self.ref_yaw = torch.zeros(n, **f32)
        self.ref_shift = torch.zeros(n, 3, **f32)
        self._reference_moved = False
        self.finished_episode_steps: list[int] = []
        self.robot = self._read_robot()
        self._ops = self._build_tensor_ops(config.compile_tensor_ops)
        self.reset()

    def _build_tensor_ops(self, compile_ops: bool) -> dict:
        """The full-batch tensor functions of a step, eager or under torch.compile (static shapes; resets of
        subsets call the library directly, so nothing recompiles). One definition serves both."""
        reward_config = self.cfg.reward

        def privileged(robot, last_target, default, ref):
            return torch.cat((obs_terms.privileged_proprio(robot, last_target, default),
                              obs_terms.privileged_goal(robot, ref)), dim=-1)

        def history_push(history, robot, normalized, default):
            frame = obs_terms.real_proprio_frame(robot, normalized, default)
            return torch.cat((history[:, 1:], frame[:, None]), dim=1)

        def reward(inputs, scale):  # compiled, the curriculum scale comes as a tensor so it never recompiles
            return compute_reward(inputs, reward_config, scale)

        def state(library, clip_ids, times):
            return library.state(clip_ids, times)

        ops = {"privileged": privileged, "history": history_push, "reward": reward, "state": state,
               "goal": self.interface.goal_from_reference, "goal_rate": self.interface.goal_rate_from_reference}
        if compile_ops:
            # The privileged observation's innermost dimensions are 3 and 2 (vector and rotation components),
            # which inductor's vectorised C++ pads to 16 lanes with gathers; its scalar loops are faster there
            # (0.92 ms instead of 1.68 ms at N=256, measured). The other functions gain from the vectors.
            scalar = {"privileged"}
            ops = {name: torch.compile(fn, dynamic=False, options={"cpp.simdlen": 1} if name in scalar else None)
                   for name, fn in ops.items()}
        return ops

    # --- state ------------------------------------------------------------------------------------
    def _read_robot(self) -> RobotState:
        lay, b = self.layout, self.backend
        n, nb = self.num_envs, self.layout.num_tracked
        qpos = torch.from_numpy(b.qpos).to(self.device, torch.float32)
        qvel = torch.from_numpy(b.qvel).to(self.device, torch.float32)
        sens = torch.from_numpy(b.sensordata).to(self.device, torch.float32)
        sens_mean = torch.from_numpy(b.sensor_mean[:, lay.actuator_force]).to(self.device, torch.float32)
        root_quat = qpos[:, 3:7]
        return RobotState(
            root_pos=qpos[:, :3], root_quat=root_quat, root_lin_vel=qvel[:, :3],
            root_ang_vel=quat_rotate(root_quat, qvel[:, 3:6]),
            joint_pos=qpos[:, 7:], joint_vel=qvel[:, 6:],
            body_pos=sens[:, lay.body_pos].reshape(n, nb, 3),
            body_quat=sens[:, lay.body_quat].reshape(n, nb, 4),
            body_lin_vel=sens[:, lay.body_lin_vel].reshape(n, nb, 3),
            body_ang_vel=sens[:, lay.body_ang_vel].reshape(n, nb, 3),
            foot_force=sens[:, lay.foot_force], joint_torque=sens_mean,
        )

    def reference(self, offset_s: float = 0.0) -> ReferenceState:
        ref = self._ops["state"](self.library, self.clip_ids, self.times + offset_s)
        return self._placed(ref, self.ref_yaw, self.ref_shift) if self._reference_moved else ref

    @staticmethod
    def _placed(ref: ReferenceState, yaw: torch.Tensor, shift: torch.Tensor) -> ReferenceState:
        """A reference turned by ``yaw`` about the vertical through the origin, then shifted by ``shift``."""
        q = quat_from_yaw(yaw)
        qb = q[:, None].expand(-1, ref.body_pos.shape[1], -1)
        return ReferenceState(
            root_pos=quat_rotate(q, ref.root_pos) + shift, root_quat=quat_mul(q, ref.root_quat),
            root_lin_vel=quat_rotate(q, ref.root_lin_vel), root_ang_vel=quat_rotate(q, ref.root_ang_vel),
            joint_pos=ref.joint_pos, joint_vel=ref.joint_vel,
            body_pos=quat_rotate(qb, ref.body_pos) + shift[:, None], body_quat=quat_mul(qb, ref.body_quat),
            body_lin_vel=quat_rotate(qb, ref.body_lin_vel), body_ang_vel=quat_rotate(qb, ref.body_ang_vel),
        )

    def reference_velocity(self, env_ids: torch.Tensor) -> torch.Tensor:
        """(len(env_ids), 3) these worlds' reference roots now: (vx, vy) in the reference's own heading frame
        and the yaw rate, what a goal's velocity elements say (placing the clip does not change them)."""
        raw = self.library.state(self.clip_ids[env_ids], self.times[env_ids])
        planar = quat_rotate_inverse(yaw_quat(raw.root_quat), raw.root_lin_vel)[:, :2]
        return torch.cat((planar, raw.root_ang_vel[:, 2:3]), -1)

    def keep_reference_near_robot(self, env_ids: torch.Tensor, max_distance: float = 0.0,
                                  max_yaw: float = 0.0, lead: torch.Tensor | None = None) -> None:
        """Move these worlds' clips as little as needed for the reference's root, now, to lie within
        ``max_distance`` (m, on the floor) of the robot's root and within ``max_yaw`` (rad) of its heading
        (0, 0: exactly on it); the clip plays on from there, its height, tilt and everything else unchanged.
        Goals that say nothing of place (velocities, height, joints) do not change; tracking the
        reference then asks for the clip's motion with at most that much catching up, never a walk back
        to wherever the clip has gone. ``lead`` (len(env_ids), 3): keep it near a point and heading ahead
        of the robot's instead, (x, y) in the robot's heading frame and a yaw added to its heading."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        if len(env_ids) == 0:
            return
        raw = self.library.state(self.clip_ids[env_ids], self.times[env_ids])
        yaw, shift = self.ref_yaw[env_ids], self.ref_shift[env_ids]
        robot_pos, robot_yaw = self.robot.root_pos[env_ids], quat_to_rpy(self.robot.root_quat[env_ids])[:, 2]
        if lead is not None:
            ahead = torch.cat((lead[:, :2], torch.zeros_like(lead[:, :1])), -1)
            robot_pos = robot_pos + quat_rotate(quat_from_yaw(robot_yaw), ahead)
            robot_yaw = robot_yaw + lead[:, 2]
        robot_xy = torch.cat((robot_pos[:, :2], torch.zeros_like(robot_pos[:, :1])), -1)
        # heading: turn the clip about the robot's root by the excess over max_yaw
        error = wrap_angle(yaw + quat_to_rpy(raw.root_quat)[:, 2] - robot_yaw)
        turn = error - error.clamp(-max_yaw, max_yaw)
        yaw = yaw - turn
        shift = quat_rotate(quat_from_yaw(-turn), shift - robot_xy) + robot_xy
        # place: pull the clip's root towards the robot's by the excess over max_distance
        offset = quat_rotate(quat_from_yaw(yaw), raw.root_pos) + shift - robot_pos
        offset[:, 2] = 0.0
        distance = offset.norm(dim=-1, keepdim=True)
        excess = (distance - max_distance).clamp_min(0.0) / distance.clamp_min(1e-9)
        shift = shift - offset * excess
        shift[:, 2] = 0.0
        self._set_placement(env_ids, yaw, shift)

    def _set_placement(self, env_ids: torch.Tensor, yaw: torch.Tensor, shift: torch.Tensor) -> None:
        """Play these worlds' clips turned by ``yaw`` and shifted by ``shift`` from now on."""
        self.ref_yaw[env_ids], self.ref_shift[env_ids] = yaw, shift
        self._reference_moved = True
        # only the moved worlds' next reference changes: one lookup for them, not the whole batch again
        moved = self._placed(self.library.state(self.clip_ids[env_ids], self.times[env_ids] + self.dt), yaw, shift)
        for field in dataclasses.fields(ReferenceState):
            getattr(self.ref_next, field.name)[env_ids] = getattr(moved, field.name)

    def shift_reference(self, env_ids: torch.Tensor, offset: torch.Tensor) -> None:
        """Move these worlds' clips, from now on, by ``offset`` (len(env_ids), 3): (dx, dy) on the floor in
        the world frame and a turn (rad) about the reference's root as it is now. The robot stays where it
        is, so tracking the moved clip asks it to catch up by that much."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        if len(env_ids) == 0:
            return
        offset = torch.as_tensor(offset, dtype=self.ref_shift.dtype, device=self.device)
        if offset.shape != (len(env_ids), 3):
            raise ValueError(f"offset must be ({len(env_ids)}, 3), got {tuple(offset.shape)}")
        yaw, shift = self.ref_yaw[env_ids], self.ref_shift[env_ids]
        raw = self.library.state(self.clip_ids[env_ids], self.times[env_ids])
        root = quat_rotate(quat_from_yaw(yaw), raw.root_pos) + shift
        root[:, 2] = 0.0
        turn = quat_from_yaw(offset[:, 2])
        shift = quat_rotate(turn, shift - root) + root
        shift[:, :2] += offset[:, :2]
        shift[:, 2] = 0.0
        self._set_placement(env_ids, yaw + offset[:, 2], shift)

    def rephase_reference(self, env_ids: torch.Tensor, step_s: float, max_offset_s: float) -> None:
        """Move these worlds' clip clocks, by at most ``step_s`` now and ``max_offset_s`` in all since the
        episode (or clip) began, to the frame whose leg pose is nearest the robot's (``MotionLibrary.
        matching_times`` over G1.leg_joints): the clip's stride in step with the robot's own, its placement
        kept. The bound keeps the clip going: a robot standing at the start of a walk holds it back by at
        most that much. The robot stays as it is."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        if len(env_ids) == 0 or step_s <= 0:
            return
        times = self.times[env_ids]
        matched = self.library.matching_times(self.clip_ids[env_ids], times, self.robot.joint_pos[env_ids],
                                              self.robot.joint_vel[env_ids], step_s, self._leg_joints)
        offset = (self.clock_offset[env_ids] + matched - times).clamp(-max_offset_s, max_offset_s)
        self.times[env_ids] = (times + offset - self.clock_offset[env_ids]).clamp_min(0.0)
        self.clock_offset[env_ids] = offset
        self._set_placement(env_ids, self.ref_yaw[env_ids], self.ref_shift[env_ids])

    def set_library(self, library: MotionLibrary, clip_ids: torch.Tensor | None = None) -> None:
        """Swap in another library. Without ``clip_ids`` it must extend the current one (a clip upload) and
        worlds keep their clips; with it (a clip removed), each world plays the clip it names."""
        if clip_ids is not None:
            clip_ids = torch.as_tensor(clip_ids, device=self.device).long()
            if clip_ids.shape != self.clip_ids.shape or (clip_ids < 0).any() or (clip_ids >= library.num_clips).any():
                raise ValueError(f"clip_ids must name one clip of the new library for each of {self.num_envs} worlds")
            self.clip_ids = clip_ids
        elif list(library.names[: len(self.library.names)]) != list(self.library.names):
            raise ValueError("the new library must keep the current clips, in order, as its first clips")
        self.library = library
        self._refresh_reference()

    def move_reference(self, clip_ids: torch.Tensor, times: torch.Tensor) -> None:
        """Play other clips, from other times, without touching the worlds' physical state."""
        self.clip_ids = torch.as_tensor(clip_ids, device=self.device).long().expand(self.num_envs).clone()
        self.times = torch.as_tensor(times, dtype=torch.float32, device=self.device).expand(self.num_envs).clone()
        self._refresh_reference()

    def switch_clips(self, env_ids: torch.Tensor, clip_ids: torch.Tensor, times: torch.Tensor) -> None:
        """Play other clips in these worlds from other times, the robots where and as they are: the new clip's
        root is put on the robot's root and heading (``keep_reference_near_robot``), the episode goes on."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        if len(env_ids) == 0:
            return
        clip_ids = torch.as_tensor(clip_ids, device=self.device).long()
        if clip_ids.shape != env_ids.shape or (clip_ids < 0).any() or (clip_ids >= self.library.num_clips).any():
            raise ValueError(f"clip_ids must name one clip of the library for each of the {len(env_ids)} worlds")
        self.clip_ids[env_ids] = clip_ids
        self.times[env_ids] = torch.as_tensor(times, dtype=torch.float32, device=self.device)
        self.clock_offset[env_ids] = 0.0
        self.keep_reference_near_robot(env_ids)

    def advance_time(self, seconds: float | torch.Tensor) -> None:
        """Move the worlds' reference clocks (playback speed, scrubbing) without touching their state."""
        self.times += torch.as_tensor(seconds, dtype=torch.float32, device=self.device)
        self.times.clamp_(min=0.0)
        self._refresh_reference()

    def _refresh_reference(self) -> None:
        # The next control step's reference, computed once and shared by actions, observations, goals
        # and the next reward (one library lookup per step).
        self.ref_next = self.reference(self.dt)

    # --- resets -----------------------------------------------------------------------------------
    def reset(self, env_ids: torch.Tensor | None = None) -> None:
        """Reference state initialisation at clips and times sampled by the library's weights."""
        if env_ids is None:
            env_ids = torch.arange(self.num_envs, device=self.device)
        if len(env_ids) == 0:
            return
        clips = self.library.sample_clips(len(env_ids), self.generator)
        times = self.library.sample_times(clips, self.generator, end_margin=self.cfg.rsi_end_margin_s)
        self.reset_to(env_ids, clips, times)

    def reset_to(self, env_ids: torch.Tensor, clip_ids: torch.Tensor, times: torch.Tensor) -> None:
        """Place worlds exactly on the reference of the given clips at the given times."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        self.clip_ids[env_ids] = torch.as_tensor(clip_ids, device=self.device).long()
        self.times[env_ids] = torch.as_tensor(times, device=self.device, dtype=torch.float32)
        self.clock_offset[env_ids] = 0.0
        self.ref_yaw[env_ids] = 0.0  # a reset plays the clip where it is
        self.ref_shift[env_ids] = 0.0
        # A few worlds, a different number each step: eager (a shape-generic compiled graph took ~10 s to compile
        # in the first resets, for 0.2 ms a step)
        ref = self.library.state(self.clip_ids[env_ids], self.times[env_ids])
        qpos = torch.cat((ref.root_pos, ref.root_quat, ref.joint_pos), -1).double().cpu().numpy()
        ang_local = quat_rotate_inverse(ref.root_quat, ref.root_ang_vel)
        qvel = torch.cat((ref.root_lin_vel, ang_local, ref.joint_vel), -1).double().cpu().numpy()
        self.place(env_ids, qpos, qvel)

    def place(self, env_ids: torch.Tensor, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Put worlds in a given physical state (qpos, qvel of the model) with a fresh episode: its joint
        positions become the last targets and fill the proprioception history. The reference clock is
        left as it is."""
        env_ids = torch.as_tensor(env_ids, device=self.device).long()
        joint_pos = torch.as_tensor(qpos[:, 7:], dtype=torch.float32, device=self.device)
        ids = env_ids.cpu().numpy()
        if self.randomizer.dynamics_on:
            for env_id in ids:
                self.randomizer.randomize_world(self.backend.env_model(int(env_id)))
        self.backend.set_state(ids, qpos, qvel)
        self.push_timer[ids] = self.randomizer.first_push_delay(len(ids))
        self.last_push_step[ids] = -1
        self.episode_steps[env_ids] = 0
        self.action[env_ids] = 0.0
        self.last_action[env_ids] = 0.0
        self.last_target_normalized[env_ids] = self.target_to_action(joint_pos)
        self.air_time[env_ids] = 0.0
        self.robot = self._read_robot()
        self.foot_contact[env_ids] = self.robot.foot_force[env_ids] > self.cfg.reward.contact_force
        frame = obs_terms.real_proprio_frame(self._robot_subset(env_ids), self.last_target_normalized[env_ids],
                                             self.default_joint_pos)
        self.history[env_ids] = frame[:, None].expand(-1, self.cfg.history_length, -1)
        self._refresh_reference()

    def _robot_subset(self, env_ids: torch.Tensor) -> RobotState:
        return RobotState(**{f.name: getattr(self.robot, f.name)[env_ids] for f in dataclasses.fields(RobotState)})

    # --- stepping ---------------------------------------------------------------------------------
    def action_to_target(self, action: torch.Tensor, anchor: Literal["reference", "default"] | None = None,
                         scale: float | None = None) -> torch.Tensor:
        """Absolute joint targets (N, 23) for policy actions, as the simulator will receive them: the
        action clamped to +-action_clip, times ``scale``, around ``anchor`` (the next reference frame's
        joints or the standing pose). Both default to the env's; a model trained in another action space
        (the BFM: around the standing pose) names its own."""
        action = action.clamp(-self.cfg.action_clip, self.cfg.action_clip)
        if (anchor or self.cfg.action_anchor) == "reference":
            base = self.ref_next.joint_pos
        else:
            base = self.default_joint_pos.expand_as(action)
        return base + (self.cfg.action_scale if scale is None else scale) * action

    def target_to_action(self, targets: torch.Tensor) -> torch.Tensor:
        """Joint targets as a standing-pose-anchored action, the inverse of ``action_to_target(a, "default")``."""
        return (targets - self.default_joint_pos) / self.cfg.action_scale

    def step(self, action: torch.Tensor, auto_reset: bool = True) -> StepResult:
        """One control step from policy actions (see ``action_to_target``)."""
        action = torch.as_tensor(action, dtype=torch.float32, device=self.device)
        if action.shape != (self.num_envs, G1.num_joints):
            raise ValueError(f"action must have shape ({self.num_envs}, {G1.num_joints}), got {tuple(action.shape)}")
        return self.step_targets(self.action_to_target(action), action=action, auto_reset=auto_reset)

    def step_targets(self, targets: torch.Tensor, action: torch.Tensor | None = None,
                     auto_reset: bool = True, with_reward: bool = True) -> StepResult:
        """One control step from absolute joint targets (N, 23); ``action`` is what the policy emitted
        (for the action-rate term), by default the normalised targets. Without ``with_reward`` (an
        interactive session) the reward is zeros and no terms are computed; termination still is."""
        targets = torch.as_tensor(targets, dtype=torch.float32, device=self.device)
        if targets.shape != (self.num_envs, G1.num_joints):
            raise ValueError(f"targets must have shape ({self.num_envs}, {G1.num_joints}), got {tuple(targets.shape)}")
        normalized = self.target_to_action(targets)
        if action is None:
            action = normalized
        if not torch.all(torch.isfinite(targets)):
            raise ValueError("joint targets contain NaN or infinite values")
        # The env keeps its own copy: resets zero their worlds' rows of it, and the caller's tensor is what a
        # PPO rollout stores as the action taken (rsl-rl copies it after the step), so zeroing it in place
        # stored zeros for every world that reset, with the log-probability of the action sampled.
        self.last_action, self.action = self.action, action.clone()
        self._apply_pushes()
        qfrc = self.randomizer.torque_injection(self.num_envs, self.backend.model.nv)
        unstable = torch.from_numpy(
            self.backend.step(targets.double().cpu().numpy(), qfrc, self.cfg.physics.decimation)
        ).to(self.device)
        self.times += self.dt
        self.episode_steps += 1
        robot = self._read_robot()
        ref = self.ref_next

        contact = robot.foot_force > self.cfg.reward.contact_force
        first_contact = contact & ~self.foot_contact
        self.air_time += self.dt
        air_time = self.air_time.clone()
        self.air_time = torch.where(contact, torch.zeros_like(self.air_time), self.air_time)
        self.foot_contact = contact

        distance = mean_link_distance(robot, ref)
        distance = torch.where(torch.isfinite(distance), distance, torch.full_like(distance, float("inf")))
        terminated = (distance > self.termination.distance) | unstable
        max_steps = int(round(self.cfg.max_episode_s / self.dt))
        truncated = ~terminated & (self.library.ended(self.clip_ids, self.times) | (self.episode_steps >= max_steps))
        if with_reward:
            inputs = RewardInputs(
                robot=robot, ref=ref, action=self.action, last_action=self.last_action, terminated=terminated,
                foot_contact=contact, first_contact=first_contact, air_time=air_time, **self._static,
            )
            scale = torch.tensor(self.curriculum.scale) if self.cfg.compile_tensor_ops else self.curriculum.scale
            reward, terms = self._ops["reward"](inputs, scale)
        else:
            reward, terms = torch.zeros(self.num_envs, device=self.device), {}
        reward = torch.where(unstable, torch.full_like(reward, self.cfg.reward.termination), reward)
        reward = torch.nan_to_num(reward, nan=0.0, posinf=0.0, neginf=0.0)

        self.last_target_normalized = normalized
        self.robot = robot
        self.history = self._ops["history"](self.history, robot, normalized, self.default_joint_pos)
        result = StepResult(reward, terminated, truncated, terms, unstable, robot, ref)
        done = result.done
        if done.any():
            self.finished_episode_steps.extend(self.episode_steps[done].tolist())
            if auto_reset:
                self.reset(torch.nonzero(done).squeeze(-1))
                return result
        self._refresh_reference()
        return result

    def _apply_pushes(self) -> None:
        if not self.randomizer.pushes_on:
            return
        self.push_timer -= self.dt
        due = np.flatnonzero(self.push_timer <= 0.0)
        if len(due):
            self.backend.qvel[due, :2] += self.randomizer.push_velocity(len(due))
            self.pushes_applied += len(due)
            self.last_push_step[due] = self.episode_steps[torch.as_tensor(due)].cpu().numpy()
            self.push_timer[due] = self.randomizer.next_push_delay(len(due))

    def update_curriculum(self) -> float:
        """Advance the penalty and termination curricula on the mean length of episodes finished since
        the last call; returns the penalty scale."""
        if self.finished_episode_steps:
            mean_steps = float(np.mean(self.finished_episode_steps))
            self.curriculum.update(mean_steps)
            self.termination.update(mean_steps)
            self.finished_episode_steps.clear()
        return self.curriculum.scale

    # --- observations -----------------------------------------------------------------------------
    def privileged_observation(self) -> torch.Tensor:
        """[s^{p,sim}, s^{g,sim}] for the proxy agent (and the BFM's encoder)."""
        return self._ops["privileged"](self.robot, self.last_target_normalized, self.default_joint_pos, self.ref_next)

    def real_proprio(self) -> torch.Tensor:
        """s^{p,real}: the last ``history_length`` frames, flattened (N, H * frame_dim)."""
        return self.history.reshape(self.num_envs, -1)

    def control_goal(self, rate: str | None = None) -> torch.Tensor:
        """The full control-interface goal (N, goal_dim) for the next reference frame; with ``rate``, its rate
        of change beside it (N, 2 * goal_dim: ``ControlInterface.goal_rate_from_reference``), "reference": as
        the reference moves, "observed": as the robot sees it move while it moves too."""
        goal = self._ops["goal"](self.ref_next, self.robot.root_pos, self.robot.root_quat)
        if rate is None:
            return goal
        if rate not in ("reference", "observed"):
            raise ValueError(f"rate must be None, 'reference' or 'observed', got {rate!r}")
        robot = self.robot if rate == "observed" else None
        return torch.cat((goal, self._ops["goal_rate"](self.ref_next, self.robot.root_quat, robot)), dim=-1)

    @property
    def privileged_dim(self) -> int:
        nb, nj = len(G1.tracked_bodies), G1.num_joints
        return obs_terms.privileged_proprio_dim(nb, nj) + obs_terms.privileged_goal_dim(nb, nj)

    @property
    def real_proprio_dim(self) -> int:
        return self.cfg.history_length * self.frame_dim

    def close(self) -> None:
        self.backend.close()
