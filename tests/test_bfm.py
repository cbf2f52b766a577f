import dataclasses
import json
import types
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from conftest import synthetic_clip

from bfm.configs import RunConfig
from bfm.foundation.config import BFMTrainConfig, DAggerConfig, MaskCurriculumConfig
from bfm.foundation.cvae import BFMCVAE, CVAEConfig, RunningNorm, gaussian_kl, load_cvae_weights
from bfm.foundation.dagger import DAggerTrainer
from bfm.foundation.masks import MaskCurriculum
from bfm.foundation.modes import MODES, mode_mask
from bfm.foundation.policy import BFMPolicy
from bfm.foundation.training_clips import styled_clips, take_base_name
from bfm.goals import command_track
from bfm.interface import INTERFACE
from bfm.metrics import planar_velocity
from bfm.motion.library import MotionLibrary
from bfm.motion.styles import STYLED_MARK
from bfm.onnx_export import export_onnx
from bfm.proxy.config import MiningConfig, PPOConfig, ProxyTrainConfig
from bfm.proxy.policy import ProxyPolicy
from bfm.proxy.trainer import ProxyTrainer
from bfm.robot import JOINT_NAMES_29
from bfm.rotations import quat_from_yaw, quat_mul, quat_to_rpy, wrap_angle
from bfm.sim.env import EnvConfig
from bfm.sim.randomization import RandomizationConfig

TINY_CVAE = CVAEConfig(latent_dim=8, prior_hidden=(32,), encoder_hidden=(32,), decoder_hidden=(32,))
ENV = EnvConfig(num_envs=6, randomization=RandomizationConfig.off(), nthread=2)
P, S = 25 * 75, 1104


@pytest.fixture(scope="module")
def tiny_lib(assets):
    return MotionLibrary([synthetic_clip("walk", seconds=3.0), synthetic_clip("stand", seconds=2.0, speed=0.0)])


@pytest.fixture(scope="module")
def proxy_checkpoint(tiny_lib, tmp_path_factory):
    cfg = ProxyTrainConfig(env=ENV,
                           ppo=PPOConfig(num_steps_per_env=4, actor_hidden_dims=(16,), critic_hidden_dims=(16,)),
                           mining=MiningConfig(enabled=False), normalizer_warmup_steps=2,
                           run=RunConfig(update_threads=1))
    out = tmp_path_factory.mktemp("proxy")
    trainer = ProxyTrainer(cfg, out, library=tiny_lib)
    trainer.train(1, progress=False)
    return trainer.policy().save(out / "proxy.pt")


def tiny_config(**kw) -> BFMTrainConfig:
    # no turns on the spot or long-held entries unless a test asks, the standing clip at 0.1: the tests count
    # the added clips
    kw = {"run": RunConfig(update_threads=1), "turning_share": 0.0, "reaching_share": 0.0, "standing_share": 0.1,
          "entry_holds_s": (0.5,),
          "command_switch_rate": 0.0, **kw}
    # no reference kicks unless a test asks: several tests check where the clips are
    return BFMTrainConfig(env=ENV, cvae=TINY_CVAE, dagger=DAggerConfig(num_steps_per_env=4, num_mini_batches=2,
                                                                       reference_kick_rate=0.0),
                          mining=MiningConfig(enabled=False), **kw)


def test_shapes_and_masking_semantics():
    model = BFMCVAE(P, S, 23, TINY_CVAE)
    n = 5
    proprio, goal = torch.randn(n, P), torch.randn(n, INTERFACE.goal_dim)
    mask = torch.as_tensor(mode_mask("vr")).expand(n, -1)
    mu, sigma = model.encode_prior(proprio, goal, mask)
    assert mu.shape == sigma.shape == (n, 8) and (sigma > 0).all()
    # Changing a masked-out element of the goal cannot change the prior.
    other = goal.clone()
    other[:, INTERFACE.segment("joints")] += 10.0
    torch.testing.assert_close(model.encode_prior(proprio, other, mask)[0], mu)
    # Changing a visible one does (at least for some input).
    hand = INTERFACE._by_name["keypoints.left_hand"].slice
    moved = goal.clone()
    moved[:, hand] += 1.0
    assert not torch.allclose(model.encode_prior(proprio, moved, mask)[0], mu)
    # A masked element and a zero-valued target are different inputs.
    zero_goal = goal.clone()
    zero_goal[:, hand] = 0.0 - model.goal_norm.mean[hand]  # normalises to exactly zero
    none = torch.zeros_like(mask)
    with_zero = mask.clone()
    assert not torch.allclose(model.encode_prior(proprio, zero_goal, none)[0],
                              model.encode_prior(proprio, zero_goal, with_zero)[0])
    assert model.act(proprio, goal, mask).shape == (n, 23)


def test_kl_is_zero_when_encoder_and_prior_agree():
    model = BFMCVAE(P, S, 23, TINY_CVAE)
    proprio, goal, priv = torch.randn(4, P), torch.randn(4, INTERFACE.goal_dim), torch.randn(4, S)
    mask = torch.ones(4, INTERFACE.num_elements, dtype=torch.bool)
    mu_p, sigma_p = model.encode_prior(proprio, goal, mask)
    kl = gaussian_kl(mu_p, sigma_p, mu_p, sigma_p)
    torch.testing.assert_close(kl, torch.zeros(4))
    mu_q, _ = model.encode_posterior(priv, mask, mu_p)  # zero-initialised residual
    torch.testing.assert_close(mu_q, mu_p)
    assert (gaussian_kl(mu_p + 1.0, sigma_p, mu_p, sigma_p) > 0).all()


