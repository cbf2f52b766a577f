"""Operations in the BFM's latent space (paper V.C).

- Composition: z = (1 - alpha) mu(s, g (.) m_A) + alpha mu(s, g (.) m_B), alpha in [0, 1].
- Modulation: z = (1 + lambda) mu(s, g) - lambda mu(s, 0), lambda >= 0 (classifier-free-guidance style).
``LatentRule`` bundles a mode mask, an optional second mask and alpha, and lambda, and gives the latent
for a batch; ``latent_action`` decodes it.
"""

from __future__ import annotations

import dataclasses

import torch

from bfm.foundation.cvae import BFMCVAE


def compose(model: BFMCVAE, proprio, goal, mask_a, mask_b, alpha: float | torch.Tensor) -> torch.Tensor:
    """``alpha`` is one number or one per world (N,), so a sweep over alpha runs as one batch."""
    return LatentRule(mask_a, mask_b, alpha).latent(model, proprio, goal)


def modulate(model: BFMCVAE, proprio, goal, mask, lam: float, z: torch.Tensor | None = None) -> torch.Tensor:
    """z = (1 + lam) z_0 - lam mu(s, empty), where z_0 is ``z`` (e.g. a composition) or mu(s, g masked)."""
    if z is None:
        return LatentRule(mask, lam=lam).latent(model, proprio, goal)
    if lam < 0:
        raise ValueError(f"lambda must be >= 0, got {lam}")
    if lam == 0.0:
        return z
    mu_empty, _ = model.encode_prior(proprio, goal, torch.zeros_like(mask))
    return (1.0 + lam) * z - lam * mu_empty


def prior_means(model: BFMCVAE, proprio, goal, masks: list[torch.Tensor]) -> list[torch.Tensor]:
    """mu(s, g masked) for each of ``masks`` ((N, E) each) in one prior pass over the stacked batch: the
    studio's tick needs up to three (two blended modes and the empty mask) for one world, where each pass
    costs the same whatever its batch."""
    k = len(masks)
    mu, _ = model.encode_prior(proprio.repeat(k, 1), goal.repeat(k, 1), torch.cat(masks))
    return list(mu.chunk(k))


@dataclasses.dataclass
class LatentRule:
    """How the studio or a rollout turns (proprio, goal) into z: a mode mask, optionally blended with a
    second mask by alpha, then modulated by lambda."""

    mask: torch.Tensor  # (E,) or (N, E) bool
    mask_b: torch.Tensor | None = None
    alpha: float | torch.Tensor = 0.0  # one value or one per world
    lam: float = 0.0

    @torch.no_grad()
    def latent(self, model: BFMCVAE, proprio: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        n = proprio.shape[0]
        mask = self.mask.expand(n, -1)
        if self.lam < 0:
            raise ValueError(f"lambda must be >= 0, got {self.lam}")
        masks = [mask] if self.mask_b is None else [mask, self.mask_b.expand(n, -1)]
        if self.lam > 0:
            masks.append(torch.zeros_like(mask))
        if len(masks) == 1:
            return model.encode_prior(proprio, goal, mask)[0]
        # compose and modulate, from the prior means of one pass. Modulation of a blend extrapolates the
        # blended latent away from the unconditional one.
        means = prior_means(model, proprio, goal, masks)
        if self.mask_b is None:
            z = means[0]
        else:
            alpha = torch.as_tensor(self.alpha, dtype=proprio.dtype)
            if not bool(((alpha >= 0.0) & (alpha <= 1.0)).all()):
                raise ValueError(f"alpha must be in [0, 1], got {self.alpha}")
            alpha = alpha.unsqueeze(-1) if alpha.ndim == 1 else alpha
            z = (1.0 - alpha) * means[0] + alpha * means[1]
        return z if self.lam == 0 else (1.0 + self.lam) * z - self.lam * means[-1]


@torch.no_grad()
def latent_action(model: BFMCVAE, rule: LatentRule, proprio: torch.Tensor, goal: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    z = rule.latent(model, proprio, goal)
    return model.decode(proprio, z), z
