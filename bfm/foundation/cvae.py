"""The BFM as a conditional VAE (paper section IV.D).

- Prior rho(z | s^{p,real}, s^{g,real}): real proprioception (25-step history) and the masked
  control-interface goal. The prior also sees the per-dimension mask beside the masked goal, so a masked
  element and a target that happens to be zero are different inputs (the paper leaves this open).
- Encoder eps(z | s^{p,sim}, s^{g,sim}, m): privileged proprioception and goal plus the element mask; its
  mean is a residual added to the prior's mean (ControlVAE / MaskedMimic style), its own sigma is q's.
- Decoder D(a | s^{p,real}, z): real proprioception and z only, no goal, Gaussian with a fixed variance.
- Linear skips (``CVAEConfig.linear_skips``): the prior's mean plus a linear map of its whole input, the
  decoder's action plus a linear map of z, so a goal's joint angles and keypoints can reach the action along a
  linear path as well as through the networks. Both start at zero (the networks' function unchanged).
- Goal rate (``CVAEConfig.goal_rate``): the prior may also see how fast each goal element moves
  (``ControlInterface.goal_rate_from_reference``), masked as the goal is, through a linear branch into its first
  layer (and its skip). Goals then come as (N, 2 * goal_dim): the goal, then its rate; a goal of goal_dim alone
  has a rate of zero (targets held still, a steady command). A model without it reads the first half only.
- Velocity head: a linear read-out of the robot's own planar root velocity from the prior's last hidden
  layer, trained beside the distillation (``DAggerConfig.velocity_weight``) so that the prior's features
  carry an estimate of what real proprioception does not measure; the deployed path does not use it.
Actions are joint targets in the environment's normalised units: (target - default pose) / action_scale.
"""

from __future__ import annotations

import copy
import dataclasses

import torch
import torch.nn.functional as F
from torch import nn

from bfm.interface import INTERFACE, ControlInterface

VELOCITY_DIM = 2  # the velocity head's output: the root's planar velocity (vx, vy) in its heading frame


@dataclasses.dataclass(frozen=True)
class CVAEConfig:
    latent_dim: int = 64
    prior_hidden: tuple[int, ...] = (256, 256)
    encoder_hidden: tuple[int, ...] = (512, 256)
    decoder_hidden: tuple[int, ...] = (256, 256)
    log_sigma_range: tuple[float, float] = (-5.0, 1.0)
    decoder_sigma: float = 0.1  # fixed std of the decoder's Gaussian (only scales the likelihood)
    # A linear path beside the prior's and the decoder's MLPs (zero at the start). With the teacher driving on
    # the train backward jog given the test take's mean arm angles (up to 0.3 rad off), the deployed path at
    # iteration 24900 moved its arm actions by 55-75% of what the teacher's labels moved (right elbow: +0.62
    # of +1.12), a constant bias that was 45% of its squared error there: the MLPs extrapolate a posture a few
    # of its normalised stds away from the takes' as a fraction of it. A linear map extrapolates in proportion.
    # Not in the paper; the deployed path is still the prior's mean on (s^{p,real}, masked g), then D(s^p, z).
    linear_skips: bool = False
    # The goal's rate of change beside the goal, in the prior (zero at the start). The encoder's path tracks
    # the four unseen test takes (iteration 27000: all four at 73.7 mm); given the reference's link velocities
    # only as its root's rigid motion, which is what one frame of targets tells the prior, it tracks them at
    # 105.8 mm, the deployed path's own level (106.2). Not in the paper, whose interface has positions only;
    # MaskedMimic's goals are several future frames, which carry the same.
    goal_rate: bool = False
    # Which rate (with goal_rate): False, the reference's own motion ("reference"); True, the goal's motion as the
    # robot sees it while it moves too ("observed": its own root velocity taken out, as differencing two
    # goals would give). What the encoder's path needs is the links' velocity errors, not the robot's own
    # velocity: given that velocity as the velocity head estimates it (errors and all) it tracked the test takes
    # at 79.5 mm, the walk forward at 96.0; with the errors true but its own velocity the reference root's,
    # at 73.8 mm, the walk forward at 46.0 (iteration 27000, randomisation off).
    goal_rate_observed: bool = False

    @property
    def goal_rate_kind(self) -> str | None:
        """What ``TrackingEnv.control_goal(rate=...)`` gives this model: None, "reference" or "observed"."""
        return None if not self.goal_rate else "observed" if self.goal_rate_observed else "reference"