def test_one_dagger_step_lowers_the_loss_on_a_fixed_batch(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    batch = trainer.collect()
    trainer.model.update_normalizers(batch["proprio"], batch["goal"], batch["privileged"])
    torch.manual_seed(0)
    before, _ = trainer.loss(batch)
    for _ in range(5):
        loss, _ = trainer.loss(batch)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
    torch.manual_seed(0)
    after, _ = trainer.loss(batch)
    assert after < before


def test_the_robust_loss_is_the_squared_error_near_zero_and_grows_with_its_root_far_away(tiny_lib, proxy_checkpoint,
                                                                                        tmp_path):
    trainer = DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(robust_scale=0.5)),
                            proxy_checkpoint, tmp_path, library=tiny_lib)
    error = torch.tensor([1e-4, 0.5, 500.0, 50000.0])
    robust = trainer._robust(error)
    assert robust[0] == pytest.approx(1e-4, rel=1e-3)  # small errors: the squared error itself
    assert (robust[1:] < error[1:]).all()
    assert robust[3] / robust[2] == pytest.approx(10.0, rel=0.05)  # 100x the error, ~10x the loss
    plain = DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(robust_scale=None)),
                          proxy_checkpoint, tmp_path / "plain", library=tiny_lib)
    assert torch.equal(plain._robust(error), error)
    batch = trainer.collect()  # the logged terms stay the plain squared errors
    _, parts = trainer.loss(batch)
    with torch.no_grad():
        mu_p, _ = trainer.model.encode_prior(batch["proprio"], batch["goal"], batch["mask"])
        deployed = trainer.model.decode(batch["proprio"], mu_p)
    assert parts["dagger_prior"] == pytest.approx(float((deployed - batch["teacher"]).pow(2).sum(-1).mean()), rel=1e-4)
    with pytest.raises(ValueError, match="robust_scale"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(robust_scale=0.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_the_velocity_head_learns_the_robots_own_velocity_and_old_files_load_without_it(
        tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    robot = trainer.env.robot
    first = planar_velocity(robot.root_quat, robot.root_lin_vel)
    batch = trainer.collect()
    # each step's label is the robot's planar root velocity in its heading frame as the step starts
    assert batch["velocity"].shape == (batch["proprio"].shape[0], 2) and batch["velocity"].abs().sum() > 0
    torch.testing.assert_close(batch["velocity"][:trainer.env.num_envs], first)
    trainer.model.update_normalizers(batch["proprio"], batch["goal"], batch["privileged"])
    before = trainer.loss(batch)[1]["velocity"]
    # it starts at zero: its first estimate is 0 m/s, its error the velocity's own square
    assert before == pytest.approx(float(batch["velocity"].pow(2).sum(-1).mean()), rel=1e-4)
    for _ in range(30):
        loss, _ = trainer.loss(batch)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
    assert trainer.loss(batch)[1]["velocity"] < 0.5 * before
    assert trainer.optimizer.param_groups[1]["params"] == list(trainer.model.velocity_head.parameters())
    # the deployed path does not use the head: a policy file saved before it existed loads and acts the same
    policy = trainer.policy()
    path = policy.save(tmp_path / "bfm.pt")
    data = torch.load(path, weights_only=False)
    data["model"] = {k: v for k, v in data["model"].items() if not k.startswith("velocity_head.")}
    torch.save(data, tmp_path / "old.pt")
    old = BFMPolicy.load(tmp_path / "old.pt")
    env_goal = trainer.env.control_goal()
    proprio, mask = trainer.env.real_proprio(), policy.mask.expand(trainer.env.num_envs, -1)
    torch.testing.assert_close(old.model.act(proprio, env_goal, mask), policy.model.act(proprio, env_goal, mask))
    data["model"]["prior.0.weight"] = data["model"].pop("prior.0.weight")[:, :3]
    torch.save(data, tmp_path / "bad.pt")
    with pytest.raises(Exception, match="prior.0.weight"):
        BFMPolicy.load(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="velocity_weight"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(velocity_weight=-1.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_bf16_rollouts_store_fp32_samples_with_the_teachers_labels_to_bf16_rounding(tiny_lib, proxy_checkpoint,
                                                                                     tmp_path):
    batches = {}
    for precision in ("off", "on"):  # same seed, so the same first state
        dagger = DAggerConfig(num_steps_per_env=1, num_mini_batches=2, reference_kick_rate=0.0,
                              rollout_precision=precision)
        trainer = DAggerTrainer(dataclasses.replace(tiny_config(), dagger=dagger), proxy_checkpoint,
                                tmp_path / precision, library=tiny_lib)
        batches[precision] = trainer.collect()
    exact, rounded = batches["off"], batches["on"]
    assert all(value.dtype in (torch.float32, torch.bool) for value in rounded.values())
    torch.testing.assert_close(rounded["privileged"], exact["privileged"])  # the env's work stays fp32
    torch.testing.assert_close(rounded["teacher"], exact["teacher"], atol=0.05, rtol=0.02)
    assert not torch.equal(rounded["teacher"], exact["teacher"])  # the passes did run in bf16
    with pytest.raises(ValueError, match="auto, on or off"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(rollout_precision="half")),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_the_deployed_path_term_trains_the_prior_mean_decoding(tiny_lib, proxy_checkpoint, tmp_path):
    dagger = DAggerConfig(num_steps_per_env=4, num_mini_batches=2, prior_path_weight=1.0)
    trainer = DAggerTrainer(dataclasses.replace(tiny_config(), dagger=dagger), proxy_checkpoint, tmp_path,
                            library=tiny_lib)
    batch = trainer.collect()
    trainer.model.update_normalizers(batch["proprio"], batch["goal"], batch["privileged"])
    _, parts = trainer.loss(batch)
    with torch.no_grad():  # the term is the deployed policy's error against the teacher
        mu_p, _ = trainer.model.encode_prior(batch["proprio"], batch["goal"], batch["mask"])
        deployed = trainer.model.decode(batch["proprio"], mu_p)
    assert parts["dagger_prior"] == pytest.approx(float((deployed - batch["teacher"]).pow(2).sum(-1).mean()), rel=1e-4)
    for _ in range(5):
        loss, _ = trainer.loss(batch)
        trainer.optimizer.zero_grad()
        loss.backward()
        trainer.optimizer.step()
    assert trainer.loss(batch)[1]["dagger_prior"] < parts["dagger_prior"]
    assert set(trainer.update(batch)) == {"dagger", "kl", "dagger_prior", "velocity"}
    paper = dataclasses.replace(tiny_config(), dagger=dataclasses.replace(dagger, prior_path_weight=0.0))
    assert "dagger_prior" not in DAggerTrainer(paper, proxy_checkpoint, tmp_path / "paper",
                                               library=tiny_lib).loss(batch)[1]  # the paper's objective: off
    with pytest.raises(ValueError, match="prior_path_weight"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(prior_path_weight=-1.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_mask_curriculum_moves_p_towards_half_on_the_threshold():
    # the paper's pure Bernoulli masks (no named modes)
    cur = MaskCurriculum(MaskCurriculumConfig(decay=0.5, episode_length_threshold=100, named_mode_prob=0.0))
    assert cur.p == 1.0
    cur.update(50)
    assert cur.p == 1.0
    cur.update(150)
    assert cur.p == pytest.approx(0.75)
    for _ in range(30):
        cur.update(150)
    assert cur.p == pytest.approx(0.5, abs=1e-6)
    masks = cur.sample(4000, INTERFACE, torch.Generator().manual_seed(0))
    assert abs(masks.float().mean().item() - 0.5 * 0.95) < 0.02
    assert (masks.sum(-1) == 0).float().mean() > 0.02  # some empty masks for the unconditional prior


def test_checkpoint_round_trip_and_resume(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    trainer.train(2, progress=False)
    other = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert other.resume_latest() and other.iteration == 2
    for a, b in zip(trainer.model.state_dict().values(), other.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    # the learning rate is the config's on resume, not the one stored with Adam's moments
    faster = tiny_config()
    faster = dataclasses.replace(faster, dagger=dataclasses.replace(faster.dagger, learning_rate=1e-3))
    retuned = DAggerTrainer(faster, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert retuned.resume_latest() and retuned.optimizer.param_groups[0]["lr"] == 1e-3
    assert retuned.optimizer.state_dict()["state"], "Adam's moments are restored"
    path = trainer.policy().save(tmp_path / "bfm.pt")
    loaded = BFMPolicy.load(path)
    env = trainer.env
    torch.testing.assert_close(loaded(env), trainer.policy()(env))
    with pytest.raises(FileNotFoundError):
        BFMPolicy.load(tmp_path / "missing.pt")
    with pytest.raises(ValueError, match="not a BFM checkpoint"):
        BFMPolicy.load(proxy_checkpoint)


def test_resuming_with_other_teacher_weights_is_refused(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path / "run", library=tiny_lib)
    trainer.train(1, progress=False)
    assert trainer.teacher["fingerprint"] == ProxyPolicy.load(proxy_checkpoint).fingerprint
    changed = ProxyPolicy.load(proxy_checkpoint)
    with torch.no_grad():
        next(changed.actor.parameters()).add_(0.01)
    other_teacher = changed.save(tmp_path / "other_proxy.pt")
    other = DAggerTrainer(tiny_config(), other_teacher, tmp_path / "run", library=MotionLibrary(tiny_lib.clips))
    with pytest.raises(ValueError, match="other teacher weights"):
        other.resume_latest()
    # The command resumes from the run's own teacher file unless --proxy names a copy of it.
    from bfm.commands.train_cmd import DEFAULT_TEACHER, teacher_path

    state = torch.load(tmp_path / "run" / "checkpoints" / "latest.pt", weights_only=False)
    assert teacher_path(state, None) == Path(proxy_checkpoint)
    assert teacher_path(state, tmp_path / "copy.pt") == tmp_path / "copy.pt"
    assert teacher_path(None, None) == DEFAULT_TEACHER


def test_onnx_export_matches_torch_on_real_inputs(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    batch = trainer.collect()
    trainer.model.update_normalizers(batch["proprio"], batch["goal"], batch["privileged"])
    path = export_onnx(trainer.model, tmp_path / "bfm.onnx")
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    proprio, goal, mask = batch["proprio"][:7], batch["goal"][:7], batch["mask"][:7]
    mask[3:] = torch.as_tensor(mode_mask("vr"))
    expected = trainer.model.act(proprio, goal, mask).numpy()
    got = session.run(None, {"proprio": proprio.numpy(), "goal": goal.numpy(), "mask": mask.float().numpy()})[0]
    np.testing.assert_allclose(got, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize(("skips", "rate"), [(False, False), (True, False), (False, True), (True, True)])
def test_the_folded_deployed_path_computes_what_the_cvae_does(tiny_lib, proxy_checkpoint, tmp_path, skips, rate):
    from bfm.foundation.cvae import FoldedBFM

    config = dataclasses.replace(tiny_config(), cvae=dataclasses.replace(TINY_CVAE, linear_skips=skips, goal_rate=rate))
    trainer = DAggerTrainer(config, proxy_checkpoint, tmp_path, library=tiny_lib)
    batch = trainer.collect()
    model = trainer.model
    assert batch["goal"].shape[1] == INTERFACE.goal_dim * (2 if rate else 1)
    # normaliser means and spreads away from 0 and 1, so that a fold that drops them shows
    model.update_normalizers(batch["proprio"], batch["goal"] * 3.0 + 1.0, batch["privileged"])
    with torch.no_grad():  # trained-looking weights on every input, the mask flags' columns included
        layers = [model.prior[0], model.decoder[0]]
        layers += [model.prior_skip, model.decoder_skip] if skips else []
        layers += [model.goal_rate_in] + ([model.goal_rate_skip] if skips else []) if rate else []
        for layer in layers:
            layer.weight.normal_(0.0, 0.05)
    folded = FoldedBFM(model)
    proprio, goal, mask = batch["proprio"][:9], batch["goal"][:9], batch["mask"][:9]
    mask[3:6] = torch.as_tensor(mode_mask("vr"))
    mask[6:] = False  # the empty mask: what modulation subtracts
    torch.testing.assert_close(folded.act(proprio, goal, mask), model.act(proprio, goal, mask), atol=1e-4, rtol=1e-4)
    if rate:  # a goal without its rate is a still one, folded or not
        still = goal[:, :INTERFACE.goal_dim]
        zero_rate = torch.cat((still, torch.zeros_like(still)), -1)
        torch.testing.assert_close(folded.act(proprio, still, mask), model.act(proprio, zero_rate, mask),
                                   atol=1e-4, rtol=1e-4)
        assert not torch.allclose(model.act(proprio, still, mask), model.act(proprio, goal, mask), atol=1e-3)
    mu, sigma = model.encode_prior(proprio, goal, mask)
    for got, want in zip(folded.encode_prior(proprio, goal, mask), (mu, sigma), strict=True):
        torch.testing.assert_close(got, want.detach(), atol=1e-4, rtol=1e-4)
    z = torch.randn(9, model.config.latent_dim)
    torch.testing.assert_close(folded.decode(proprio, z), model.decode(proprio, z).detach(), atol=1e-4, rtol=1e-4)
    with torch.no_grad():  # a snapshot: training the CVAE on does not change it
        model.prior[2].weight.add_(1.0)
    torch.testing.assert_close(folded.decode(proprio, z), folded.decode(proprio, z))
    assert not torch.allclose(model.act(proprio, goal, mask), folded.act(proprio, goal, mask), atol=1e-3)


def test_named_modes():
    assert mode_mask("tracking").all()
    assert mode_mask("vr").sum() == 3
    assert INTERFACE.names_of(mode_mask("locomotion"))[:2] == ["root.pos.z", "root.rpy.roll"]
    assert set(MODES) >= {"tracking", "vr", "locomotion", "root_only", "keypoints_only", "joints_only"}
    from bfm.interface import MaskError

    with pytest.raises(MaskError, match="unknown control mode"):
        mode_mask("dance")


def test_baseline_mask_strategies():
    gen = torch.Generator().manual_seed(0)
    fixed = MaskCurriculum(MaskCurriculumConfig(strategy="fixed", mode="vr")).sample(50, INTERFACE, gen)
    assert torch.equal(fixed, torch.as_tensor(mode_mask("vr")).expand(50, -1))
    hover_cfg = MaskCurriculumConfig(strategy="hover", initial_p=0.5)
    hover = MaskCurriculum(hover_cfg).sample(400, INTERFACE, gen)
    modes = [torch.as_tensor(mode_mask(m)) for m in hover_cfg.hover_modes]
    for row in hover:
        assert row.any() and any(torch.equal(row & m, row) for m in modes)  # within one mode
    assert hover.float().mean() < 0.5  # sparser than a full mode


def test_named_mode_masks_beside_bernoulli_ones():
    gen = torch.Generator().manual_seed(0)
    cfg = MaskCurriculumConfig(initial_p=0.5, empty_mask_prob=0.0, named_mode_prob=1.0,
                               named_modes=("vr", "locomotion"), named_mode_weights=(1.0, 1.0))
    masks = MaskCurriculum(cfg).sample(200, INTERFACE, gen)
    vr, locomotion = (torch.as_tensor(mode_mask(m)) for m in ("vr", "locomotion"))
    assert all(torch.equal(row, vr) or torch.equal(row, locomotion) for row in masks)
    assert 50 < sum(torch.equal(row, vr) for row in masks) < 150
    with pytest.raises(ValueError, match="same length"):
        MaskCurriculum(dataclasses.replace(cfg, named_mode_weights=(1.0,))).sample(4, INTERFACE, gen)


def test_kl_weight_ramp():
    constant = DAggerConfig(kl_weight=0.01)
    assert constant.kl_weight_at(0) == constant.kl_weight_at(10_000) == 0.01
    ramp = DAggerConfig(kl_weight=0.01, kl_weight_final=0.05, kl_ramp=(100, 200))
    assert ramp.kl_weight_at(50) == 0.01 and ramp.kl_weight_at(150) == pytest.approx(0.03)
    assert ramp.kl_weight_at(200) == ramp.kl_weight_at(5000) == 0.05


def test_posterior_latent_diagnostic(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    for p in trainer.deployed_model.encoder.parameters():
        torch.nn.init.normal_(p, std=0.05)
    policy = trainer.policy()
    prior, posterior = policy(trainer.env), policy.with_latent("posterior")(trainer.env)
    assert prior.shape == posterior.shape and not torch.allclose(prior, posterior)
    with pytest.raises(ValueError, match="latent"):
        policy.with_latent("bogus")


def test_half_precision_policy_file(tiny_lib, proxy_checkpoint, tmp_path):
    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    trainer.train(1, progress=False)
    full, half = trainer.policy().save(tmp_path / "f.pt"), trainer.policy().save(tmp_path / "h.pt", half=True)
    stored = torch.load(half, weights_only=False)["model"]
    assert stored["decoder.0.weight"].dtype == torch.float16 and stored["proprio_norm.mean"].dtype == torch.float32
    assert half.stat().st_size < 0.7 * full.stat().st_size
    torch.testing.assert_close(BFMPolicy.load(half)(trainer.env), BFMPolicy.load(full)(trainer.env),
                               atol=5e-3, rtol=1e-2)


def test_mining_logs_the_deployed_and_the_encoder_path(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.reports import learning_curve, read_curve_csv, write_curve_csv

    cfg = dataclasses.replace(tiny_config(), mining=MiningConfig(interval=1, max_eval_seconds=0.2))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=tiny_lib)
    for model in (trainer.model, trainer.deployed_model):  # an encoder that differs from the prior
        for p in model.encoder.parameters():
            torch.nn.init.normal_(p, std=0.05)
    trainer.train(1, progress=False)
    record = json.loads((tmp_path / "mining.jsonl").read_text().splitlines()[-1])
    prior, posterior = record["eval"], record["eval_posterior"]
    # the split's clips (the standing clip is not mined: its share is fixed)
    assert [c["clip"] for c in prior["clips"]] == [c["clip"] for c in posterior["clips"]] == list(tiny_lib.names)
    assert np.isfinite(prior["mean"]["mpkpe"]) and np.isfinite(posterior["mean"]["mpkpe"])
    assert prior["mean"]["mpkpe"] != posterior["mean"]["mpkpe"]
    assert learning_curve(tmp_path, tmp_path / "curve.png").stat().st_size > 0
    # the compact CSV keeps both paths' evaluations and the losses, and draws the same curve
    assert write_curve_csv(tmp_path, tmp_path / "curve.csv", every=1) == 1
    progress, mining = read_curve_csv(tmp_path / "curve.csv")
    assert "loss/dagger_prior" in progress[0] and "episode_return" not in progress[0]
    assert mining[0]["eval_posterior"]["mean"]["mpkpe"] == pytest.approx(posterior["mean"]["mpkpe"], abs=0.01)
    assert learning_curve(tmp_path / "curve.csv", tmp_path / "curve_csv.png").stat().st_size > 0


def _old_layout(config) -> dict:
    """A stored config as checkpoints wrote it before the run settings moved into ``run``."""
    from bfm.configs import to_dict

    data = to_dict(config)
    return {**{k: v for k, v in data.items() if k != "run"}, **data["run"]}


def test_configs_of_the_old_flat_layout_load():
    from bfm.configs import from_dict

    config = tiny_config(run=RunConfig(max_iterations=77, update_threads=1, seed=5))
    assert from_dict(BFMTrainConfig, _old_layout(config)) == config
    # fields the old layout did not store take the trainer's own defaults (the proxy collects on 2 threads)
    old = {k: v for k, v in _old_layout(ProxyTrainConfig()).items() if k != "torch_threads"}
    assert from_dict(ProxyTrainConfig, old).run.torch_threads == 2
    with pytest.raises(ValueError, match="unknown config keys"):
        from_dict(BFMTrainConfig, {**_old_layout(config), "no_such_field": 1})


def test_a_run_checkpointed_in_the_old_layout_resumes(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.checkpoints import resume_config
    from bfm.configs import from_dict

    DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib).train(1, progress=False)
    latest = tmp_path / "checkpoints" / "latest.pt"
    state = torch.load(latest, weights_only=False)
    torch.save({**state, "config": _old_layout(from_dict(BFMTrainConfig, state["config"]))}, latest)
    config, _ = resume_config(tmp_path, BFMTrainConfig, tiny_config(run=RunConfig(max_iterations=3)))
    assert config.run.max_iterations == 3 and config.cvae == TINY_CVAE
    trainer = DAggerTrainer(config, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert trainer.resume_latest() and trainer.iteration == 1
    assert BFMPolicy.load(latest).config.cvae == TINY_CVAE  # the policy loader reads it too


def test_locomotion_episodes_may_take_their_clips_command_track(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.goals import COMMAND_ELEMENTS, command_track, velocity_goal

    cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode="locomotion"), command_goal_prob=1.0,
                      command_goal_category="all", command_hold_s=0.0)
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert trainer.command_worlds.all()  # every world is in the locomotion mode, every clip has a command
    lib, env, n = trainer.library, trainer.env, trainer.env.num_envs
    walk = lib.clip_index("walk")
    batch = trainer.collect()
    assert batch["goal"].shape[0] == n * 4
    # a world's command is its clip's command track at the reference's next frame, sent as the studio sends
    # it (velocity_goal: base height, level trunk), not the reference's velocity, height and tilt
    times = torch.linspace(0.0, float(lib.duration[walk]) - 0.1, n)
    env.reset_to(torch.arange(n), torch.full((n,), walk), times)
    trainer.command_worlds[:] = True
    track = command_track(lib.clips[walk], cfg.command_window_s)
    goal = trainer._goals()
    for world in range(n):
        frame = min(int(round((float(times[world]) + env.dt) * float(lib.fps[walk]))), len(track) - 1)
        deployed, _ = velocity_goal(1, *track[frame].tolist())
        torch.testing.assert_close(goal[world], deployed[0])
    # held (command_hold_s), the track is constant over each span at its value mid-span
    held = DAggerTrainer(dataclasses.replace(cfg, command_hold_s=0.5), proxy_checkpoint, tmp_path / "held",
                         library=MotionLibrary(tiny_lib.clips))
    rows = held.command_table[int(held.library.start[walk]):][:len(track)]
    assert torch.equal(rows[:25], track[12].expand(25, 3)) and torch.equal(rows[25:50], track[37].expand(25, 3))
    standing = lib.clip_index("standing")
    env.reset_to(torch.arange(n), torch.full((n,), standing), times.clamp(max=1.0))
    assert torch.equal(trainer._goals()[:, COMMAND_ELEMENTS], torch.zeros(n, 3))
    # the track averages the clip's velocity over the window: a constant velocity stays, a swing goes
    t = np.arange(200) / 50.0  # 4 s at 50 fps, swinging at 1 Hz about 0.8 m/s
    velocity = np.stack([0.8 + 0.3 * np.sin(2 * np.pi * t), np.zeros(200), np.zeros(200)], -1)
    clip = types.SimpleNamespace(fps=50.0, root_quat=np.tile([1.0, 0.0, 0.0, 0.0], (200, 1)),
                                 root_lin_vel=velocity, root_ang_vel=np.zeros((200, 3)))
    averaged = command_track(clip, window_s=1.0)
    assert averaged.shape == (200, 3)
    torch.testing.assert_close(averaged[50:150, 0], torch.full((100,), 0.8), atol=0.02, rtol=0.0)
    # on an entry from standing the command is the walk's from the first frame (entry_command_step_s); with
    # no step it is the raw track: zero while the clip stands still, rising with it
    for step_s in (2.5, 0.0):
        entering = DAggerTrainer(dataclasses.replace(cfg, standing_start_share=0.5, standing_start_category="all",
                                                     entry_command_step_s=step_s),
                                 proxy_checkpoint, tmp_path / f"e{step_s}", library=MotionLibrary(tiny_lib.clips))
        entry = entering.library.clip_index("walk@from_standing")
        env, n = entering.env, entering.env.num_envs
        env.reset_to(torch.arange(n), torch.full((n,), entry), torch.zeros(n))
        entering.command_worlds[:] = True
        at_start = entering._goals()[:, COMMAND_ELEMENTS]
        later = command_track(entering.library.clips[entry], cfg.command_window_s)[int(step_s * 50)]
        if step_s:
            assert later[0] > 0.1 and torch.allclose(at_start, later.expand(n, 3), atol=1e-4)
        else:
            assert torch.allclose(at_start, torch.zeros(n, 3), atol=1e-4)
    # only worlds in the locomotion mode's mask are command worlds
    mixed = DAggerTrainer(tiny_config(command_goal_prob=1.0, command_goal_category="all"), proxy_checkpoint,
                          tmp_path / "b", library=MotionLibrary(tiny_lib.clips))
    locomotion = (mixed.masks == torch.as_tensor(mode_mask("locomotion"))).all(-1)
    assert torch.equal(mixed.command_worlds, locomotion)
    other = DAggerTrainer(dataclasses.replace(cfg, command_goal_category="locomotion"), proxy_checkpoint,
                          tmp_path / "c", library=MotionLibrary(tiny_lib.clips))
    standing = other.library.clip_index("standing")
    assert torch.equal(other.command_worlds, other.env.clip_ids == standing)
    with pytest.raises(ValueError, match="command_goal_prob"):
        DAggerTrainer(tiny_config(command_goal_prob=1.5), proxy_checkpoint, tmp_path / "d",
                      library=MotionLibrary(tiny_lib.clips))


def test_a_run_starts_from_a_policy_file_of_the_same_teacher(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.commands.train_cmd import export_bfm

    first = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path / "run", library=tiny_lib)
    first.train(2, progress=False)
    first.masks_curriculum.p = 0.8
    first.miner.library.weights = torch.linspace(0.5, 2.0, len(first.miner.library.weights))
    first.env.curriculum.scale = 0.7
    first.save()
    export_bfm(tmp_path / "run", output=tmp_path / "bfm.pt")
    fresh = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path / "new", library=MotionLibrary(tiny_lib.clips))
    restored = fresh.init_from_policy(tmp_path / "bfm.pt")
    assert "mask p 0.800" in restored and fresh.iteration == 2 and fresh.env_steps == first.env_steps
    # the same as a learner file: continued from the same way, and not a model the studio lists
    from studio.policy import stored_kind

    export_bfm(tmp_path / "run", output=tmp_path / "bfm_learner.pt", learner=True)
    assert stored_kind(tmp_path / "bfm_learner.pt") is None and stored_kind(tmp_path / "bfm.pt") == "bfm"
    assert "mining weights" in DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path / "l",
                                             library=MotionLibrary(tiny_lib.clips)
                                             ).init_from_policy(tmp_path / "bfm_learner.pt")
    # the clips' mining weights and the env's curriculum go on from the file too
    assert "mining weights" in restored and fresh.env.curriculum.scale == pytest.approx(0.7)
    assert torch.allclose(fresh.miner.library.weights, first.miner.library.weights)
    # the file holds the deployed (averaged) weights: training continues from them
    for a, b in zip(first.deployed_model.state_dict().values(), fresh.model.state_dict().values(), strict=True):
        assert torch.equal(a, b)
    fresh.train(1, progress=False)
    assert fresh.iteration == 3
    # a run that adds linear skips starts from a file without them: the same actions, the skips at zero
    skipped = DAggerTrainer(dataclasses.replace(tiny_config(), cvae=dataclasses.replace(TINY_CVAE, linear_skips=True)),
                            proxy_checkpoint, tmp_path / "skips", library=MotionLibrary(tiny_lib.clips))
    skipped.init_from_policy(tmp_path / "bfm.pt")
    assert not skipped.model.prior_skip.weight.any() and not skipped.model.decoder_skip.weight.any()
    proprio, goal, mask = skipped.env.real_proprio(), skipped.env.control_goal(), skipped.masks
    torch.testing.assert_close(skipped.model.act(proprio, goal, mask), first.deployed_model.act(proprio, goal, mask))
    skipped.train(1, progress=False)
    assert skipped.model.decoder_skip.weight.any()  # and then they learn
    # another teacher's (or an unrecorded) fingerprint is refused
    changed = ProxyPolicy.load(proxy_checkpoint)
    with torch.no_grad():
        next(changed.actor.parameters()).add_(0.01)
    other = DAggerTrainer(tiny_config(), changed.save(tmp_path / "other.pt"), tmp_path / "other",
                          library=MotionLibrary(tiny_lib.clips))
    with pytest.raises(ValueError, match="fingerprint"):
        other.init_from_policy(tmp_path / "bfm.pt")
    with pytest.raises(ValueError, match="no teacher fingerprint"):
        fresh.init_from_policy(first.policy().save(tmp_path / "bare.pt"))


def test_velocity_commands_from_a_standing_start(tiny_lib, proxy_checkpoint, tmp_path, capsys):
    from bfm.commands.eval_cmd import eval_commands
    from bfm.velocity_eval import COMMANDS, follow_commands

    policy = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib).policy()
    results, overall = follow_commands(policy, ENV, worlds=2, seconds=0.4)
    assert [r.name for r in results] == list(COMMANDS) and COMMANDS["forward 0.5"] == (0.5, 0.0, 0.0)
    assert all(r.world_minutes == pytest.approx(2 * 0.4 / 60) for r in results)
    assert overall.falls == sum(r.falls for r in results) and np.isfinite(overall.speed_error)
    assert results[0].speed_error < 0.5  # the untrained BFM stands at first: little speed when told to stand
    assert all(np.isnan(r.velocity).all() for r in results)  # nothing after the settling time of 3 s
    settled, _ = follow_commands(policy, ENV, worlds=1, seconds=0.6, commands={"stand still": (0.0, 0.0, 0.0)},
                                 settle_s=0.2)
    assert np.isfinite(settled[0].velocity).all() and abs(settled[0].velocity[0]) < 1.0
    path = policy.save(tmp_path / "bfm.pt")
    assert eval_commands(path, worlds=1, seconds=0.2, randomize="on", output=tmp_path / "c.json") == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert last.startswith("commands: falls_per_min=") and " speed_err=" in last and " yaw_err=" in last
    text = (tmp_path / "c.json").read_text()
    assert set(json.loads(text)["on"]["commands"]) == set(COMMANDS)
    # strict JSON: no NaN where there is no one velocity (seconds below the settling time, all commands)
    assert "NaN" not in text and json.loads(text)["on"]["all"]["velocity"] == [None, None, None]


def test_the_teacher_reference_of_the_commands(tiny_lib, proxy_checkpoint, tmp_path, capsys):
    """The teacher on the clips nearest two commands: falls standing, and its walk's speed and swing."""
    from bfm.commands.eval_cmd import eval_commands
    from bfm.velocity_eval import teacher_reference

    proxy = ProxyPolicy.load(proxy_checkpoint)
    reference = teacher_reference(proxy, worlds=2, seconds=0.4, settle_s=0.1, walk=("walk", 0.6), library=tiny_lib)
    assert reference["walk"] == "walk strides x0.6" and reference["stand_falls_per_min"] >= 0
    assert np.isfinite(reference["walk_speed"]) and reference["walk_speed_err"] >= 0
    with pytest.raises(KeyError):
        teacher_reference(proxy, worlds=1, seconds=0.2, walk=("moonwalk", 0.6), library=tiny_lib)
    policy = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib).policy()
    path = policy.save(tmp_path / "bfm.pt")
    assert eval_commands(path, worlds=1, seconds=0.2, randomize="off", teacher=proxy_checkpoint,
                         output=tmp_path / "c.json") == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert out[0].startswith("randomisation off: teacher: standing") and out[-1].startswith("commands: ")
    # the synthetic walk is shorter than the settling time: no speed, but the entry is there
    assert set(json.loads((tmp_path / "c.json").read_text())["off"]["teacher"]) >= {"stand_falls_per_min", "walk_speed"}


def test_eval_bfm_judges_vr_and_locomotion_by_falling(tiny_lib, proxy_checkpoint, tmp_path, capsys):
    from bfm.commands.eval_cmd import eval_bfm

    clips = tmp_path / "clips"
    for clip in tiny_lib.clips:
        clip.save(clips / f"{clip.name}.npz")
    path = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib).policy().save(tmp_path / "b.pt")
    for mode, by_falling in (("vr", True), ("locomotion", True), ("tracking", False)):
        out = tmp_path / f"{mode}.json"
        assert eval_bfm(path, mode=mode, split="all", motion_dir=clips, output=out) == 0
        assert ("judged by falling" in capsys.readouterr().out) == by_falling
        mean = json.loads(out.read_text())["off"]["mean"]
        assert 0 < mean["mpkpe_vr"] < 1e4 and np.isfinite(mean["mpkpe"])
    # behaviour modulation acts on another latent, so the tracking differs; a negative lambda is refused
    plain = json.loads((tmp_path / "tracking.json").read_text())["off"]["mean"]["mpkpe"]
    modulated = tmp_path / "m.json"
    assert eval_bfm(path, mode="tracking", split="all", motion_dir=clips, output=modulated, modulation=1.5) == 0
    assert "lambda 1.5" in capsys.readouterr().out
    assert json.loads(modulated.read_text())["off"]["mean"]["mpkpe"] != plain
    with pytest.raises(SystemExit, match="--modulation"):
        eval_bfm(path, mode="tracking", split="all", motion_dir=clips, modulation=-0.5)


def test_learning_rate_ramp():
    d = DAggerConfig(learning_rate=6e-4, learning_rate_final=1e-4, lr_ramp=(100, 200))
    assert d.learning_rate_at(50) == 6e-4 and d.learning_rate_at(250) == 1e-4
    assert d.learning_rate_at(150) == pytest.approx(3.5e-4)
    assert DAggerConfig(learning_rate=6e-4).learning_rate_at(10_000) == 6e-4


def test_the_deployed_weights_are_an_average_of_the_trained_ones(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, ema_decay=0.5))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    start = {k: v.clone() for k, v in trainer.model.state_dict().items()}
    trainer.train(1, progress=False)
    trained, averaged = trainer.model.state_dict(), trainer.deployed_model.state_dict()
    key = "decoder.0.weight"
    # between where training started and where it is now, neither end
    assert not torch.equal(averaged[key], trained[key]) and not torch.equal(averaged[key], start[key])
    assert torch.equal(averaged["proprio_norm.mean"], trained["proprio_norm.mean"])  # statistics copied
    assert trainer.policy().model is trainer.deployed_model
    # a training checkpoint deploys (and exports) the average; a resume keeps both
    path = trainer.save()
    assert torch.equal(BFMPolicy.load(path).model.state_dict()[key], averaged[key])
    again = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert again.resume_latest()
    assert torch.equal(again.model.state_dict()[key], trained[key])
    assert torch.equal(again.deployed_model.state_dict()[key], averaged[key])
    with pytest.raises(ValueError, match="ema_decay"):
        DAggerTrainer(dataclasses.replace(cfg, dagger=DAggerConfig(ema_decay=1.0)), proxy_checkpoint,
                      tmp_path / "x", library=MotionLibrary(tiny_lib.clips))


def test_standing_and_standing_starts_get_their_shares_of_episode_starts(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config(standing_share=0.2, standing_start_share=0.3, standing_start_category="all")
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert trainer.library.names == [*tiny_lib.names, "standing", "walk@from_standing", "stand@from_standing"]
    assert trainer.mined.names == tiny_lib.names  # mining weighs the split's clips only

    def shares():
        return (trainer.library.weights / trainer.library.weights.sum()).tolist()

    assert shares()[2:] == pytest.approx([0.2, 0.15, 0.15])
    # mining reweights the split's clips; the added clips keep their shares
    trainer.mined.weights = torch.tensor([5.0, 0.1])
    trainer._sync_weights()
    assert shares()[2:] == pytest.approx([0.2, 0.15, 0.15])
    assert shares()[0] / shares()[1] == pytest.approx(50.0)
    none = DAggerTrainer(tiny_config(standing_share=0.0, standing_start_share=0.0), proxy_checkpoint,
                         tmp_path / "none", library=MotionLibrary(tiny_lib.clips))
    assert none.library is none.mined and none.library.names == tiny_lib.names
    # the default category (locomotion clips of motions/splits.json) has none of the synthetic clips
    assert DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path / "d", library=MotionLibrary(tiny_lib.clips)
                         ).library.names == [*tiny_lib.names, "standing"]
    # named clips played faster take their own share
    fast = DAggerTrainer(tiny_config(standing_start_share=0.0, retimed_clips=("walk",), retimed_share=0.1),
                         proxy_checkpoint, tmp_path / "fast", library=MotionLibrary(tiny_lib.clips))
    assert fast.library.names == [*tiny_lib.names, "standing", "walk@x0.85", "walk@x1.15"]
    assert (fast.library.weights / fast.library.weights.sum()).tolist()[2:] == pytest.approx([0.1, 0.05, 0.05])
    # named clips played backwards take theirs, and count as takes of their clip
    back = DAggerTrainer(tiny_config(standing_start_share=0.0, reversed_clips=("walk",), reversed_share=0.1),
                         proxy_checkpoint, tmp_path / "back", library=MotionLibrary(tiny_lib.clips))
    assert back.library.names == [*tiny_lib.names, "standing", "walk@reversed"]
    assert (back.library.weights / back.library.weights.sum()).tolist()[2:] == pytest.approx([0.1, 0.1])
    assert take_base_name("walk@reversed") == "walk"
    # style variants of a category's clips take theirs, and count as takes of their clip
    styled = DAggerTrainer(tiny_config(standing_start_share=0.0, styled_category="all", styles_per_clip=2,
                                       styled_share=0.2),
                           proxy_checkpoint, tmp_path / "styled", library=MotionLibrary(tiny_lib.clips))
    assert styled.library.names == [*tiny_lib.names, "standing", "walk@style0", "walk@style1", "stand@style0",
                                    "stand@style1"]
    assert (styled.library.weights / styled.library.weights.sum()).tolist()[2:] == pytest.approx([0.1] + [0.05] * 4)
    assert take_base_name("walk@style1") == "walk"
    # with styled_placed_only a variant's episode never takes a mask that does not place the robot
    placed = DAggerTrainer(tiny_config(standing_start_share=0.0, styled_category="all", styles_per_clip=2,
                                       styled_share=0.2, styled_placed_only=True),
                           proxy_checkpoint, tmp_path / "placed", library=MotionLibrary(tiny_lib.clips))
    worlds = torch.arange(placed.env.num_envs)
    for trainer in (styled, placed):
        trainer.masks_curriculum.p = 0.0  # empty masks (but the named modes): most place nothing
        trainer.env.clip_ids[:] = trainer.library.clip_index("walk@style0")
        trainer._start_episodes(worlds)
    assert not styled.env.interface.places(styled.masks).all()  # without it, some do not
    assert placed.env.interface.places(placed.masks).all()
    # with style_leg_bend each variant also bends its knees by a draw from the range
    bent = styled_clips(tiny_config(styled_category="all", styles_per_clip=2, styled_share=0.2,
                                    style_leg_bend=(0.1, 0.1)), MotionLibrary(tiny_lib.clips))
    plain = styled_clips(tiny_config(styled_category="all", styles_per_clip=2, styled_share=0.2),
                         MotionLibrary(tiny_lib.clips))
    knee = JOINT_NAMES_29.index("left_knee_joint")
    assert [c.name for c in bent] == [c.name for c in plain]
    for b, p in zip(bent, plain, strict=True):
        np.testing.assert_allclose(b.joint_pos[:, knee] - p.joint_pos[:, knee], 0.1, atol=1e-6)
    # with styles_mirrored each variant's mirror comes too, a style of the same clip
    mirrored = styled_clips(tiny_config(styled_category="all", styles_per_clip=2, styled_share=0.2,
                                        styles_mirrored=True), MotionLibrary(tiny_lib.clips))
    assert [c.name for c in mirrored] == [c.name for c in plain] + [f"{c.name}__mirror" for c in plain]
    assert all(take_base_name(c.name) in ("walk", "stand") and STYLED_MARK in c.name for c in mirrored)
    np.testing.assert_allclose(mirrored[4].root_pos[:, 1], -plain[0].root_pos[:, 1], atol=1e-6)
    # named walks with shorter strides, each take also entered from standing, share theirs
    short = DAggerTrainer(tiny_config(standing_start_share=0.0, strided_clips=("walk",), stride_factors=(0.5,),
                                      strided_share=0.1),
                          proxy_checkpoint, tmp_path / "short", library=MotionLibrary(tiny_lib.clips))
    assert short.library.names == [*tiny_lib.names, "standing", "walk@s0.5", "walk@s0.5@from_standing"]
    assert (short.library.weights / short.library.weights.sum()).tolist()[2:] == pytest.approx([0.1, 0.05, 0.05])
    assert short.entries.tolist() == [False, False, False, False, True]
    slow = DAggerTrainer(tiny_config(standing_start_share=0.0, strided_clips=("walk",), stride_factors=(0.5,),
                                     slow_strided_clips=("walk",), slow_stride_factor=0.4, strided_share=0.1),
                         proxy_checkpoint, tmp_path / "slow", library=MotionLibrary(tiny_lib.clips))
    assert slow.library.names[-2:] == ["walk@s0.4", "walk@s0.4@from_standing"]
    # entries held longer stand, told to stand, until 0.5 s before their blend; then the walk's command
    held = DAggerTrainer(tiny_config(standing_start_category="all", standing_start_share=0.2, entry_holds_s=(0.5, 2.5)),
                         proxy_checkpoint, tmp_path / "held", library=MotionLibrary(tiny_lib.clips))
    assert "walk@h2.5@from_standing" in held.library.names and "walk@from_standing" in held.library.names
    late = held.library.clip_index("walk@h2.5@from_standing")
    usual = held.library.clip_index("walk@from_standing")
    table, first = held.command_table, lambda c: int(held.library.start[c])
    assert table[first(late): first(late) + 100].abs().max() < 1e-6  # 2 s told to stand
    torch.testing.assert_close(table[first(late) + 100], table[first(usual)])  # then what the usual one says at once
    assert take_base_name("walk@h2.5@from_standing") == "walk"
    # turns on the spot take theirs, and give command goals: their own yaw rate
    turning = DAggerTrainer(tiny_config(standing_start_share=0.0, turning_rates=(-0.5, 0.8), turning_share=0.1,
                                        turning_locomotion_prob=1.0),
                            proxy_checkpoint, tmp_path / "turning", library=MotionLibrary(tiny_lib.clips))
    assert turning.library.names[-2:] == ["turning_on_the_spot@-0.5", "turning_on_the_spot@+0.8"]
    # their episodes are told the command: the locomotion mode's mask, whatever the curriculum draws
    worlds, locomotion = torch.arange(turning.env.num_envs), torch.as_tensor(mode_mask("locomotion"))
    turning.env.clip_ids[:] = turning.library.num_clips - 1
    assert (turning._episode_masks(worlds) == locomotion).all()
    turning.env.clip_ids[:] = 0  # the split's clips: the curriculum's masks
    assert not (turning._episode_masks(worlds) == locomotion).all()
    assert (turning.library.weights / turning.library.weights.sum()).tolist()[-2:] == pytest.approx([0.05, 0.05])
    assert turning.steady_clips[-2:].all()
    start = int(turning.library.start[-1])
    late = turning.command_table[start + 200: start + 300]  # after the ramp: the rate itself, held
    torch.testing.assert_close(late[:, 2], torch.full((100,), 0.8), atol=1e-3, rtol=0)
    assert late[:, :2].abs().max() < 1e-6
    # reaches from standing take the VR mode's mask at reaching_vr_prob, and give no command goals
    reaching = DAggerTrainer(tiny_config(standing_start_share=0.0, reaching_clips=("forward_right", "side_both"),
                                         reaching_share=0.1, reaching_vr_prob=1.0),
                             proxy_checkpoint, tmp_path / "reaching", library=MotionLibrary(tiny_lib.clips))
    assert reaching.library.names[-2:] == ["reaching@forward_right", "reaching@side_both"]
    assert (reaching.library.weights / reaching.library.weights.sum()).tolist()[-2:] == pytest.approx([0.05, 0.05])
    assert not reaching.steady_clips[-2:].any()
    reaching.env.clip_ids[:] = reaching.library.num_clips - 1
    assert (reaching._episode_masks(worlds) == torch.as_tensor(mode_mask("vr"))).all()
    # a specialist keeps its one mask there (and on the turns and entries): the baselines' strategies as they are
    specialist = DAggerTrainer(tiny_config(standing_start_share=0.0, reaching_clips=("forward_right",),
                                           reaching_share=0.1, reaching_vr_prob=1.0,
                                           masks=MaskCurriculumConfig(strategy="fixed", mode="tracking")),
                               proxy_checkpoint, tmp_path / "specialist", library=MotionLibrary(tiny_lib.clips))
    specialist.env.clip_ids[:] = specialist.library.num_clips - 1
    assert (specialist._episode_masks(worlds) == torch.as_tensor(mode_mask("tracking"))).all()
    # named clips mirrored left-right take theirs, and count as their clip's takes for command goals
    mirrored = DAggerTrainer(tiny_config(standing_start_share=0.0, mirrored_clips=("walk",), mirrored_share=0.1),
                             proxy_checkpoint, tmp_path / "mirrored", library=MotionLibrary(tiny_lib.clips))
    assert mirrored.library.names == [*tiny_lib.names, "standing", "walk__mirror"]
    assert (mirrored.library.weights / mirrored.library.weights.sum()).tolist()[2:] == pytest.approx([0.1, 0.1])
    walk, mirror = mirrored.library.clips[0], mirrored.library.clips[-1]
    np.testing.assert_allclose(mirror.root_pos[:, 1], -walk.root_pos[:, 1], atol=1e-6)
    assert take_base_name("walk@x1.15__mirror") == take_base_name("walk__mirror") == "walk"
    for bad in ({"standing_share": 1.0}, {"standing_share": 0.6, "standing_start_share": 0.4},
                {"mirrored_clips": ("moonwalk",)}, {"mirrored_share": 0.5, "standing_share": 0.5},
                {"strided_clips": ("walk",), "slow_strided_clips": ("walk",), "slow_stride_factor": 0.0},
                {"turning_share": 0.9, "standing_share": 0.1}, {"turning_locomotion_prob": 1.5},
                {"standing_start_category": "dancing"}, {"retimed_clips": ("moonwalk",)},
                {"retimed_clips": ("walk",), "retime_factors": (1.1, 0.0)}, {"retimed_share": 0.9},
                {"strided_clips": ("walk",), "stride_factors": (1.5,)}, {"strided_clips": ("moonwalk",)},
                {"reaching_clips": ("wave_right",), "reaching_share": 0.1}, {"reaching_vr_prob": -0.1},
                {"reaching_share": 0.9, "standing_share": 0.1}):
        with pytest.raises(ValueError, match="standing|category|retime|stride|clip|turning|reaching"):
            DAggerTrainer(tiny_config(**bad), proxy_checkpoint, tmp_path / "bad", library=MotionLibrary(tiny_lib.clips))


def test_a_run_whose_mining_covered_the_standing_clip_resumes(tiny_lib, proxy_checkpoint, tmp_path):
    """Mining state stored with the standing clip among the mined ones: the split's clips keep their
    weights, the standing clip takes its fixed share."""
    from bfm.foundation.dagger import mined_clips_only

    trainer = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    trainer.mined.weights = torch.tensor([3.0, 0.5])
    state = trainer.miner.state_dict()
    old = {**state, "clip_names": [*state["clip_names"], "standing"],
           "weights": torch.tensor([3.0, 0.5, 0.1]), "consecutive_failures": torch.tensor([4, 0, 0])}
    kept = mined_clips_only(old, trainer.mined.names)
    assert kept["clip_names"] == tiny_lib.names and kept["weights"].tolist() == [3.0, 0.5]
    assert kept["consecutive_failures"].tolist() == [4, 0]
    assert mined_clips_only(state, trainer.mined.names) is state


def test_a_clip_entered_from_standing_holds_blends_and_plays_on():
    from bfm.motion.transitions import standing_start
    from bfm.robot import STAND_ROOT_HEIGHT

    walk = synthetic_clip("walk", seconds=4.0, speed=0.5, yaw_rate=0.0)
    entered = standing_start(walk, hold_s=0.5, blend_s=1.0, after_s=1.0)
    assert entered.name == "walk@from_standing" and entered.duration == pytest.approx(2.5)
    hold = 25
    np.testing.assert_allclose(entered.root_pos[:hold, 2], STAND_ROOT_HEIGHT)
    assert np.abs(entered.root_lin_vel[: hold - 1]).max() < 1e-6  # still while holding
    # the speed rises smoothly to the clip's, and the path then runs parallel to it
    speed = entered.root_lin_vel[:, 0]
    assert np.all(np.diff(speed[hold - 1 : hold + 50]) > -1e-6) and speed[-5] == pytest.approx(0.5, abs=1e-3)
    np.testing.assert_allclose(entered.joint_pos[-1], walk.joint_pos[entered.num_frames - 1 - hold], atol=1e-9)
    with pytest.raises(ValueError):
        standing_start(synthetic_clip("short", seconds=0.5), blend_s=1.0)


def test_placeless_masks_play_their_clip_from_the_robot(tiny_lib, proxy_checkpoint, tmp_path):
    """A velocity command says nothing of place: those worlds' clips follow the robot; tracking's do not."""
    def shifts(mode: str, place: bool) -> torch.Tensor:
        cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode=mode), standing_share=0.0)
        # a leash of zero: the clip on the robot at every step (the default leash lets a few steps' drift be)
        cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, place_reference=place,
                                                                  reference_leash=(0.0, 0.0)))
        trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / f"{mode}{place}",
                                library=MotionLibrary(tiny_lib.clips))
        trainer.collect()
        return trainer.env.ref_shift[:, :2].norm(dim=-1)

    assert shifts("locomotion", True).max() > 1e-4
    assert shifts("tracking", True).max() == 0.0
    assert shifts("locomotion", False).max() == 0.0


def test_rephasing_moves_the_clocks_of_worlds_whose_goal_shows_no_pose_only(tiny_lib, proxy_checkpoint, tmp_path):
    """The locomotion mode's and the empty mask's clips keep in step with the robot's stride; tracking's and
    the joints' play on their own clocks, which their goals show."""
    striding = MotionLibrary([synthetic_clip("walk", seconds=3.0, leg_swing=0.4)])

    def offsets(mode: str, rephase_s: float) -> torch.Tensor:
        cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode=mode), standing_share=0.0)
        cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, reference_rephase_s=rephase_s,
                                                                  reference_rephase_max_s=0.3))
        trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / f"{mode}{rephase_s}", library=striding)
        trainer.collect()
        return trainer.env.clock_offset.abs()

    moved = offsets("locomotion", 0.04)
    assert moved.max() > 0.0 and moved.max() <= 0.3 + 1e-6
    assert offsets("none", 0.04).max() > 0.0
    for mode in ("tracking", "joints_only"):
        assert offsets(mode, 0.04).max() == 0.0
    assert offsets("locomotion", 0.0).max() == 0.0
    with pytest.raises(ValueError, match="reference_rephase_s"):
        offsets("locomotion", -0.1)


