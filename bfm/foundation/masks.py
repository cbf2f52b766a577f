"""The mask curriculum (paper IV.E): every element of a world's mask drawn from Bernoulli(p) when its
episode starts, p moving from 1.0 towards 0.5 once the mean episode length passes a threshold; a small
share of empty masks trains the unconditional prior that modulation extrapolates from. Also the baselines'
strategies: one fixed mode (a specialist), and HOVER's mode-then-elements draw."""

from __future__ import annotations

import torch

from bfm.foundation.config import MaskCurriculumConfig
from bfm.foundation.modes import mode_mask


class MaskCurriculum:
    def __init__(self, config: MaskCurriculumConfig):
        self.config = config
        self.p = config.initial_p

    def update(self, mean_episode_steps: float) -> float:
        c = self.config
        if mean_episode_steps > c.episode_length_threshold:
            self.p = c.final_p + (self.p - c.final_p) * c.decay
        return self.p

    def sample(self, n: int, interface, generator: torch.Generator) -> torch.Tensor:
        c = self.config
        if c.strategy == "fixed":
            return torch.as_tensor(mode_mask(c.mode, interface)).expand(n, -1).clone()
        masks = interface.sample_masks(n, self.p, generator)
        if c.strategy == "hover":
            modes = torch.stack([torch.as_tensor(mode_mask(m, interface)) for m in c.hover_modes])
            chosen = torch.randint(len(c.hover_modes), (n,), generator=generator)
            masks &= modes[chosen]
            # never leave a world with nothing to follow: keep at least the mode's first element
            first = modes[chosen].float().argmax(-1)
            masks[torch.arange(n), first] |= ~masks.any(-1)
            return masks
        empty = torch.rand(n, generator=generator) < c.empty_mask_prob
        masks[empty] = False
        if c.named_mode_prob > 0:
            if len(c.named_modes) != len(c.named_mode_weights):
                raise ValueError("named_modes and named_mode_weights must have the same length")
            named = torch.rand(n, generator=generator) < c.named_mode_prob
            modes = torch.stack([torch.as_tensor(mode_mask(m, interface)) for m in c.named_modes])
            chosen = torch.multinomial(torch.as_tensor(c.named_mode_weights, dtype=torch.float), n, replacement=True,
                                       generator=generator)
            masks = torch.where(named[:, None], modes[chosen], masks)
        return masks
