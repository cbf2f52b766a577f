import dataclasses

import mujoco
import numpy as np
import pytest
import torch
from conftest import synthetic_clip

from bfm.motion.library import MotionLibrary
from bfm.robot import G1
from bfm.sim.env import EnvConfig, TrackingEnv, mean_link_distance
from bfm.sim.model import PhysicsConfig, build_model
from bfm.sim.randomization import DomainRandomizer, RandomizationConfig
from bfm.sim.rewards import (
    REGULARIZATION_TERMS,
    TASK_TERMS,
    RewardConfig,
    RewardInputs,
    RobotState,
    compute_reward,
    max_task_reward,
)

NO_DR = RandomizationConfig.off()


@pytest.fixture(scope="module")
def small_lib(assets):
    return MotionLibrary([synthetic_clip("a", seconds=4.0), synthetic_clip("b", seconds=3.0, speed=0.0)])


def make_env(lib, n=4, **kw):
    return TrackingEnv(EnvConfig(num_envs=n, randomization=kw.pop("randomization", NO_DR), nthread=2, **kw), lib)


def test_reset_puts_robot_on_reference(train_library):
    env = make_env(train_library, n=8)
    clip_ids = torch.arange(8) % train_library.num_clips
    times = torch.tensor([0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5])
    env.reset_to(torch.arange(8), clip_ids, times)
    ref = train_library.state(clip_ids, times)
    error = (env.robot.body_pos - ref.body_pos).norm(dim=-1)  # MuJoCo's own sensors after mj_forward
    assert error.max().item() < 1e-3
    env.close()


def test_unactuated_robot_falls_and_is_terminated(small_lib):
    env = make_env(small_lib, n=2)
    model = env.backend.model
    model.actuator_gainprm[:, 0] = 0.0
    model.actuator_biasprm[:, 1:3] = 0.0
    env.reset_to(torch.arange(2), torch.tensor([1, 1]), torch.zeros(2))
    start_height = env.robot.root_pos[:, 2].clone()
    terminated_at = None
    for k in range(150):
        result = env.step(torch.zeros(2, 23), auto_reset=False)
        if result.terminated.all():
            terminated_at = k
            break
    assert terminated_at is not None and terminated_at < 100
    assert (result.robot.root_pos[:, 2] < start_height - 0.1).all()
    assert (mean_link_distance(result.robot, result.ref) > env.termination.distance).all()
    env.close()


def _robot_from_reference(ref) -> RobotState:
    n = ref.root_pos.shape[0]
    return RobotState(
        root_pos=ref.root_pos, root_quat=ref.root_quat, root_lin_vel=ref.root_lin_vel, root_ang_vel=ref.root_ang_vel,
        joint_pos=ref.joint_pos, joint_vel=ref.joint_vel, body_pos=ref.body_pos, body_quat=ref.body_quat,
        body_lin_vel=ref.body_lin_vel, body_ang_vel=ref.body_ang_vel, foot_force=torch.zeros(n, 2),
        joint_torque=torch.zeros(n, 23),
    )


def _perfect_tracking_inputs(env, ref) -> RewardInputs:
    """Reward inputs of a robot exactly at the reference, standing still in its actions, feet in the air."""
    n = ref.root_pos.shape[0]
    return RewardInputs(
        robot=_robot_from_reference(ref), ref=ref, action=torch.zeros(n, 23), last_action=torch.zeros(n, 23),
        terminated=torch.zeros(n, dtype=torch.bool), foot_contact=torch.zeros(n, 2, dtype=torch.bool),
        first_contact=torch.zeros(n, 2, dtype=torch.bool), air_time=torch.zeros(n, 2), **env._static,
    )


def test_perfect_tracking_scores_the_maximal_task_reward(train_library):
    env = make_env(train_library, n=3)
    ref = train_library.state(torch.tensor([0, 1, 2]), torch.tensor([1.0, 2.0, 0.5]))
    inputs = _perfect_tracking_inputs(env, ref)
    cfg = RewardConfig()
    total, terms = compute_reward(inputs, cfg, curriculum_scale=1.0)
    task = sum(terms[name] for name in TASK_TERMS)
    torch.testing.assert_close(task, torch.full((3,), max_task_reward(cfg)), atol=1e-4, rtol=0)
    assert max_task_reward(cfg) == pytest.approx(1.0 + 1.6 + 2.1 + 0.5 * 3 + 0.75 + 0.5)
    # A worse pose scores less on every positional term.
    worse = dataclasses.replace(inputs.robot, body_pos=inputs.robot.body_pos + 0.05)
    _, worse_terms = compute_reward(dataclasses.replace(inputs, robot=worse), cfg, 1.0)
    assert (worse_terms["body_pos"] < terms["body_pos"]).all()
    env.close()