def test_reference_kicks_move_only_the_clips_of_worlds_told_where_to_be(tiny_lib, proxy_checkpoint, tmp_path):
    def kicked(mode: str) -> DAggerTrainer:
        cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode=mode), standing_share=0.0)
        # a kick in every world at every step, and no placing of placeless clips to blur what moved them
        cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, place_reference=False,
                                                                  reference_kick_rate=1.0 / ENV.physics.control_dt,
                                                                  reference_kick_size=(0.12, 0.2)))
        trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / mode, library=MotionLibrary(tiny_lib.clips))
        trainer._kick_references()
        return trainer

    trainer = kicked("tracking")
    env = trainer.env
    moved = env.reference().root_pos[:, :2] - env.library.state(env.clip_ids, env.times).root_pos[:, :2]
    reach = moved.norm(dim=-1)
    assert (reach >= 0.04 - 1e-5).all() and (reach <= 0.12 + 1e-5).all()  # a third of the size to all of it
    assert (env.ref_yaw.abs() <= 0.2).all() and env.ref_yaw.abs().max() > 0.0
    assert float(reach.std()) > 0.0  # drawn, not one offset
    # the goal the student sees says so: the clip's root is that far from the robot's now
    goal = env.control_goal()[:, INTERFACE.segment("root.pos")][:, :2]
    assert (goal.norm(dim=-1) > 0.03).all()
    assert kicked("locomotion").env.ref_shift.abs().max() == 0.0  # a velocity command places nothing
    with pytest.raises(ValueError, match="reference_kick_rate"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(reference_kick_rate=-1.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_a_spread_out_kick_moves_its_clip_by_equal_parts_until_done(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode="tracking"), standing_share=0.0)
    dt = ENV.physics.control_dt
    cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, place_reference=False,
                                                              reference_kick_rate=1.0 / dt,
                                                              reference_kick_size=(0.12, 0.0),
                                                              reference_kick_duration_s=4 * dt))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / "drift", library=MotionLibrary(tiny_lib.clips))
    env = trainer.env
    trainer._kick_references()  # every world draws a kick and takes its first quarter
    first = env.ref_shift[:, :2].clone()
    planned = trainer._drift[:, :2] * 4
    torch.testing.assert_close(first, planned / 4)
    assert (planned.norm(dim=-1) >= 0.04 - 1e-5).all() and (planned.norm(dim=-1) <= 0.12 + 1e-5).all()
    trainer.config = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, reference_kick_rate=0.0))
    for _ in range(5):  # no new kicks: the three parts left, then nothing more
        trainer._kick_references()
    torch.testing.assert_close(env.ref_shift[:, :2], planned)
    assert (trainer._drift_steps == 0).all()
    # a kick under way stops when its world's episode starts again
    trainer.config = cfg
    trainer._kick_references()
    trainer._start_episodes(torch.tensor([0]))
    assert trainer._drift_steps[0] == 0 and (trainer._drift_steps[1:] == 3).all()
    with pytest.raises(ValueError, match="reference_kick_duration_s"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(reference_kick_duration_s=-1.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_command_switches_give_command_worlds_another_steady_clip_where_the_robot_is(tiny_lib, proxy_checkpoint,
                                                                                       tmp_path):
    cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode="locomotion"), command_goal_prob=1.0,
                      turning_rates=(0.5,), turning_share=0.3, standing_start_share=0.0)
    cfg = dataclasses.replace(cfg, command_switch_rate=1.0 / ENV.physics.control_dt)  # every command world, now
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    env = trainer.env
    trainer.command_worlds[:] = torch.arange(env.num_envs) % 2 == 0
    before = env.robot.root_pos.clone()
    env.clip_ids[:] = 0  # a clip with no steady command
    trainer._switch_commands()
    told = trainer.command_worlds
    assert (env.clip_ids[~told] == 0).all()  # the others keep their clip
    assert trainer.steady_clips[env.clip_ids[told]].all()
    # the new clip's root is on the robot's, and the robot did not move
    now = env.reference()
    torch.testing.assert_close(now.root_pos[told, :2], env.robot.root_pos[told, :2], atol=1e-4, rtol=0)
    torch.testing.assert_close(env.robot.root_pos, before)
    with pytest.raises(ValueError, match="clip_ids"):
        env.switch_clips(torch.arange(2), torch.tensor([0, 99]), torch.zeros(2))
    with pytest.raises(ValueError, match="command_switch_rate"):
        DAggerTrainer(dataclasses.replace(tiny_config(), command_switch_rate=-1.0), proxy_checkpoint,
                      tmp_path / "bad", library=tiny_lib)


