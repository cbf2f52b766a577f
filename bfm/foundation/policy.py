"""The deployable BFM: a trained CVAE, the config that made it, and the latent rule it acts by.

Acting is the paper's deployed path: z from the prior on real proprioception and the masked goal (a mode's
mask, optionally composed with a second one and modulated by lambda: ``bfm.foundation.latent``), then the
decoder; its action is a joint target around the standing pose. The encoder's path (``latent="posterior"``,
privileged state) is there to measure the distillation gap, not to deploy.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Literal

import numpy as np
import torch

from bfm.checkpoints import load_checkpoint, save_policy_file
from bfm.configs import from_dict
from bfm.foundation.config import BFMTrainConfig
from bfm.foundation.cvae import BFMCVAE, load_cvae_weights
from bfm.foundation.latent import LatentRule
from bfm.foundation.modes import mode_mask
from bfm.sim.env import TrackingEnv

CHECKPOINT_KIND = "bfm.cvae"
# A run's latest iteration kept to continue from (``bfm train bfm --init-from``): a policy file under its own
# kind, so that the studio does not list it beside the shipped model.
LEARNER_KIND = CHECKPOINT_KIND + ".learner"
# The BFM has no reference to anchor on when deployed: its actions are targets around the standing pose.
ACTION_ANCHOR = "default"


def half_precision(model: torch.nn.Module) -> dict:
    """The network weights as fp16 for the deployable file (7.9 -> 4 MB; the prior's input is 2045 wide);
    they load back as fp32. Normaliser statistics (counts reach millions) and training checkpoints stay fp32."""
    weights = {name for name, _ in model.named_parameters()}
    return {k: v.half() if k in weights else v for k, v in model.state_dict().items()}


class BFMPolicy:
    """A trained BFM driving an env in a control mode (the evaluation runner's policy signature)."""

    def __init__(self, model: BFMCVAE, config: BFMTrainConfig, mask: np.ndarray | None = None, lam: float = 0.0,
                 latent: Literal["prior", "posterior"] = "prior", rule: LatentRule | None = None):
        if latent not in ("prior", "posterior"):
            raise ValueError(f"latent must be 'prior' or 'posterior', got {latent!r}")
        if lam < 0:
            raise ValueError(f"lambda must be >= 0, got {lam}")
        self.model = model.eval()
        self.config = config
        if rule is None:
            rule = LatentRule(torch.as_tensor(mode_mask("tracking") if mask is None else mask), lam=float(lam))
        self.rule = rule
        self.latent = latent

    @property
    def mask(self) -> torch.Tensor:
        return self.rule.mask

    @property
    def lam(self) -> float:
        return self.rule.lam

    def _with(self, latent: str | None = None, **rule) -> BFMPolicy:
        return BFMPolicy(self.model, self.config, latent=latent or self.latent,
                         rule=dataclasses.replace(self.rule, **rule))

    def with_mode(self, mode) -> BFMPolicy:
        """The policy in a named control mode (or a list of element names), no composition."""
        return self._with(mask=torch.as_tensor(mode_mask(mode)), mask_b=None, alpha=0.0)

    def with_blend(self, mode_a, mode_b, alpha: float | torch.Tensor) -> BFMPolicy:
        """Composition: z = (1 - alpha) mu(s, g masked by A) + alpha mu(s, g masked by B)."""
        return self._with(mask=torch.as_tensor(mode_mask(mode_a)), mask_b=torch.as_tensor(mode_mask(mode_b)),
                          alpha=alpha)

    def with_modulation(self, lam: float) -> BFMPolicy:
        """Behaviour modulation: z = (1 + lam) z_0 - lam mu(s, empty), z_0 this policy's latent."""
        if lam < 0:
            raise ValueError(f"lambda must be >= 0, got {lam}")
        return self._with(lam=float(lam))

    def with_latent(self, latent: Literal["prior", "posterior"]) -> BFMPolicy:
        """"posterior": act on the encoder's mean (privileged state), a diagnostic of the distillation gap;
        the deployed BFM is "prior"."""
        if latent not in ("prior", "posterior"):
            raise ValueError(f"latent must be 'prior' or 'posterior', got {latent!r}")
        return self._with(latent=latent)

    @torch.no_grad()
    def act(self, env: TrackingEnv, goal: torch.Tensor) -> torch.Tensor:
        """Joint targets (N, 23) for ``goal`` (N, goal_dim, or with its rate N, 2 * goal_dim): the rule's mask
        picks what the prior sees."""
        proprio = env.real_proprio()
        if self.latent == "posterior":
            mask = self.rule.mask.expand(env.num_envs, -1)
            mu_p, _ = self.model.encode_prior(proprio, goal, mask)
            z, _ = self.model.encode_posterior(env.privileged_observation(), mask, mu_p)
        else:
            z = self.rule.latent(self.model, proprio, goal)
        return env.action_to_target(self.model.decode(proprio, z), ACTION_ANCHOR)

    def __call__(self, env: TrackingEnv) -> torch.Tensor:
        """Joint targets for the env's clip reference as the goal."""
        return self.act(env, env.control_goal(rate=self.model.config.goal_rate_kind))

    def save(self, path: str | Path, card: dict | None = None, half: bool = False,
             kind: str = CHECKPOINT_KIND) -> Path:
        """The deployable file: the whole CVAE's weights (small) and the config that made it (``kind``
        LEARNER_KIND: the same, as a run's state to continue from)."""
        return save_policy_file(path, kind, self.config, card, dims=model_dims(self.model),
                                model=half_precision(self.model) if half else self.model.state_dict())

    @classmethod
    def load(cls, path: str | Path) -> BFMPolicy:
        return cls.from_data(load_checkpoint(path, (CHECKPOINT_KIND, CHECKPOINT_KIND + ".train", LEARNER_KIND), "BFM"))

    @classmethod
    def from_data(cls, data: dict) -> BFMPolicy:
        """From a loaded policy file or training checkpoint (see ``load``)."""
        config = from_dict(BFMTrainConfig, data["config"])
        dims = data["dims"]
        model = BFMCVAE(dims["proprio"], dims["privileged"], dims["action"], config.cvae)
        # A training checkpoint's averaged weights are the deployed ones (DAggerConfig.ema_decay).
        weights = data["ema"] if "ema" in data else data["model"]
        load_cvae_weights(model, {k: v.float() if v.is_floating_point() else v for k, v in weights.items()})
        return cls(model, config)


def model_dims(model: BFMCVAE) -> dict[str, int]:
    """The input and output sizes a saved CVAE is rebuilt with."""
    return {"proprio": model.proprio_dim, "privileged": model.privileged_dim, "action": model.action_dim}