def test_a_wider_selected_keypoint_kernel_keeps_a_gradient_far_from_the_path(train_library):
    env = make_env(train_library, n=2)
    ref = train_library.state(torch.tensor([0, 1]), torch.tensor([1.0, 2.0]))
    inputs = _perfect_tracking_inputs(env, ref)
    narrow, wide = RewardConfig(), RewardConfig(sigma_body_pos_selected=0.1)

    def selected_term(cfg, offset_m):  # the whole robot shifted sideways, as a push leaves it
        shifted = dataclasses.replace(inputs.robot, body_pos=inputs.robot.body_pos + torch.tensor([0.0, offset_m, 0.0]))
        return compute_reward(dataclasses.replace(inputs, robot=shifted), cfg, 1.0)[1]

    at_30, at_40 = selected_term(narrow, 0.3), selected_term(narrow, 0.4)
    wide_30, wide_40 = selected_term(wide, 0.3), selected_term(wide, 0.4)
    # 0.01 m^2: ~1e-4 of the weight at 0.3 m, nothing to climb; 0.1 m^2: ~0.4 of it, and it falls with distance
    assert (at_30["body_pos_selected"] < 1e-3 * narrow.body_pos_selected).all()
    assert (wide_30["body_pos_selected"] > 0.3 * wide.body_pos_selected).all()
    assert (wide_40["body_pos_selected"] < wide_30["body_pos_selected"] - 0.1).all()
    # the body and feet terms keep their own width
    torch.testing.assert_close(wide_30["body_pos"], at_30["body_pos"])
    torch.testing.assert_close(wide_40["body_pos_feet"], at_40["body_pos_feet"])
    env.close()


def test_a_kernel_width_that_is_not_positive_is_refused():
    with pytest.raises(ValueError, match="sigma_body_pos_selected must be positive"):
        RewardConfig(sigma_body_pos_selected=0.0)
    with pytest.raises(ValueError, match="sigma_dof_vel must be positive"):
        RewardConfig(sigma_dof_vel=-1.0)
    assert RewardConfig(sigma_body_pos_selected=None).sigma_body_pos_selected is None


def test_curriculum_scales_penalties_only(train_library):
    env = make_env(train_library, n=2)
    result = env.step(torch.zeros(2, 23))
    for scale in (0.1, 1.0):
        env.curriculum.scale = scale
    env.curriculum.scale = 0.1
    env.finished_episode_steps = [500] * 10
    assert env.update_curriculum() > 0.1
    env.finished_episode_steps = [5] * 10
    env.curriculum.scale = 0.5
    assert env.update_curriculum() < 0.5
    assert set(REGULARIZATION_TERMS) <= set(result.reward_terms)
    env.close()


def test_termination_curriculum_tightens_to_the_final_tolerance(small_lib):
    env = make_env(small_lib, n=2)
    assert env.termination.distance == pytest.approx(0.6)
    for _ in range(500):
        env.finished_episode_steps = [500]
        env.update_curriculum()
    assert env.termination.distance == pytest.approx(env.cfg.termination_distance)
    env.finished_episode_steps = [5]
    env.update_curriculum()
    assert env.termination.distance > env.cfg.termination_distance
    env.close()


def test_partial_reset_touches_only_ended_worlds(small_lib):
    env = make_env(small_lib, n=3)
    env.reset_to(torch.arange(3), torch.tensor([0, 0, 0]), torch.tensor([1.0, 1.0, 1.0]))
    env.backend.qpos[0, 0] += 2.0  # teleport world 0 two metres away from its reference
    result = env.step(torch.zeros(3, 23))
    assert result.terminated.tolist() == [True, False, False]
    assert env.episode_steps.tolist() == [0, 1, 1]
    assert torch.allclose(env.times[1:], torch.tensor([1.02, 1.02]))
    env.close()