def test_command_worlds_keep_their_clip_ahead_by_the_command(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode="locomotion"), standing_share=0.0)
    cfg = dataclasses.replace(cfg, command_goal_prob=1.0,
                              dagger=dataclasses.replace(cfg.dagger, reference_leash=(0.0, 0.0), reference_lead_s=0.3,
                                                         reference_lead_from="goal_velocity"))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    env = trainer.env
    trainer.command_worlds = torch.arange(env.num_envs) % 2 == 0  # half of them told a command, whatever the draw
    worlds = torch.nonzero(trainer.command_worlds).squeeze(-1)
    trainer._place_references()
    now = env.reference()
    robot_yaw = quat_to_rpy(env.robot.root_quat)[:, 2]
    offset = now.root_pos[:, :2] - env.robot.root_pos[:, :2]
    c, s = torch.cos(robot_yaw), torch.sin(robot_yaw)
    local = torch.stack((c * offset[:, 0] + s * offset[:, 1], -s * offset[:, 0] + c * offset[:, 1]), -1)
    command = trainer.commands(worlds)[:, :2]
    expected = 0.3 * command * (0.15 / (0.3 * command).norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
    torch.testing.assert_close(local[worlds], expected, atol=1e-4, rtol=0)  # bounded at 0.15 m
    assert local.norm(dim=-1).max() <= 0.15 + 1e-4
    others = torch.nonzero(~trainer.command_worlds).squeeze(-1)  # led by their clip's own velocity
    own = 0.3 * env.reference_velocity(others)[:, :2]
    own = own * (0.15 / own.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
    torch.testing.assert_close(local[others], own, atol=1e-4, rtol=0)
    with pytest.raises(ValueError, match="reference_lead_s"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(reference_lead_s=-1.0)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_the_lead_from_the_velocity_error_is_what_the_robot_lacks_of_the_command(tiny_lib, proxy_checkpoint,
                                                                                  tmp_path):
    cfg = tiny_config(masks=MaskCurriculumConfig(strategy="fixed", mode="locomotion"), standing_share=0.0)
    cfg = dataclasses.replace(cfg, command_goal_prob=1.0,
                              dagger=dataclasses.replace(cfg.dagger, reference_leash=(0.0, 0.0), reference_lead_s=0.3,
                                                         reference_lead_max=(1.0, 1.0)))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    env = trainer.env
    trainer.command_worlds[:] = True
    worlds = torch.arange(env.num_envs)
    robot = env.robot
    own = planar_velocity(robot.root_quat, robot.root_lin_vel)
    trainer._place_references()  # a new episode's average starts at the robot's own velocity
    torch.testing.assert_close(trainer.robot_velocity[:, :2], own)
    offset = env.reference().root_pos[:, :2] - robot.root_pos[:, :2]
    yaw = quat_to_rpy(robot.root_quat)[:, 2]
    c, s = torch.cos(yaw), torch.sin(yaw)
    local = torch.stack((c * offset[:, 0] + s * offset[:, 1], -s * offset[:, 0] + c * offset[:, 1]), -1)
    torch.testing.assert_close(local, 0.3 * (trainer.commands(worlds)[:, :2] - own), atol=1e-4, rtol=0)
    # the heading leads by its own time: reference_yaw_lead_s x (commanded yaw rate - the robot's)
    heading = wrap_angle(quat_to_rpy(env.reference().root_quat)[:, 2] - yaw)
    yaw_lead = cfg.dagger.reference_yaw_lead_s * (trainer.commands(worlds)[:, 2] - robot.root_ang_vel[:, 2])
    torch.testing.assert_close(heading, yaw_lead.clamp(-1.0, 1.0), atol=1e-4, rtol=0)
    # the average moves towards the robot's velocity by dt / smoothing_s a step
    assert own.norm(dim=-1).max() > 0.05  # the synthetic clips move, so the worlds start moving
    trainer.robot_velocity[:] = 0.0
    trainer._smooth_robot_velocity()
    rate = env.dt / cfg.dagger.reference_velocity_smoothing_s
    torch.testing.assert_close(trainer.robot_velocity[:, :2], rate * own, atol=1e-5, rtol=0)
    with pytest.raises(ValueError, match="reference_lead_from"):
        DAggerTrainer(dataclasses.replace(tiny_config(), dagger=DAggerConfig(reference_lead_from="ahead")),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_decoding_several_latents_at_once_gives_decode_s_actions_and_gradients():
    torch.manual_seed(3)
    model = BFMCVAE(P, S, 23, TINY_CVAE)
    proprio, z1, z2 = torch.randn(5, P), torch.randn(5, 8), torch.randn(5, 8)
    a1, a2 = model.decode_latents(proprio, (z1, z2))
    torch.testing.assert_close(a1, model.decode(proprio, z1))
    torch.testing.assert_close(a2, model.decode(proprio, z2))
    grads = []
    for together in (True, False):
        model.zero_grad()
        outs = model.decode_latents(proprio, (z1, z2)) if together else [model.decode(proprio, z) for z in (z1, z2)]
        sum(o.pow(2).sum() for o in outs).backward()
        grads.append([p.grad.clone() for p in model.decoder.parameters()])
    for together, apart in zip(*grads, strict=True):
        torch.testing.assert_close(together, apart)


def test_entries_from_standing_start_standing_and_walk_on_command(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config(standing_share=0.0, standing_start_share=0.9, standing_start_category="all",
                      standing_start_locomotion_prob=1.0, retimed_share=0.0, strided_share=0.0, command_hold_s=0.0)
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    entries = trainer.entries.nonzero().squeeze(-1)
    assert [trainer.library.names[i] for i in entries] == ["walk@from_standing", "stand@from_standing"]
    clips = entries.repeat(8)
    assert (trainer.library.sample_times(clips) == 0).all()  # their first frame: standing
    assert (trainer.library.sample_times(torch.zeros(64, dtype=torch.long)) > 0).any()  # the others anywhere
    on_entry = trainer.entries[trainer.env.clip_ids]
    locomotion = torch.as_tensor(mode_mask("locomotion"))
    assert on_entry.any() and (trainer.masks[on_entry] == locomotion).all()
    # an entry plays its clip to the end (entry_after_s 8 s > the 3 s walk), and its command is the walk's
    # from the first frame, where its track rises with the blend
    lib, walk = trainer.library, trainer.library.names.index("walk@from_standing")
    assert lib.clips[walk].duration == pytest.approx(0.5 + 3.0)
    start, step = int(lib.start[walk]), int(round(cfg.entry_command_step_s * float(lib.fps[walk])))
    commands = trainer.command_table[start:start + step + 1]
    assert (commands == commands[-1]).all() and commands[-1, 0] > 0.1
    raw = command_track(lib.clips[walk], cfg.command_window_s)
    assert raw[0, 0].abs() < 0.1 and torch.equal(trainer.command_table[start + step:start + len(raw)], raw[step:])


def test_mining_also_judges_a_masked_mode_by_falling(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = dataclasses.replace(tiny_config(), mining=MiningConfig(interval=1, max_eval_seconds=0.4),
                              mining_masked_modes=("vr", "locomotion"))
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=tiny_lib)
    trainer.train(2, progress=False)
    records = [json.loads(line) for line in (tmp_path / "mining.jsonl").read_text().splitlines()]
    assert sorted(r["masked_mode"] for r in records) == ["locomotion", "vr"]  # the modes in turn
    for r in records:
        masked = {c["clip"]: c["success"] for c in r["eval_masked"]["clips"]}
        tracked = {c["clip"]: c["success"] for c in r["eval"]["clips"]}
        assert set(masked) == set(tiny_lib.names)
        # a clip is a hard negative if either evaluation lost it
        assert set(r["failed"]) == {n for n in tiny_lib.names if min(masked[n], tracked[n]) < 0.5}


def test_mining_follows_the_velocity_commands_every_few_evaluations(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.velocity_eval import COMMANDS

    cfg = dataclasses.replace(tiny_config(), mining=MiningConfig(interval=1, max_eval_seconds=0.2),
                              mining_commands_every=2, mining_commands_s=0.4)
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=tiny_lib)
    trainer.train(3, progress=False)
    records = [json.loads(line) for line in (tmp_path / "mining.jsonl").read_text().splitlines()]
    assert [("commands" in r) for r in records] == [False, True, False]  # iterations 1, 2, 3: every second
    logged = records[1]["commands"]
    assert set(logged["commands"]) == set(COMMANDS)
    for rates in logged["commands"].values():
        assert rates["world_minutes"] == pytest.approx(0.4 / 60) and rates["falls"] >= 0
        assert np.isfinite(rates["speed_err"])
    assert np.isfinite(logged["all"]["falls_per_min"])
    # a specialist of another mode is not asked to walk on command
    fixed = dataclasses.replace(cfg, masks=dataclasses.replace(cfg.masks, strategy="fixed", mode="vr"))
    assert DAggerTrainer(fixed, proxy_checkpoint, tmp_path / "vr", library=tiny_lib)._follow_commands() is None


def test_worst_of_two_evaluations():
    from bfm.evaluation import ClipResult, EvalResult

    a = EvalResult([ClipResult("x", 1.0, 10, {"mpkpe": 1.0}, 1.0), ClipResult("y", 0.0, 3, {"mpkpe": 2.0}, 0.3)])
    b = EvalResult([ClipResult("y", 1.0, 10, {"mpkpe": 9.0}, 1.0), ClipResult("x", 0.0, 5, {"mpkpe": 9.0}, 0.5)])
    worst = a.worst_of(b)
    assert [(c.clip, c.success, c.tracked, c.metrics["mpkpe"]) for c in worst.clips] == [
        ("x", 0.0, 0.5, 1.0), ("y", 0.0, 0.3, 2.0)]
    with pytest.raises(ValueError, match="same clips"):
        a.worst_of(EvalResult(a.clips[:1]))


def test_the_distillation_gap_compares_the_students_actions_with_the_teachers_on_its_states(
        tiny_lib, proxy_checkpoint, tmp_path, capsys):
    from bfm.commands.eval_cmd import eval_gap
    from bfm.evaluation import make_eval_env
    from bfm.foundation.distillation_gap import distillation_gap

    clips = tmp_path / "clips"
    for clip in tiny_lib.clips:
        clip.save(clips / f"{clip.name}.npz")
    path = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib).policy().save(tmp_path / "b.pt")
    out = tmp_path / "gap.json"
    assert eval_gap(path, proxy=proxy_checkpoint, split="all", motion_dir=clips, output=out) == 0
    assert "gap: prior=" in capsys.readouterr().out
    rows = json.loads(out.read_text())["clips"]
    assert sorted(r["clip"] for r in rows) == sorted(tiny_lib.names)
    assert all(r["steps"] > 0 and r["prior"] > 0 and np.isfinite(r["posterior"]) for r in rows)
    # one step, by hand: the teacher's action around the standing pose against the deployed path's
    student, teacher = BFMPolicy.load(path).with_mode("tracking"), ProxyPolicy.load(proxy_checkpoint)
    library = MotionLibrary.from_files(sorted(clips.glob("*.npz")))
    first = distillation_gap(student, teacher, library, max_seconds=0.02)
    env = make_eval_env(library, teacher.config.env, randomize=False)
    env.reset_to(torch.arange(2), torch.arange(2), torch.zeros(2))
    with torch.no_grad():
        label = env.target_to_action(env.action_to_target(teacher.act(env.privileged_observation())))
        proprio = env.real_proprio()
        action = student.model.decode(proprio, student.rule.latent(student.model, proprio, env.control_goal()))
    expected = (action - label).pow(2).sum(-1)
    assert [r.steps for r in first] == [1, 1]
    assert [r.prior for r in first] == pytest.approx(expected.tolist(), rel=1e-4)


def test_history_dropout_cuts_histories_to_their_last_frames(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config()
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=tiny_lib)
    length, n = trainer.env.cfg.history_length, 64
    frames = torch.arange(length, dtype=torch.float32)[None, :, None].expand(n, length, 3)  # frame t holds t
    cut = trainer._cut_history(frames.reshape(n, -1), 0.5).reshape(n, length, 3)
    assert torch.equal(cut[:, -1], frames[:, -1])  # the newest frame always stays
    first = cut[:, 0, 0]  # the oldest frame kept, copied back to the start
    expected = torch.maximum(torch.arange(length)[None].float(), first[:, None])
    assert torch.equal(cut[..., 0], expected)
    changed = first > 0
    assert 10 < int(changed.sum()) < 54  # about half the rows
    assert torch.equal(cut[~changed], frames[~changed])
    # only the cuttable rows when told which
    cuttable = torch.arange(n) % 2 == 0
    cut = trainer._cut_history(frames.reshape(n, -1), 1.0, cuttable).reshape(n, length, 3)
    assert torch.equal(cut[~cuttable], frames[~cuttable]) and (cut[cuttable, 0, 0] > 0).all()
    # training runs with it, on every sample or on those whose mask places the robot
    for samples in ("all", "placed"):
        dagger = dataclasses.replace(cfg.dagger, history_dropout=0.5, history_dropout_samples=samples)
        trainer = DAggerTrainer(dataclasses.replace(cfg, dagger=dagger), proxy_checkpoint, tmp_path / samples,
                                library=tiny_lib)
        trainer.train(1, progress=False)


def test_action_noise_moves_the_executed_actions_and_keeps_the_labels(tiny_lib, proxy_checkpoint, tmp_path):
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, num_steps_per_env=1))
    plain = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / "plain", library=tiny_lib)
    noisy = DAggerTrainer(dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, action_noise=0.5)),
                          proxy_checkpoint, tmp_path / "noisy", library=tiny_lib)
    noisy.model.load_state_dict(plain.model.state_dict())
    first, second = plain.collect(), noisy.collect()
    for key in ("proprio", "privileged", "teacher"):  # the same start, so the same states and labels
        torch.testing.assert_close(first[key], second[key])
    moved = noisy.env.action - plain.env.action  # what each env executed
    assert 0.4 < float(moved.std()) < 0.6
    with pytest.raises(ValueError, match="action_noise"):
        DAggerTrainer(dataclasses.replace(cfg, dagger=dataclasses.replace(cfg.dagger, action_noise=-0.1)),
                      proxy_checkpoint, tmp_path / "bad", library=tiny_lib)


