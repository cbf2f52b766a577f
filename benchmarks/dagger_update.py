"""One DAgger minibatch step of the BFM (forward and backward of the CVAE's loss) at the shipped sizes: the
deployed path and the encoder's path decoded in one pass (``BFMCVAE.decode_latents``, what the trainer
does) beside two separate ``decode`` calls, measured alternately in the same process.

    python benchmarks/dagger_update.py [--batch 1536] [--threads 1] [--repeats 12]

Both give the same loss and gradients (tests/test_bfm.py); the one pass computes the proprioception's share
of the decoder's first layer once and never forms the gradient of the decoder's input.
"""

from __future__ import annotations

import statistics
import time

import torch
import tyro

from bfm.foundation.cvae import BFMCVAE, CVAEConfig, gaussian_kl
from bfm.interface import INTERFACE

PROPRIO_DIM, PRIVILEGED_DIM, ACTION_DIM = 1875, 1104, 23  # the G1 env's sizes (25-step history)


def main(batch: int = 1536, threads: int = 1, repeats: int = 12) -> None:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = BFMCVAE(PROPRIO_DIM, PRIVILEGED_DIM, ACTION_DIM, CVAEConfig())
    proprio, privileged = torch.randn(batch, PROPRIO_DIM), torch.randn(batch, PRIVILEGED_DIM)
    goal, teacher = torch.randn(batch, INTERFACE.goal_dim), torch.randn(batch, ACTION_DIM)
    mask = torch.rand(batch, INTERFACE.num_elements) < 0.5

    def step(one_pass: bool) -> float:
        start = time.perf_counter()
        model.zero_grad()
        mu_p, sigma_p = model.encode_prior(proprio, goal, mask)
        mu_q, sigma_q = model.encode_posterior(privileged, mask, mu_p)
        z = mu_q + sigma_q * torch.randn_like(mu_q)
        if one_pass:
            action, deployed = model.decode_latents(proprio, (z, mu_p))
        else:
            action, deployed = model.decode(proprio, z), model.decode(proprio, mu_p)
        loss = ((action - teacher).pow(2).sum(-1).mean() + (deployed - teacher).pow(2).sum(-1).mean()
                + 0.01 * gaussian_kl(mu_q, sigma_q, mu_p, sigma_p).mean())
        loss.backward()
        return time.perf_counter() - start

    times: dict[bool, list[float]] = {True: [], False: []}
    for _ in range(2):  # warm-up
        step(True), step(False)
    for _ in range(repeats):  # alternated, so a change in the machine's load falls on both
        for one_pass in (False, True):
            times[one_pass].append(step(one_pass))
    separate, together = statistics.median(times[False]), statistics.median(times[True])
    print(f"batch {batch}, {threads} thread(s), median of {repeats}:")
    print(f"  two decode calls      {separate * 1e3:7.1f} ms per minibatch step")
    print(f"  decode_latents        {together * 1e3:7.1f} ms per minibatch step")
    print(f"one pass / two calls: {together / separate:.2f}")


if __name__ == "__main__":
    tyro.cli(main)