def test_a_reset_leaves_the_callers_action_as_it_was(small_lib):
    # a PPO rollout stores the tensor it stepped with after the step: a reset must not zero its rows
    env = make_env(small_lib, n=3)
    env.reset_to(torch.arange(3), torch.tensor([0, 0, 0]), torch.tensor([1.0, 1.0, 1.0]))
    env.backend.qpos[0, 0] += 2.0  # world 0 ends this step and resets
    action = torch.full((3, 23), 0.1)
    result = env.step(action)
    assert result.terminated.tolist() == [True, False, False]
    assert torch.equal(action, torch.full((3, 23), 0.1))
    assert env.action[0].abs().sum() == 0 and torch.equal(env.action[1:], action[1:])  # the env's own copy reset
    env.close()


def test_nan_in_the_simulation_is_caught_and_reset(small_lib):
    env = make_env(small_lib, n=2)
    env.backend.qvel[1, 3] = np.nan
    result = env.step(torch.zeros(2, 23))
    assert result.unstable.tolist() == [False, True] and bool(result.terminated[1])
    assert torch.isfinite(result.reward).all()
    assert np.isfinite(env.backend.state).all()
    assert torch.isfinite(env.privileged_observation()).all()
    env.close()


def test_bad_actions_are_refused(small_lib):
    env = make_env(small_lib, n=2)
    with pytest.raises(ValueError, match="shape"):
        env.step(torch.zeros(3, 23))
    with pytest.raises(ValueError, match="NaN"):
        env.step_targets(torch.full((2, 23), float("nan")))
    env.close()


def test_observation_sizes(small_lib):
    env = make_env(small_lib, n=2)
    assert env.privileged_observation().shape == (2, env.privileged_dim)
    assert env.real_proprio().shape == (2, 25 * (3 * 23 + 6))
    assert env.control_goal().shape == (2, env.interface.goal_dim)
    env.step(torch.zeros(2, 23))
    # The history shifts: the newest frame is last.
    assert not torch.equal(env.history[:, -1], env.history[:, 0])
    env.close()


def test_randomization_ranges(assets):
    cfg = RandomizationConfig()
    nominal = build_model(PhysicsConfig())
    dr = DomainRandomizer(cfg, nominal, seed=1)
    model = mujoco.MjModel.from_xml_string(nominal.to_xml()) if hasattr(nominal, "to_xml") else None
    import copy

    model = copy.copy(nominal)
    for _ in range(200):
        s = dr.sample_dynamics()
        assert np.all(np.abs(s.com_offset) <= 0.1)
        assert np.all((s.mass_scale >= 0.9) & (s.mass_scale <= 1.1))
        assert 0.5 <= s.friction <= 1.2
        assert np.all((s.kp_scale >= 0.9) & (s.kp_scale <= 1.1)) and np.all((s.kd_scale >= 0.9) & (s.kd_scale <= 1.1))
        dr.apply(model, s)
        ratio = model.body_mass[1:] / nominal.body_mass[1:]
        assert np.all((ratio >= 0.9 - 1e-9) & (ratio <= 1.1 + 1e-9))
        kp_ratio = model.actuator_gainprm[:, 0] / nominal.actuator_gainprm[:, 0]
        assert np.all((kp_ratio >= 0.9 - 1e-9) & (kp_ratio <= 1.1 + 1e-9))
        np.testing.assert_allclose(model.actuator_biasprm[:, 1], -model.actuator_gainprm[:, 0])
    qfrc = dr.torque_injection(64, nominal.nv)
    limits = np.zeros(nominal.nv)
    limits[dr.actuated_dofs] = 0.05 * G1.torque_limit
    assert np.all(np.abs(qfrc) <= limits + 1e-12) and np.all(qfrc[:, :6] == 0)
    assert np.all(np.linalg.norm(dr.push_velocity(500), axis=1) <= 1.0 + 1e-12)
    delays = dr.next_push_delay(500)
    assert delays.min() >= 5.0 and delays.max() <= 10.0
    off = DomainRandomizer(RandomizationConfig(randomize_torque=False, randomize_pushes=False,
                                               randomize_dynamics=False), nominal)
    assert off.torque_injection(4, nominal.nv) is None and not off.pushes_on and not off.dynamics_on
    assert DomainRandomizer(RandomizationConfig.off(), nominal).randomize_world(model) is None


def test_randomized_env_runs(small_lib):
    env = make_env(small_lib, n=3, randomization=RandomizationConfig())
    masses = {env.backend.env_model(i).body_mass[1] for i in range(3)}
    assert len(masses) == 3  # each world got its own dynamics
    for _ in range(5):
        result = env.step(torch.zeros(3, 23))
    assert torch.isfinite(result.reward).all()
    env.close()