def test_linear_skips_start_at_zero_and_load_from_files_without_them(tmp_path):
    plain = BFMCVAE(P, S, 23, TINY_CVAE)
    skipped = BFMCVAE(P, S, 23, dataclasses.replace(TINY_CVAE, linear_skips=True))
    load_cvae_weights(skipped, plain.state_dict())  # a file from before the skips: they stay at zero
    proprio, goal = torch.randn(4, P), torch.randn(4, INTERFACE.goal_dim)
    mask = torch.ones(4, INTERFACE.num_elements, dtype=torch.bool)
    torch.testing.assert_close(skipped.act(proprio, goal, mask), plain.act(proprio, goal, mask))
    with torch.no_grad():
        skipped.prior_skip.weight.normal_(0.0, 0.05)
        skipped.decoder_skip.weight.normal_(0.0, 0.05)
    mu, _ = skipped.encode_prior(proprio, goal, mask)
    mu_plain, _ = plain.encode_prior(proprio, goal, mask)
    torch.testing.assert_close(mu - mu_plain, skipped.prior_skip(skipped.prior_input(proprio, goal, mask)))
    z = torch.randn(4, TINY_CVAE.latent_dim)
    torch.testing.assert_close(skipped.decode(proprio, z) - plain.decode(proprio, z), skipped.decoder_skip(z))
    both = skipped.decode_latents(proprio, (z, mu))
    torch.testing.assert_close(both[1], skipped.decode(proprio, mu))


