import pytest
import torch
from conftest import synthetic_clip

from bfm.configs import RunConfig
from bfm.foundation.cvae import BFMCVAE, CVAEConfig
from bfm.foundation.latent import LatentRule, compose, latent_action, modulate
from bfm.foundation.modes import mode_mask
from bfm.goals import tracking_goal, velocity_goal, vr_goal
from bfm.interface import INTERFACE
from bfm.motion.library import MotionLibrary
from bfm.robot import G1, short_body_name
from bfm.rollout import command_goal, run_rollout
from bfm.sim.env import EnvConfig, TrackingEnv
from bfm.sim.randomization import RandomizationConfig

P, S = 25 * 75, 1104
TINY = CVAEConfig(latent_dim=8, prior_hidden=(32,), encoder_hidden=(32,), decoder_hidden=(32,))


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = BFMCVAE(P, S, 23, TINY)
    for p in m.encoder.parameters():  # give the encoder a non-zero residual
        torch.nn.init.normal_(p, std=0.05)
    return m


@pytest.fixture(scope="module")
def env(assets):
    lib = MotionLibrary([synthetic_clip("walk", seconds=3.0)])
    e = TrackingEnv(EnvConfig(num_envs=3, randomization=RandomizationConfig.off(), nthread=2), lib)
    yield e
    e.close()


def _filled(goal):
    return (goal != 0).any(0)


def test_each_goal_builder_fills_exactly_its_mask(train_library):
    ref = train_library.state(torch.tensor([0, 1]), torch.tensor([1.0, 2.0]))
    goal, mask = tracking_goal(ref, ref.root_pos, ref.root_quat)
    assert mask.all() and goal.shape == (2, INTERFACE.goal_dim)
    vr_targets = [ref.body_pos[:, G1.tracked_bodies.index(b)] for b in G1.vr_bodies]
    goal_vr, mask_vr = vr_goal(ref.root_pos, ref.root_quat, *vr_targets)
    dims = INTERFACE.expand(mask_vr[0])
    assert torch.equal(_filled(goal_vr), dims)
    assert INTERFACE.names_of(mask_vr[0]) == [f"keypoints.{short_body_name(b)}" for b in G1.vr_bodies]
    # With the robot on the reference, VR targets are exactly the tracking goal's VR keypoints.
    torch.testing.assert_close(goal_vr[:, dims], goal[:, dims])
    goal_v, mask_v = velocity_goal(2, 0.5, -0.2, 0.3)
    assert torch.equal(_filled(goal_v) | INTERFACE.expand(mask_v[0]), INTERFACE.expand(mask_v[0]))
    assert goal_v[0, INTERFACE.element("root.lin_vel.x").start] == 0.5
    assert goal_v[0, INTERFACE.element("root.ang_vel.z").start] == pytest.approx(0.3)
    with pytest.raises(ValueError, match="finite"):
        velocity_goal(1, float("nan"), 0, 0)
    with pytest.raises(ValueError, match="shape"):
        vr_goal(ref.root_pos, ref.root_quat, torch.zeros(4), *vr_targets[1:])


def test_composition_endpoints_equal_the_single_modes(model):
    proprio, goal = torch.randn(4, P), torch.randn(4, INTERFACE.goal_dim)
    a = torch.as_tensor(mode_mask("root_only")).expand(4, -1)
    b = torch.as_tensor(mode_mask("keypoints_only")).expand(4, -1)
    torch.testing.assert_close(compose(model, proprio, goal, a, b, 0.0), model.encode_prior(proprio, goal, a)[0])
    torch.testing.assert_close(compose(model, proprio, goal, a, b, 1.0), model.encode_prior(proprio, goal, b)[0])
    mid = compose(model, proprio, goal, a, b, 0.5)
    torch.testing.assert_close(mid, 0.5 * (model.encode_prior(proprio, goal, a)[0]
                                           + model.encode_prior(proprio, goal, b)[0]))
    with pytest.raises(ValueError):
        compose(model, proprio, goal, a, b, 1.5)


