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
    alpha_t = torch.as_tensor(alpha, dtype=proprio.dtype)
    if not bool(((alpha_t >= 0.0) & (alpha_t <= 1.0)).all()):
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if alpha_t.ndim == 1:
        alpha_t = alpha_t.unsqueeze(-1)
    mu_a, _ = model.encode_prior(proprio, goal, mask_a)
    mu_b, _ = model.encode_prior(proprio, goal, mask_b)
    return (1.0 - alpha_t) * mu_a + alpha_t * mu_b


def modulate(model: BFMCVAE, proprio, goal, mask, lam: float, z: torch.Tensor | None = None) -> torch.Tensor:
    """z = (1 + lam) z_0 - lam mu(s, empty), where z_0 is ``z`` (e.g. a composition) or mu(s, g masked)."""
    if lam < 0:
        raise ValueError(f"lambda must be >= 0, got {lam}")
    if z is None:
        z, _ = model.encode_prior(proprio, goal, mask)
    if lam == 0.0:
        return z
    mu_empty, _ = model.encode_prior(proprio, goal, torch.zeros_like(mask))
    return (1.0 + lam) * z - lam * mu_empty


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
        # Modulation of a blend extrapolates the blended latent away from the unconditional one.
        z = None if self.mask_b is None else compose(model, proprio, goal, mask, self.mask_b.expand(n, -1), self.alpha)
        return modulate(model, proprio, goal, mask, self.lam, z)


@torch.no_grad()
def latent_action(model: BFMCVAE, rule: LatentRule, proprio: torch.Tensor, goal: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    z = rule.latent(model, proprio, goal)
    return model.decode(proprio, z), z