def test_the_goal_rate_is_how_fast_the_goal_moves_with_its_reference(tiny_lib):
    ids = torch.tensor([0, 0, 1])
    times = torch.tensor([0.7, 1.9, 0.5])
    robot_pos = torch.tensor([[0.1, -0.2, 0.75], [0.4, 0.3, 0.7], [0.0, 0.0, 0.78]])
    robot_quat = torch.tensor([[0.9659, 0.0, 0.0, 0.2588], [1.0, 0.0, 0.0, 0.0], [0.7071, 0.0, 0.0, -0.7071]])
    dt = 1e-3
    before = INTERFACE.goal_from_reference(tiny_lib.state(ids, times - dt), robot_pos, robot_quat)
    after = INTERFACE.goal_from_reference(tiny_lib.state(ids, times + dt), robot_pos, robot_quat)
    rate = INTERFACE.goal_rate_from_reference(tiny_lib.state(ids, times), robot_quat)
    assert rate.shape == (3, INTERFACE.goal_dim)
    velocities = torch.cat([torch.arange(e.start, e.start + e.width) for e in INTERFACE.elements
                            if e.name.startswith(("root.lin_vel", "root.ang_vel"))])
    assert torch.all(rate[:, velocities] == 0)  # velocity targets have no rate of their own
    moves = torch.ones(INTERFACE.goal_dim, dtype=torch.bool)
    moves[velocities] = False
    # the keypoints', the root's and the joints' rates are the finite differences of the goal (the clips move
    # at 0.3 m/s, turn at 0.2 rad/s and swing an arm: the tolerance is a tenth of that)
    torch.testing.assert_close(rate[:, moves], ((after - before) / (2 * dt))[:, moves], atol=0.03, rtol=0.05)
    assert rate[:2, moves].abs().max() > 0.2
    # as the robot sees it while it moves too (walking at v, turning at w): the goal's finite difference with
    # both moving
    v = torch.tensor([[0.5, -0.2, 0.05], [0.0, 0.3, 0.0], [-0.4, 0.0, 0.0]])
    w = torch.tensor([[0.0, 0.0, 0.6], [0.0, 0.0, -0.3], [0.0, 0.0, 0.0]])
    robot = types.SimpleNamespace(root_pos=robot_pos, root_quat=robot_quat, root_lin_vel=v, root_ang_vel=w)

    def moved(sign: float):
        turn = quat_from_yaw(sign * dt * w[:, 2])
        return INTERFACE.goal_from_reference(tiny_lib.state(ids, times + sign * dt), robot_pos + sign * dt * v,
                                             quat_mul(turn, robot_quat))

    seen = INTERFACE.goal_rate_from_reference(tiny_lib.state(ids, times), robot_quat, robot)
    torch.testing.assert_close(seen[:, moves], ((moved(1.0) - moved(-1.0)) / (2 * dt))[:, moves], atol=0.03, rtol=0.05)
    assert torch.all(seen[:, velocities] == 0) and (seen - rate)[:, moves].abs().max() > 0.3