def test_modulation_at_zero_is_plain_tracking(model):
    proprio, goal = torch.randn(4, P), torch.randn(4, INTERFACE.goal_dim)
    full = torch.ones(4, INTERFACE.num_elements, dtype=torch.bool)
    torch.testing.assert_close(modulate(model, proprio, goal, full, 0.0), model.encode_prior(proprio, goal, full)[0])
    lam = 0.5
    mu, mu0 = model.encode_prior(proprio, goal, full)[0], model.encode_prior(proprio, goal, torch.zeros_like(full))[0]
    torch.testing.assert_close(modulate(model, proprio, goal, full, lam), 1.5 * mu - 0.5 * mu0)
    action, _ = latent_action(model, LatentRule(full[0]), proprio, goal)
    torch.testing.assert_close(action, model.act(proprio, goal, full))
    with pytest.raises(ValueError):
        modulate(model, proprio, goal, full, -1.0)


def test_a_modulated_blend_from_one_prior_pass_equals_the_formula(model):
    """The studio's tick takes the prior means of both modes and of the empty mask in one stacked pass."""
    proprio, goal = torch.randn(3, P), torch.randn(3, INTERFACE.goal_dim)
    a, b = torch.as_tensor(mode_mask("root_only")), torch.as_tensor(mode_mask("vr"))
    mu = [model.encode_prior(proprio, goal, m.expand(3, -1))[0] for m in (a, b, torch.zeros_like(a))]
    z = LatentRule(a, b, 0.25, 1.5).latent(model, proprio, goal)
    torch.testing.assert_close(z, 2.5 * (0.75 * mu[0] + 0.25 * mu[1]) - 1.5 * mu[2])
    per_world = LatentRule(a, b, torch.tensor([0.0, 0.5, 1.0])).latent(model, proprio, goal)
    torch.testing.assert_close(per_world[2], mu[1][2])


def test_rollout_records_states_actions_latents_and_metrics(model, env):
    env.reset_to(torch.arange(3), torch.zeros(3, dtype=torch.long), torch.zeros(3))
    rule = LatentRule(torch.as_tensor(mode_mask("tracking")))
    rec = run_rollout(model, env, rule, steps=5)
    assert rec.latents.shape == (5, 3, 8) and rec.actions.shape == (5, 3, 23)
    summary = rec.summary()
    assert summary["mpkpe"] > 0 and 0 < summary["survival"] <= 1
    env.reset_to(torch.arange(3), torch.zeros(3, dtype=torch.long), torch.zeros(3))
    commands = torch.tensor([[0.5, 0.0, 0.0], [0.5, 0.0, 0.2]])
    rec = run_rollout(model, env, LatentRule(torch.as_tensor(mode_mask("locomotion"))), steps=3,
                      goal_source=command_goal(commands))
    assert rec.root_pos.shape == (3, 3, 3)


def test_residual_policy_starts_as_the_bfm_and_trains(model, tmp_path, assets):
    from bfm.foundation.config import BFMTrainConfig
    from bfm.foundation.policy import BFMPolicy
    from bfm.proxy.config import PPOConfig
    from bfm.residual import ResidualPolicy, ResidualTrainConfig, ResidualTrainer

    bfm = BFMPolicy(model, BFMTrainConfig(cvae=TINY))
    lib = MotionLibrary([synthetic_clip("salto", seconds=2.0)])
    cfg = ResidualTrainConfig(
        env=EnvConfig(num_envs=4, randomization=RandomizationConfig.off(), nthread=2),
        ppo=PPOConfig(num_steps_per_env=4, num_mini_batches=2, num_learning_epochs=1, actor_hidden_dims=(16,),
                      critic_hidden_dims=(16,)),
        normalizer_warmup_steps=2, run=RunConfig(save_interval=1, update_threads=1),
    )
    trainer = ResidualTrainer(cfg, tmp_path, library=lib, bfm=bfm)
    assert trainer.env.termination.final == pytest.approx(0.3 + 0.02 * 2.0)
    residual = trainer.policy()
    env = trainer.env
    torch.testing.assert_close(residual(env), bfm(env))  # delta_a = 0 at initialisation
    trainer.train(2, progress=False)
    # the critic warms up first, with the residual frozen at zero
    assert trainer.critic_warmup_left == cfg.critic_warmup_iterations - 2
    torch.testing.assert_close(trainer.policy()(env), bfm(env))
    path = trainer.policy().save(tmp_path / "residual.pt")
    loaded = ResidualPolicy.load(path)
    torch.testing.assert_close(loaded(env), trainer.policy()(env))
    again = ResidualTrainer(cfg, tmp_path, library=lib, bfm=bfm)
    assert again.resume_latest() and again.iteration == 2


