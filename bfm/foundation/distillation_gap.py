"""The distillation gap on the teacher's own states: the teacher tracks each clip, and at every state it visits the
student's action is compared with the teacher's, on both of the student's paths.

Rollout metrics mix two things: how far the student's actions are from the teacher's, and how its own errors
compound into states the teacher never reaches. This separates the first. On clips the student was distilled on
the error is the DAgger loss; on unseen takes of the same motions it says whether the student learned the motion
or the take, and it moves with a few steps of training where a rollout's success moves by whole clips.

The error is the DAgger loss's: the squared difference of the two actions summed over the joints, the teacher's
expressed around the standing pose as the student's are (``DAggerTrainer`` labels the same way).
"""

from __future__ import annotations

import dataclasses

import torch

from bfm.evaluation import make_eval_env
from bfm.motion.library import MotionLibrary


@dataclasses.dataclass(frozen=True)
class ClipGap:
    clip: str
    steps: int  # steps the teacher tracked before its end or the 0.5 m failure
    teacher_mpkpe_mm: float  # the teacher's mean link distance over those steps
    prior: float  # mean squared action error of the deployed path (prior mean, then decoder)
    posterior: float  # the same on the encoder's mean (privileged state)


@torch.no_grad()
def distillation_gap(student, teacher, library: MotionLibrary, max_seconds: float | None = None) -> list[ClipGap]:
    """One world per clip, from t = 0, randomisation off, driven by ``teacher`` (a ``ProxyPolicy``) until the
    clip's end or the teacher's failure; ``student`` a ``BFMPolicy`` in the mode to measure."""
    env = make_eval_env(library, dataclasses.replace(teacher.config.env, nthread=1), randomize=False)
    limit = int(max(c.duration for c in library.clips) / env.dt) + 1
    if max_seconds is not None:
        limit = min(limit, int(max_seconds / env.dt))
    try:
        return _drive(env, student, teacher, library, limit)
    finally:
        env.close()


def _drive(env, student, teacher, library: MotionLibrary, limit: int) -> list[ClipGap]:
    n = library.num_clips
    env.reset_to(torch.arange(n), torch.arange(n), torch.zeros(n))
    model, rule = student.model, student.rule
    mask = rule.mask.expand(n, -1)
    alive = torch.ones(n, dtype=torch.bool)
    steps, distance, prior, posterior = (torch.zeros(n) for _ in range(4))
    for _ in range(limit):
        privileged = env.privileged_observation()
        raw = teacher.act(privileged)
        label = env.target_to_action(env.action_to_target(raw))
        proprio, goal = env.real_proprio(), env.control_goal(rate=model.config.goal_rate_kind)
        z_prior = rule.latent(model, proprio, goal)
        mu_p, _ = model.encode_prior(proprio, goal, mask)
        z_post, _ = model.encode_posterior(privileged, mask, mu_p)
        live = alive.float()
        prior += (model.decode(proprio, z_prior) - label).pow(2).sum(-1) * live
        posterior += (model.decode(proprio, z_post) - label).pow(2).sum(-1) * live
        result = env.step_targets(env.action_to_target(raw), auto_reset=False, with_reward=False)
        distance += (result.robot.body_pos - env.reference().body_pos).norm(dim=-1).mean(-1) * live
        steps += live
        alive &= ~(result.terminated | result.truncated)
        if not alive.any():
            break
    count = steps.clamp_min(1)
    return [ClipGap(name, int(steps[i]), float(distance[i] / count[i] * 1000), float(prior[i] / count[i]),
                    float(posterior[i] / count[i])) for i, name in enumerate(library.names)]