def test_a_run_with_the_goal_rate_trains_its_branch_and_a_run_without_continues_with_one(
        tiny_lib, proxy_checkpoint, tmp_path):
    plain = DAggerTrainer(tiny_config(), proxy_checkpoint, tmp_path, library=tiny_lib)
    plain.train(2, progress=False)
    rated_config = dataclasses.replace(tiny_config(), cvae=dataclasses.replace(TINY_CVAE, goal_rate=True))
    rated = DAggerTrainer(rated_config, proxy_checkpoint, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert rated.resume_latest() and rated.iteration == 2  # the same weights, a branch at zero beside them
    assert rated.optimizer.param_groups[2]["lr"] == rated_config.dagger.goal_rate_learning_rate
    env = plain.env
    goal = env.control_goal(rate="reference")
    assert goal.shape[1] == 2 * INTERFACE.goal_dim
    mask = torch.ones(env.num_envs, INTERFACE.num_elements, dtype=torch.bool)
    torch.testing.assert_close(rated.model.act(env.real_proprio(), goal, mask),
                               plain.model.act(env.real_proprio(), goal, mask))
    # its goals carry the reference's rate; a command world's is zero (a steady command)
    rated.command_worlds[:] = False
    rated.command_worlds[0] = True
    goals = rated._goals()
    assert torch.all(goals[0, INTERFACE.goal_dim:] == 0) and goals[1:, INTERFACE.goal_dim:].abs().sum() > 0
    rated.train(2, progress=False)
    assert rated.model.goal_rate_in.weight.abs().sum() > 0
    assert rated.model.goal_rate_norm.count > 0
    # its policy file keeps the branch and reads the env's goal with its rate
    path = rated.policy().save(tmp_path / "rated.pt")
    loaded = BFMPolicy.load(path)
    assert loaded.model.config.goal_rate
    torch.testing.assert_close(loaded(env), rated.policy()(env))
    observed = dataclasses.replace(rated_config, cvae=dataclasses.replace(rated_config.cvae, goal_rate_observed=True))
    assert observed.cvae.goal_rate_kind == "observed" and rated_config.cvae.goal_rate_kind == "reference"
    seen = DAggerTrainer(observed, proxy_checkpoint, tmp_path / "seen", library=MotionLibrary(tiny_lib.clips))
    torch.testing.assert_close(seen._goals(), seen.env.control_goal(rate="observed"))
    with pytest.raises(ValueError, match="rate must be"):
        env.control_goal(rate="sideways")
    onnx_path = export_onnx(loaded.model, tmp_path / "rated.onnx")
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    proprio, goal = env.real_proprio(), env.control_goal(rate="reference")
    got = session.run(None, {"proprio": proprio.numpy(), "goal": goal.numpy(), "mask": mask.float().numpy()})[0]
    np.testing.assert_allclose(got, loaded.model.act(proprio, goal, mask).numpy(), atol=1e-5, rtol=0)


def test_running_norm_keeps_the_moments_of_everything_it_saw():
    # batches of uneven sizes, one larger than a variance block, with a large mean and a small spread
    generator = torch.Generator().manual_seed(3)
    batches = [0.75 + 0.01 * torch.randn(rows, 7, generator=generator) for rows in (600, 37, 1)]
    norm = RunningNorm(7)
    for batch in batches:
        norm.update(batch)
    everything = torch.cat(batches).double()
    assert norm.count.item() == 638
    torch.testing.assert_close(norm.mean.double(), everything.mean(0), rtol=0, atol=1e-6)
    torch.testing.assert_close(norm.var.double(), everything.var(0, unbiased=False), rtol=1e-3, atol=1e-9)


def test_rollout_network_passes_run_on_the_inference_threads(tiny_lib, proxy_checkpoint, tmp_path):
    # the physics' threads wait during the passes, so they take inference_threads; the env's work keeps torch_threads
    config = tiny_config(run=RunConfig(update_threads=1, torch_threads=1, inference_threads=2))
    trainer = DAggerTrainer(config, proxy_checkpoint, tmp_path, library=tiny_lib)
    seen = {"teacher": [], "env": []}
    act, step = trainer.proxy.act, trainer.env.step_targets

    def counting_act(*args, **kwargs):
        seen["teacher"].append(torch.get_num_threads())
        return act(*args, **kwargs)

    def counting_step(*args, **kwargs):
        seen["env"].append(torch.get_num_threads())
        return step(*args, **kwargs)

    trainer.proxy.act, trainer.env.step_targets = counting_act, counting_step
    torch.set_num_threads(1)
    trainer.collect()
    assert seen["teacher"] == [2] * 4 and seen["env"] == [1] * 4
    assert torch.get_num_threads() == 1


def test_command_mining_moves_the_strided_takes_shares_by_their_falls(tiny_lib, proxy_checkpoint, tmp_path):
    from bfm.commands.train_cmd import export_bfm

    cfg = dataclasses.replace(tiny_config(), mining=MiningConfig(interval=1, max_eval_seconds=0.2),
                              mining_commands_every=1, mining_commands_s=0.6, command_mining=True,
                              strided_clips=("walk",), stride_factors=(0.5, 0.75), slow_strided_clips=(),
                              strided_share=0.2)
    trainer = DAggerTrainer(cfg, proxy_checkpoint, tmp_path, library=tiny_lib)
    names = trainer._command_weights_state()["clip_names"]
    assert len(names) == 4 and all(n.startswith("walk@s") for n in names)  # two takes, each with its entry
    rows = trainer.command_mined  # the strided takes' rows of the library
    trainer.train(1, progress=False)
    record = json.loads((tmp_path / "mining.jsonl").read_text().splitlines()[-1])
    falls = record["command_mining"]["falls"]
    assert list(falls) == names
    mining = cfg.mining
    expected = torch.tensor([mining.up if falls[n] > 0 else mining.down for n in names])
    torch.testing.assert_close(trainer.command_weights, expected)
    # the shares follow the weights and the strided takes' share of episode starts stays as configured
    shares = trainer.library.weights[rows]
    torch.testing.assert_close(shares / shares.sum(), expected / expected.sum())
    assert float(shares.sum() / trainer.library.weights.sum()) == pytest.approx(cfg.strided_share, rel=1e-5)
    # a resumed run and a run continued from the exported file go on with the same weights
    trainer.command_weights = torch.tensor([3.0, 0.5, 1.0, 2.0])
    trainer._sync_weights()
    shares = trainer.library.weights[rows]
    torch.testing.assert_close(shares / shares.sum(), trainer.command_weights / 6.5)  # equal configured shares
    saved = trainer.save()
    resumed = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / "resumed", library=tiny_lib)
    resumed.load(saved)
    torch.testing.assert_close(resumed.command_weights, trainer.command_weights)
    torch.testing.assert_close(resumed.library.weights, trainer.library.weights)
    assert export_bfm(saved, tmp_path / "b.pt") == 0
    continued = DAggerTrainer(cfg, proxy_checkpoint, tmp_path / "continued", library=tiny_lib)
    assert "command-mining weights" in continued.init_from_policy(tmp_path / "b.pt")
    torch.testing.assert_close(continued.command_weights, trainer.command_weights)