def test_tsne_has_one_point_per_latent_with_its_label(model, tmp_path, assets):
    import json

    from bfm import tsne
    from bfm.foundation.config import BFMTrainConfig
    from bfm.foundation.policy import BFMPolicy

    policy = BFMPolicy(model, BFMTrainConfig(cvae=TINY))
    latents, labels = tsne.collect_latents(policy, seconds=0.4, stride=1)
    assert latents.shape == (len(labels), 8)
    assert set(labels) <= {"standing", *tsne.BEHAVIOURS} and "standing" in labels
    points = tsne.project(latents, perplexity=5)
    assert points.shape == (len(labels), 2)
    png, js = tsne.save(points, labels, tmp_path)
    data = json.loads(js.read_text())
    assert len(data["points"]) == len(data["labels"]) == len(labels) and png.stat().st_size > 1000


def test_from_scratch_comparison_run_and_the_curves_figure(tmp_path, assets):
    import json

    from bfm.proxy.config import PPOConfig
    from bfm.reports import compare_runs
    from bfm.residual import ResidualPolicy, ResidualTrainConfig, ResidualTrainer

    lib = MotionLibrary([synthetic_clip("salto", seconds=2.0)])
    cfg = ResidualTrainConfig(
        base="none", env=EnvConfig(num_envs=4, randomization=RandomizationConfig.off(), nthread=2),
        ppo=PPOConfig(num_steps_per_env=4, num_mini_batches=2, num_learning_epochs=1, actor_hidden_dims=(16,),
                      critic_hidden_dims=(16,)),
        normalizer_warmup_steps=2, run=RunConfig(save_interval=1, update_threads=1),
    )
    trainer = ResidualTrainer(cfg, tmp_path / "scratch", library=lib)  # no BFM needed
    assert trainer.bfm is None
    obs = trainer.vec.get_observations()["policy"]
    assert obs.shape[-1] == trainer.env.real_proprio_dim + trainer.env.interface.goal_dim  # proprio + goal, no z
    trainer.train(2, progress=False)
    # the run's last iteration evaluates the clip (randomisation off): a row of evals.jsonl
    evals = [json.loads(line) for line in (tmp_path / "scratch" / "evals.jsonl").read_text().splitlines()]
    assert [e["iteration"] for e in evals] == [2] and evals[0]["env_steps"] == 2 * 4 * 4
    assert 0.0 <= evals[0]["success"] <= evals[0]["tracked"] <= 1.0 and evals[0]["mpkpe_mm"] > 0
    policy = ResidualPolicy.load(trainer.policy().save(tmp_path / "scratch.pt"))
    torch.testing.assert_close(policy(trainer.env), trainer.policy()(trainer.env))
    with pytest.raises(ValueError, match="base"):
        ResidualTrainer(ResidualTrainConfig(base="bogus"), tmp_path / "x", library=lib)
    # the side-by-side figure reads both runs' logs
    other = tmp_path / "other"
    other.mkdir()
    # iteration 1 has no finished episode (fresh worlds, near-zero deviation): not part of the curve
    (other / "progress.jsonl").write_text("".join(
        json.dumps({"iteration": i, "env_steps": 16 * i, "episode_length": 3.0 + i if i > 1 else float("nan"),
                    "mean_link_distance_mm": 90.0 - i if i > 1 else 5.0}) + "\n" for i in range(1, 5)))
    (other / "evals.jsonl").write_text("".join(
        json.dumps({"iteration": i, "env_steps": 16 * i, "success": float(i >= 3), "tracked": min(1.0, i / 3),
                    "mpkpe_mm": 80.0 - i}) + "\n" for i in (2, 3, 4)))
    png, summary = compare_runs([tmp_path / "scratch", other], ["scratch", "residual"], tmp_path / "cmp.png")
    assert png.stat().st_size > 1000
    assert summary["residual"]["best_deviation_mm"] == pytest.approx(87.0)  # of the 10-iteration running mean
    assert summary["scratch"]["env_steps"] == 2 * 4 * 4
    # first tracked at the first evaluation with success 1; "early" is the row nearest a quarter of the samples
    assert summary["residual"]["first_tracked_env_steps"] == 48 and summary["residual"]["evaluations"] == 3
    assert summary["residual"]["early_env_steps"] == 16 and summary["residual"]["early_deviation_mm"] is None
    with pytest.raises(ValueError, match="labels"):
        compare_runs([other], ["a", "b"], tmp_path / "x.png")