def test_training_push_knobs_leave_evaluation_alone(small_lib, assets):
    """Training may push more often (a random phase at reset, a shorter interval) and harder; evaluation envs
    built from the same config push on Table II's schedule, a full interval after the reset."""
    from bfm.evaluation import make_eval_env

    nominal = build_model(PhysicsConfig())
    phased = DomainRandomizer(RandomizationConfig(push_phase_at_reset=True), nominal, seed=3)
    first = phased.first_push_delay(2000)
    assert first.min() >= 0.0 and first.max() <= 10.0 and (first < 5.0).mean() > 0.5
    assert DomainRandomizer(RandomizationConfig(), nominal).first_push_delay(500).min() >= 5.0
    frequent = DomainRandomizer(RandomizationConfig(training_push_interval_s=(1.0, 2.0)), nominal)
    assert frequent.next_push_delay(500).max() <= 2.0
    harder = DomainRandomizer(RandomizationConfig(training_push_max_velocity=1.5), nominal, seed=4)
    speeds = np.linalg.norm(harder.push_velocity(4000), axis=1)
    assert speeds.max() <= 1.5 and (speeds > 1.0).mean() > 0.25  # uniform speed: a third above Table II's
    assert np.linalg.norm(DomainRandomizer(RandomizationConfig(), nominal).push_velocity(500), axis=1).max() <= 1.0
    with pytest.raises(ValueError, match="training_push_max_velocity"):
        RandomizationConfig(training_push_max_velocity=-0.5)
    training = RandomizationConfig(push_phase_at_reset=True, training_push_interval_s=(1.0, 2.0),
                                   training_push_max_velocity=1.5)
    assert training.for_evaluation() == RandomizationConfig()
    env_config = EnvConfig(num_envs=2, randomization=training)
    evaluation = make_eval_env(small_lib, env_config, randomize=True)
    assert evaluation.randomizer.config == RandomizationConfig()
    assert evaluation.push_timer.min() >= 5.0  # first push a full Table II interval after the reset
    env = make_env(small_lib, n=8, randomization=training)
    for _ in range(100):  # 2 s of control: every world is pushed at least once at 1-2 s intervals
        env.step(torch.zeros(8, 23))
    assert env.pushes_applied >= 8
    steps = env.episode_steps.numpy()
    pushed = env.last_push_step >= 0  # worlds that fell were reset; a reset world may not be pushed yet
    assert pushed.any() and ((steps[pushed] - env.last_push_step[pushed]) >= 1).all()
    assert (env.last_push_step[pushed] < steps[pushed]).all() and (steps[~pushed] <= 2 / env.dt).all()
    env.reset(torch.arange(8))
    assert (env.last_push_step == -1).all()  # no push yet in the new episode
    env.close()
    evaluation.close()


def test_an_evaluation_can_leave_parts_of_the_randomisation_out(small_lib):
    """``without`` turns off named parts of Table II for a diagnosis; the rest stays on, and a name that is
    not a part is refused before any world is built."""
    from bfm.evaluation import make_eval_env

    env_config = EnvConfig(num_envs=2)
    no_pushes = make_eval_env(small_lib, env_config, randomize=True, without=("pushes",))
    cfg = no_pushes.randomizer.config
    assert cfg.enabled and cfg.randomize_dynamics and cfg.randomize_torque and not cfg.randomize_pushes
    assert no_pushes.randomizer.dynamics_on and not no_pushes.randomizer.pushes_on
    no_pushes.close()
    only_pushes = make_eval_env(small_lib, env_config, randomize=True, without=("dynamics", "torque"))
    cfg = only_pushes.randomizer.config
    assert cfg.randomize_pushes and not cfg.randomize_dynamics and not cfg.randomize_torque
    only_pushes.close()
    with pytest.raises(ValueError, match="unknown randomisation part"):
        make_eval_env(small_lib, env_config, randomize=True, without=("friction",))