def _mlp(in_dim: int, hidden: tuple[int, ...], out_dim: int) -> nn.Sequential:
    layers: list[nn.Module] = []
    for width in hidden:
        layers += [nn.Linear(in_dim, width), nn.ELU()]
        in_dim = width
    layers.append(nn.Linear(in_dim, out_dim))
    return nn.Sequential(*layers)


_VARIANCE_BLOCK_ROWS = 256


def batch_variance(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Population variance of the rows of ``x`` (B, D) about their ``mean``, summed over blocks of rows that
    stay in cache: a DAgger batch (6144, 1875) takes 7.5 ms instead of 92 ms for ``x.var(0)`` on one core
    (measured), equal to it within 1e-10."""
    total = torch.zeros_like(mean)
    for block in x.split(_VARIANCE_BLOCK_ROWS):
        centered = block - mean
        total += (centered * centered).sum(0)
    return total / x.shape[0]


class RunningNorm(nn.Module):
    """Running mean / std of inputs; frozen unless ``update`` is called (on rollouts only)."""

    def __init__(self, dim: int, eps: float = 1e-2):
        super().__init__()
        self.eps = eps
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, x.shape[-1]).to(self.mean.dtype)
        batch = x.shape[0]
        total = self.count + batch
        rate = batch / total
        batch_mean = x.mean(0)
        delta = batch_mean - self.mean
        self.mean += (rate * delta).to(self.mean.dtype)
        spread = batch_variance(x, batch_mean) - self.var + delta * (batch_mean - self.mean)
        self.var += (rate * spread).to(self.var.dtype)
        self.count.copy_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / (self.var.sqrt() + self.eps)


class BFMCVAE(nn.Module):
    def __init__(self, proprio_dim: int, privileged_dim: int, action_dim: int, config: CVAEConfig = CVAEConfig(),
                 interface: ControlInterface = INTERFACE):
        super().__init__()
        self.config = config
        self.interface = interface
        self.proprio_dim = proprio_dim
        self.privileged_dim = privileged_dim
        self.action_dim = action_dim
        goal_dim, elements = interface.goal_dim, interface.num_elements
        latent = config.latent_dim
        self.proprio_norm = RunningNorm(proprio_dim)
        self.goal_norm = RunningNorm(goal_dim)
        self.privileged_norm = RunningNorm(privileged_dim)
        self.prior = _mlp(proprio_dim + 2 * goal_dim, config.prior_hidden, 2 * latent)
        self.encoder = _mlp(privileged_dim + elements, config.encoder_hidden, 2 * latent)
        self.decoder = _mlp(proprio_dim + latent, config.decoder_hidden, action_dim)
        self.prior_skip = self.decoder_skip = None
        if config.linear_skips:
            self.prior_skip = nn.Linear(proprio_dim + 2 * goal_dim, latent, bias=False)
            self.decoder_skip = nn.Linear(latent, action_dim, bias=False)
            nn.init.zeros_(self.prior_skip.weight)
            nn.init.zeros_(self.decoder_skip.weight)
        self.velocity_head = nn.Linear(config.prior_hidden[-1], VELOCITY_DIM)
        self.goal_rate_norm = self.goal_rate_in = self.goal_rate_skip = None
        if config.goal_rate:  # registered last: a file without them keeps its optimiser's parameter order
            self.goal_rate_norm = RunningNorm(goal_dim)
            self.goal_rate_in = nn.Linear(goal_dim, config.prior_hidden[0], bias=False)
            nn.init.zeros_(self.goal_rate_in.weight)
            if config.linear_skips:
                self.goal_rate_skip = nn.Linear(goal_dim, latent, bias=False)
                nn.init.zeros_(self.goal_rate_skip.weight)
        self.register_buffer("element_of_dim", interface.element_of_dim.clone())
        # The encoder starts as a zero residual, so q equals the prior at initialisation.
        nn.init.zeros_(self.encoder[-1].weight)
        nn.init.zeros_(self.encoder[-1].bias)
        # The velocity head starts at zero, so its first gradients reach the prior's layers gently.
        nn.init.zeros_(self.velocity_head.weight)
        nn.init.zeros_(self.velocity_head.bias)

    # --- inference API (batched; used by DAgger, evaluation, the studio) ---------------------------
    def _split(self, out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_sigma = out.chunk(2, dim=-1)
        lo, hi = self.config.log_sigma_range
        return mu, log_sigma.clamp(lo, hi).exp()

    @property
    def goal_width(self) -> int:
        """The width of the goals this model reads: goal_dim, or twice that with the goal's rate."""
        return self.interface.goal_dim * (2 if self.config.goal_rate else 1)

    def prior_input(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        dims = mask.to(goal.dtype).index_select(-1, self.element_of_dim)
        # masked dimensions are exactly zero, flagged by `dims`; a goal's rate, if it has one, is not read here
        masked_goal = self.goal_norm(goal[..., :self.interface.goal_dim]) * dims
        return torch.cat((self.proprio_norm(proprio), masked_goal, dims), dim=-1)

    def goal_rate_input(self, goal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """The normalised, masked rate of a goal (N, 2 * goal_dim), or of a still one (N, goal_dim)."""
        g = self.interface.goal_dim
        rate = goal[..., g:] if goal.shape[-1] == 2 * g else torch.zeros_like(goal[..., :g])
        return self.goal_rate_norm(rate) * mask.to(goal.dtype).index_select(-1, self.element_of_dim)

    def encode_prior(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, sigma) of rho(z | s^{p,real}, g masked by mask); mask is per element (N, E)."""
        _, mu, sigma = self._prior_pass(proprio, goal, mask)
        return mu, sigma

    def encode_prior_and_velocity(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``encode_prior`` and the velocity head's estimate (N, 2) from the same hidden layer."""
        hidden, mu, sigma = self._prior_pass(proprio, goal, mask)
        return mu, sigma, self.velocity_head(hidden)

    def _prior_pass(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The prior's last hidden layer, mu (with the linear skip's part) and sigma."""
        x = self.prior_input(proprio, goal, mask)
        pre = self.prior[0](x)
        rate = None
        if self.goal_rate_in is not None:
            rate = self.goal_rate_input(goal, mask)
            pre = pre + self.goal_rate_in(rate)
        hidden = self.prior[1:-1](pre)
        mu, sigma = self._split(self.prior[-1](hidden))
        if self.prior_skip is not None:
            mu = mu + self.prior_skip(x)
        if self.goal_rate_skip is not None:
            mu = mu + self.goal_rate_skip(rate)
        return hidden, mu, sigma

    def encode_posterior(self, privileged: torch.Tensor, mask: torch.Tensor, prior_mu: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, sigma) of q(z | s^{p,sim}, s^{g,sim}, m): mean = encoder residual + prior mean."""
        x = torch.cat((self.privileged_norm(privileged), mask.to(privileged.dtype)), dim=-1)
        residual, sigma = self._split(self.encoder(x))
        return prior_mu + residual, sigma

    def decode(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """Mean action of D(a | s^{p,real}, z)."""
        action = self.decoder(torch.cat((self.proprio_norm(proprio), z), dim=-1))
        return action if self.decoder_skip is None else action + self.decoder_skip(z)

    def decode_latents(self, proprio: torch.Tensor, latents: tuple[torch.Tensor, ...]) -> list[torch.Tensor]:
        """Mean actions for several latents on the same proprioception, as ``decode`` gives each: the
        proprioception's share of the first layer (most of the decoder's work: 1875 of its 1939 inputs) is
        computed once, and the rest of the network runs on all latents as one batch."""
        first = self.decoder[0]
        p = self.proprio_dim
        shared = F.linear(self.proprio_norm(proprio), first.weight[:, :p], first.bias)
        hidden = torch.cat([shared + F.linear(z, first.weight[:, p:]) for z in latents])
        actions = self.decoder[1:](hidden)
        if self.decoder_skip is not None:
            actions = actions + self.decoder_skip(torch.cat(latents))
        return list(actions.split(proprio.shape[0]))

    @torch.no_grad()
    def act(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor, deterministic: bool = True,
            generator: torch.Generator | None = None) -> torch.Tensor:
        """Deployment: z from the prior (its mean when deterministic), then the decoder."""
        mu, sigma = self.encode_prior(proprio, goal, mask)
        z = mu if deterministic else mu + sigma * torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        return self.decode(proprio, z)

    def update_normalizers(self, proprio: torch.Tensor, goal: torch.Tensor, privileged: torch.Tensor) -> None:
        g = self.interface.goal_dim
        self.proprio_norm.update(proprio)
        self.goal_norm.update(goal[..., :g])
        if self.goal_rate_norm is not None and goal.shape[-1] == 2 * g:
            self.goal_rate_norm.update(goal[..., g:])
        self.privileged_norm.update(privileged)


def load_cvae_weights(model: BFMCVAE, weights: dict) -> None:
    """A saved CVAE's weights into ``model``; files from before the velocity head load without one (it keeps
    its initial weights: it is not on the deployed path)."""
    missing, unexpected = model.load_state_dict(weights, strict=False)
    # the velocity head is not on the deployed path; linear skips and a goal-rate branch missing from a file start
    # at zero, as new ones do (a rate normaliser without a count takes its first batch's statistics)
    missing = [k for k in missing
               if not k.startswith(("velocity_head.", "prior_skip.", "decoder_skip.", "goal_rate_"))]
    if missing or unexpected:
        raise ValueError(f"the saved BFM does not fit this CVAE: missing {missing}, unexpected {unexpected}")


class FoldedBFM(nn.Module):
    """The deployed path in inference form: the prior and the decoder of a trained ``BFMCVAE`` with its
    normalisers folded into their first layers, and one matmul for the proprioception's share of both. The
    same numbers as the CVAE's ``encode_prior``, ``decode`` and ``act`` (to float rounding), with about half
    the operations, which at batch 1 are most of the cost. A snapshot: fold again after training the CVAE.

    Folding: the prior's first layer sees [(p - m_p) / s_p, ((g - m_g) / s_g) * d, d], d the mask expanded
    to the goal's dimensions. With W = [W_p, W_g, W_d] that is W_p / s_p p + (W_g / s_g)(g * d) + C e + b',
    where e is the element mask, C sums (W_d - W_g m_g / s_g) over each element's dimensions, and b' takes
    the proprioception's mean. The decoder's first layer folds the same way on p. A prior skip is folded with
    the first layer, as rows of its own whose outputs join the mean without the MLP. A goal-rate branch folds
    as the goal does: columns W_r / s_r on the masked rate, its mean's share into C (a still goal: rate 0).
    """

    def __init__(self, model: BFMCVAE):
        super().__init__()
        p, g, h = model.proprio_dim, model.interface.goal_dim, model.config.prior_hidden[0]
        first, dec = model.prior[0], model.decoder[0]
        skip = model.prior_skip
        with torch.no_grad():
            # the first layer's rows, then the skip's (no bias of its own): both read the same normalised input
            weight = first.weight if skip is None else torch.cat((first.weight, skip.weight))
            bias = first.bias if skip is None else torch.cat((first.bias, torch.zeros(skip.out_features)))
            inv_p = 1.0 / (model.proprio_norm.var.sqrt() + model.proprio_norm.eps)
            inv_g = 1.0 / (model.goal_norm.var.sqrt() + model.goal_norm.eps)
            w_p, w_g, w_d = weight[:, :p] * inv_p, weight[:, p:p + g] * inv_g, weight[:, p + g:]
            d_p, d_z = dec.weight[:, :p] * inv_p, dec.weight[:, p:]
            mean_p = model.proprio_norm.mean
            per_element = F.one_hot(model.element_of_dim, model.interface.num_elements).to(w_g.dtype)
            self.register_buffer("proprio_weight", torch.cat((w_p, d_p)).contiguous())
            self.register_buffer("proprio_bias", torch.cat((bias - w_p @ mean_p, dec.bias - d_p @ mean_p)))
            constant = w_d - w_g * model.goal_norm.mean
            columns = [w_g]
            if model.goal_rate_in is not None:  # rows as the first layer's: the branch's, then its skip's
                rate = model.goal_rate_in.weight
                if skip is not None:
                    rate = torch.cat((rate, model.goal_rate_skip.weight))
                norm = model.goal_rate_norm
                w_r = rate / (norm.var.sqrt() + norm.eps)
                columns.append(w_r)
                constant = constant - w_r * norm.mean
            self.register_buffer("goal_weight", torch.cat((*columns, constant @ per_element), 1).contiguous())
            # a still goal's (rate 0): the rate's columns left out, its mean's share kept in C
            self.register_buffer("still_goal_weight", None if len(columns) == 1 else
                                 torch.cat((w_g, constant @ per_element), 1).contiguous())
            self.register_buffer("latent_weight", d_z.contiguous())
            self.register_buffer("decoder_skip_weight", None if model.decoder_skip is None
                                 else model.decoder_skip.weight.detach().clone().contiguous())
        self.register_buffer("element_of_dim", model.element_of_dim.clone())
        self.prior_rest, self.decoder_rest = copy.deepcopy(model.prior[1:]), copy.deepcopy(model.decoder[1:])
        self.skip_width = 0 if skip is None else skip.out_features
        self.prior_width, self.config, self.proprio_dim = h, model.config, p
        self.goal_dim, self.goal_rate = g, self.still_goal_weight is not None
        self.requires_grad_(False)

    def shared(self, proprio: torch.Tensor) -> torch.Tensor:
        """The proprioception's share of the prior's and the decoder's first layers, for ``prior_from`` and
        ``decode_from`` (one matmul for both)."""
        return F.linear(proprio, self.proprio_weight, self.proprio_bias)

    def _prior(self, shared: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        e = mask.to(goal.dtype)
        dims = e.index_select(-1, self.element_of_dim)
        g = self.goal_dim
        weight = self.goal_weight
        if self.goal_rate and goal.shape[-1] == 2 * g:
            x = torch.cat((goal[..., :g] * dims, goal[..., g:] * dims, e), dim=-1)
        else:
            x = torch.cat((goal[..., :g] * dims, e), dim=-1)
            if self.goal_rate:
                weight = self.still_goal_weight
        h, s = self.prior_width, self.skip_width
        pre = shared[..., :h + s] + F.linear(x, weight)
        out = self.prior_rest(pre[..., :h])
        if s:  # the skip joins the mean (the first latent_dim outputs), not the log-sigma
            out = torch.cat((out[..., :s] + pre[..., h:], out[..., s:]), dim=-1)
        return out

    def prior_from(self, shared: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        mu, log_sigma = self._prior(shared, goal, mask).chunk(2, dim=-1)
        lo, hi = self.config.log_sigma_range
        return mu, log_sigma.clamp(lo, hi).exp()

    def decode_from(self, shared: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        action = self.decoder_rest(shared[..., self.prior_width + self.skip_width:] + F.linear(z, self.latent_weight))
        return action if self.decoder_skip_weight is None else action + F.linear(z, self.decoder_skip_weight)

    @torch.inference_mode()
    def encode_prior(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        return self.prior_from(self.shared(proprio), goal, mask)

    @torch.inference_mode()
    def decode(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        return self.decode_from(self.shared(proprio), z)

    @torch.inference_mode()
    def act(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """Prior mean, then decoder, with the proprioception's matmul done once for both."""
        shared = self.shared(proprio)
        mu = self._prior(shared, goal, mask)[..., :self.config.latent_dim]
        return self.decode_from(shared, mu)

    forward = act


def gaussian_kl(mu_q: torch.Tensor, sigma_q: torch.Tensor, mu_p: torch.Tensor, sigma_p: torch.Tensor) -> torch.Tensor:
    """KL(N(mu_q, sigma_q) || N(mu_p, sigma_p)) summed over the last axis."""
    var_q, var_p = sigma_q.pow(2), sigma_p.pow(2)
    return (torch.log(sigma_p / sigma_q) + (var_q + (mu_q - mu_p).pow(2)) / (2.0 * var_p) - 0.5).sum(-1)


class DeployableBFM(nn.Module):
    """Prior plus decoder as one deterministic module: (proprio, goal, element mask) -> action. For ONNX."""

    def __init__(self, model: BFMCVAE):
        super().__init__()
        self.model = model

    def forward(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        mu, _ = self.model.encode_prior(proprio, goal, mask)
        return self.model.decode(proprio, mu)
