"""The RL-from-scratch BFM baseline: the CVAE trained by PPO with the KL term, saved as a BFM policy."""

import torch
from conftest import synthetic_clip

from bfm.configs import RunConfig
from bfm.evaluation import evaluate, make_eval_env
from bfm.foundation.config import MaskCurriculumConfig
from bfm.foundation.cvae import CVAEConfig
from bfm.foundation.policy import BFMPolicy
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig, PPOConfig
from bfm.scratch import ScratchTrainConfig, ScratchTrainer
from bfm.sim.env import EnvConfig
from bfm.sim.randomization import RandomizationConfig

TINY = CVAEConfig(latent_dim=8, prior_hidden=(32,), encoder_hidden=(32,), decoder_hidden=(32,))


def tiny_config(**kw) -> ScratchTrainConfig:
    return ScratchTrainConfig(
        env=EnvConfig(num_envs=6, randomization=RandomizationConfig.off(), nthread=2, action_anchor="default",
                      max_episode_s=0.06),  # episodes of 3 steps, so the mask curriculum sees some end
        cvae=TINY, ppo=PPOConfig(num_steps_per_env=4, num_mini_batches=2, critic_hidden_dims=(16,)),
        masks=MaskCurriculumConfig(episode_length_threshold=1.0), mining=MiningConfig(enabled=False),
        normalizer_warmup_steps=2, run=RunConfig(update_threads=1), **kw)


def test_scratch_trains_with_the_kl_term_and_saves_a_bfm(assets, tmp_path):
    lib = MotionLibrary([synthetic_clip("walk", seconds=2.0)])
    trainer = ScratchTrainer(tiny_config(), tmp_path / "run", library=lib)
    actor = trainer.alg.get_policy()
    # the entropy PPO sees carries -lambda_KL / c_ent * KL(q || rho)
    obs = trainer.vec.get_observations()
    for p in actor.mlp.model.encoder.parameters():
        torch.nn.init.normal_(p, std=0.1)  # a non-zero residual, so KL > 0
    actor(obs, stochastic_output=True)
    kl = actor.mlp.last_kl
    assert (kl > 0).all()
    torch.testing.assert_close(actor.output_entropy, actor.distribution.entropy - actor.kl_factor * kl)
    before = {k: v.clone() for k, v in actor.state_dict().items()}
    trainer.train(2, progress=False)
    assert any(not torch.equal(before[k], v) for k, v in actor.state_dict().items())
    assert trainer.masks_curriculum.p < 1.0  # episodes passed the (tiny) threshold: masks curriculum moved
    path = trainer.policy().save(tmp_path / "scratch.pt")
    policy = BFMPolicy.load(path).with_mode("vr")
    env = make_eval_env(lib, policy.config.env, randomize=False)
    result = evaluate(policy, env, max_seconds=0.3)
    assert torch.isfinite(torch.tensor(result.mean("mpkpe")))
    # resume restores the mask curriculum
    trainer.save()
    other = ScratchTrainer(tiny_config(), tmp_path / "run", library=MotionLibrary(lib.clips))
    assert other.resume_latest()
    assert other.masks_curriculum.p == trainer.masks_curriculum.p
    assert torch.equal(other.vec.masks, trainer.vec.masks)