def test_public_clock_library_and_reward_free_steps(small_lib):
    env = make_env(small_lib, n=2)
    env.reset_to(torch.arange(2), torch.tensor([0, 1]), torch.zeros(2))
    env.advance_time(0.5)
    assert torch.allclose(env.times, torch.full((2,), 0.5))
    torch.testing.assert_close(env.ref_next.root_pos, env.reference(env.dt).root_pos)
    result = env.step(torch.zeros(2, 23))
    quiet = env.step_targets(env.action_to_target(torch.zeros(2, 23)), with_reward=False)
    assert quiet.reward_terms == {} and torch.all(quiet.reward == 0) and result.reward_terms
    bigger = MotionLibrary(list(small_lib.clips) + [synthetic_clip("extra", seconds=1.0)])
    env.set_library(bigger)
    assert env.library.num_clips == 3
    with pytest.raises(ValueError, match="keep the current clips"):
        env.set_library(MotionLibrary([synthetic_clip("other")]))
    env.close()


def test_compiled_tensor_ops_match_the_eager_env(train_library):
    """compile_tensor_ops changes speed only: observations, goals, history and rewards equal the eager env's."""
    import dataclasses

    cfg = EnvConfig(num_envs=3, randomization=RandomizationConfig.off(), nthread=2, seed=3)
    eager = TrackingEnv(cfg, train_library)
    compiled = TrackingEnv(dataclasses.replace(cfg, compile_tensor_ops=True), train_library)
    action = torch.linspace(-0.3, 0.3, 23).expand(3, 23)
    for _ in range(3):
        a, b = eager.step(action), compiled.step(action)
        torch.testing.assert_close(b.reward, a.reward, rtol=1e-5, atol=1e-5)
        for name in a.reward_terms:
            torch.testing.assert_close(b.reward_terms[name], a.reward_terms[name], rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(compiled.privileged_observation(), eager.privileged_observation(),
                                   rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(compiled.control_goal(), eager.control_goal(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(compiled.real_proprio(), eager.real_proprio(), rtol=1e-5, atol=1e-5)
    # resets of one world and of two: the same placed states and fresh histories
    for ids in (torch.tensor([1]), torch.tensor([0, 2])):
        clips, times = torch.zeros(len(ids), dtype=torch.long), torch.full((len(ids),), 0.7)
        eager.reset_to(ids, clips, times)
        compiled.reset_to(ids, clips, times)
        np.testing.assert_allclose(compiled.backend.qpos, eager.backend.qpos, atol=1e-6)
        torch.testing.assert_close(compiled.real_proprio(), eager.real_proprio(), rtol=1e-5, atol=1e-5)
        torch.testing.assert_close(compiled.privileged_observation(), eager.privileged_observation(),
                                   rtol=1e-5, atol=1e-5)
    eager.close()
    compiled.close()


def test_a_reference_placed_at_the_robot_keeps_its_motion(small_lib):
    from bfm.interface import INTERFACE
    from bfm.rotations import quat_from_yaw, quat_mul, quat_to_rpy

    env = make_env(small_lib, n=2)
    env.reset_to(torch.arange(2), torch.zeros(2, dtype=torch.long), torch.tensor([1.0, 2.0]))
    # carry the robots away from their clip: up to 1 m aside and turned by 1 and -0.5 rad
    ref = env.library.state(env.clip_ids, env.times)
    turn = quat_from_yaw(torch.tensor([1.0, -0.5]))
    moved = torch.cat((ref.root_pos + torch.tensor([[0.0, 0.7, 0.0], [-1.0, 0.2, 0.0]]),
                       quat_mul(turn, ref.root_quat), ref.joint_pos), -1)
    env.place(torch.arange(2), moved.double().numpy(), np.zeros((2, env.backend.model.nv)))
    before = env.control_goal()
    env.keep_reference_near_robot(torch.arange(2))
    now = env.reference()
    assert torch.allclose(now.root_pos[:, :2], env.robot.root_pos[:, :2], atol=1e-4)
    assert torch.allclose(quat_to_rpy(now.root_quat)[:, 2], quat_to_rpy(env.robot.root_quat)[:, 2], atol=1e-4)
    assert torch.allclose(now.joint_pos, ref.joint_pos) and torch.allclose(now.root_pos[:, 2], ref.root_pos[:, 2])
    after = env.control_goal()
    unplaced = ~torch.as_tensor(INTERFACE.expand(torch.as_tensor(INTERFACE.placing_elements)))
    # goals that say nothing of place are the same; those that do now say "here"
    assert torch.allclose(before[:, unplaced], after[:, unplaced], atol=1e-4)
    assert not torch.allclose(before[:, ~unplaced], after[:, ~unplaced], atol=1e-2)
    xy = INTERFACE.segment("root.pos")
    assert after[:, xy][:, :2].abs().max() < 0.05  # one step of the clip's motion, not 0.7 m
    # the body follows its root: link distances to the placed reference are a pose's, not a place's
    assert float(mean_link_distance(env.robot, now).max()) < 0.05
    # a reset plays the clip where it is again
    env.reset_to(torch.arange(2), torch.zeros(2, dtype=torch.long), torch.tensor([1.0, 2.0]))
    assert torch.allclose(env.reference().root_pos, env.library.state(env.clip_ids, env.times).root_pos)
    env.close()


def test_a_shifted_reference_moves_and_turns_about_its_root(small_lib):
    from bfm.rotations import quat_to_rpy, wrap_angle

    env = make_env(small_lib, n=2)
    env.reset_to(torch.arange(2), torch.zeros(2, dtype=torch.long), torch.tensor([1.0, 2.0]))
    before, robot = env.reference(), env.robot.root_pos.clone()
    offset = torch.tensor([[0.1, -0.05, 0.3], [0.0, 0.0, -0.2]])
    env.shift_reference(torch.arange(2), offset)
    now = env.reference()
    torch.testing.assert_close(now.root_pos[:, :2], before.root_pos[:, :2] + offset[:, :2], atol=1e-5, rtol=0)
    torch.testing.assert_close(now.root_pos[:, 2], before.root_pos[:, 2])
    turned = wrap_angle(quat_to_rpy(now.root_quat)[:, 2] - quat_to_rpy(before.root_quat)[:, 2])
    torch.testing.assert_close(turned, offset[:, 2], atol=1e-5, rtol=0)
    # the body turns with its root: the same pose about a moved root
    relative = lambda ref: (ref.body_pos - ref.root_pos[:, None]).norm(dim=-1)  # noqa: E731
    torch.testing.assert_close(relative(now), relative(before), atol=1e-5, rtol=0)
    assert torch.equal(env.robot.root_pos, robot)  # the robot stays where it was
    # the next frame, which goals and the teacher read, is moved too
    env.times += env.dt
    torch.testing.assert_close(env.ref_next.root_pos, env.reference().root_pos)
    with pytest.raises(ValueError, match="offset"):
        env.shift_reference(torch.arange(2), torch.zeros(2, 2))
    env.close()


def test_a_reference_kept_ahead_of_the_robot_leads_it_by_the_lead(small_lib):
    from bfm.rotations import quat_from_yaw, quat_mul, quat_to_rpy, wrap_angle

    env = make_env(small_lib, n=2)
    env.reset_to(torch.arange(2), torch.zeros(2, dtype=torch.long), torch.tensor([1.0, 2.0]))
    ref = env.library.state(env.clip_ids, env.times)
    turn = quat_from_yaw(torch.tensor([0.8, -0.3]))  # robots turned away from their clips' headings
    moved = torch.cat((ref.root_pos + torch.tensor([[0.0, 0.5, 0.0], [-0.4, 0.0, 0.0]]),
                       quat_mul(turn, ref.root_quat), ref.joint_pos), -1)
    env.place(torch.arange(2), moved.double().numpy(), np.zeros((2, env.backend.model.nv)))
    lead = torch.tensor([[0.1, 0.0, 0.05], [0.0, -0.06, -0.1]])  # 0.1 m ahead; 0.06 m to the right
    env.keep_reference_near_robot(torch.arange(2), lead=lead)
    now = env.reference()
    robot_yaw = quat_to_rpy(env.robot.root_quat)[:, 2]
    offset = now.root_pos[:, :2] - env.robot.root_pos[:, :2]
    c, s = torch.cos(robot_yaw), torch.sin(robot_yaw)
    local = torch.stack((c * offset[:, 0] + s * offset[:, 1], -s * offset[:, 0] + c * offset[:, 1]), -1)
    torch.testing.assert_close(local, lead[:, :2], atol=1e-4, rtol=0)  # in the robot's heading frame
    heading = wrap_angle(quat_to_rpy(now.root_quat)[:, 2] - robot_yaw)
    torch.testing.assert_close(heading, lead[:, 2], atol=1e-4, rtol=0)
    # what a goal's velocity elements say, unchanged by the placing
    from bfm.interface import INTERFACE

    velocity = env.control_goal()[:, [INTERFACE.element(n).start for n in ("root.lin_vel.x", "root.lin_vel.y",
                                                                            "root.ang_vel.z")]]
    env.times += env.dt  # control_goal is the next frame's: compare at the same time
    torch.testing.assert_close(env.reference_velocity(torch.arange(2)), velocity, atol=1e-4, rtol=0)
    env.close()


def test_which_masks_say_where_the_robot_should_be():
    from bfm.foundation.modes import mode_mask
    from bfm.interface import INTERFACE

    masks = torch.stack([torch.as_tensor(mode_mask(m)) for m in ("tracking", "vr", "locomotion", "joints_only",
                                                                  "none", "root_only")])
    assert INTERFACE.places(masks).tolist() == [True, True, False, False, False, True]


def test_a_leashed_reference_keeps_its_lead_up_to_the_leash(small_lib):
    from bfm.rotations import quat_from_yaw, quat_mul, quat_to_rpy, wrap_angle

    env = make_env(small_lib, n=3)
    env.reset_to(torch.arange(3), torch.zeros(3, dtype=torch.long), torch.tensor([1.0, 1.0, 1.0]))
    ref = env.library.state(env.clip_ids, env.times)
    # robots 0.05, 0.5 and 1.0 m behind their clips, the last also turned by 0.6 rad
    turn = quat_from_yaw(torch.tensor([0.0, 0.0, 0.6]))
    moved = torch.cat((ref.root_pos - torch.tensor([[0.05, 0.0, 0.0], [0.5, 0.0, 0.0], [0.0, 1.0, 0.0]]),
                       quat_mul(turn, ref.root_quat), ref.joint_pos), -1)
    env.place(torch.arange(3), moved.double().numpy(), np.zeros((3, env.backend.model.nv)))
    env.keep_reference_near_robot(torch.arange(3), max_distance=0.2, max_yaw=0.25)
    now = env.reference()
    gap = (now.root_pos[:, :2] - env.robot.root_pos[:, :2]).norm(dim=-1)
    assert gap[0] == pytest.approx(0.05, abs=2e-3)  # inside the leash: left where it was
    assert gap[1:].tolist() == pytest.approx([0.2, 0.2], abs=2e-3)  # pulled in to the leash, no further
    heading = wrap_angle(quat_to_rpy(now.root_quat)[:, 2] - quat_to_rpy(env.robot.root_quat)[:, 2])
    assert heading[:2].abs().max() < 1e-3 and float(heading[2].abs()) == pytest.approx(0.25, abs=1e-3)
    assert torch.allclose(now.joint_pos, ref.joint_pos)
    env.close()


def test_a_rephased_reference_steps_its_clock_to_the_robots_stride_within_its_bounds(assets):
    lib = MotionLibrary([synthetic_clip("stride", seconds=3.0, leg_swing=0.4)])
    env = make_env(lib, n=2)
    ids = torch.arange(2)
    env.reset_to(ids, torch.zeros(2, dtype=torch.long), torch.tensor([1.0, 1.0]))
    # the robots in the clip's pose of 1.2 s and 0.9 s, where their clips are at 1.0 s
    ahead = lib.state(torch.zeros(2, dtype=torch.long), torch.tensor([1.2, 0.9]))
    qvel = np.zeros((2, env.backend.model.nv))
    qvel[:, 6:] = ahead.joint_vel.numpy()
    env.place(ids, torch.cat((ahead.root_pos, ahead.root_quat, ahead.joint_pos), -1).double().numpy(), qvel)
    env.rephase_reference(ids, 0.1, 0.15)
    torch.testing.assert_close(env.times, torch.tensor([1.1, 0.9]), atol=1e-5, rtol=0)
    env.rephase_reference(ids, 0.1, 0.15)  # the first world's clock is held at its bound
    torch.testing.assert_close(env.times, torch.tensor([1.15, 0.9]), atol=1e-5, rtol=0)
    torch.testing.assert_close(env.clock_offset, torch.tensor([0.15, -0.1]), atol=1e-5, rtol=0)
    # the next reference is the moved clock's, placed where the clip was
    torch.testing.assert_close(env.ref_next.joint_pos, lib.state(env.clip_ids, env.times + env.dt).joint_pos)
    torch.testing.assert_close(env.ref_shift, torch.zeros(2, 3))
    env.reset_to(ids[:1], torch.zeros(1, dtype=torch.long), torch.tensor([0.5]))
    assert env.clock_offset.tolist() == pytest.approx([0.0, -0.1], abs=1e-6)
    env.close()
