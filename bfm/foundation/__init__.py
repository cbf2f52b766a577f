"""The Behavior Foundation Model (paper IV, V): the CVAE, its control modes and latent operations, the
deployable policy, and the DAgger distillation that trains it from the proxy.

- ``cvae``: prior, residual encoder, goal-free decoder.
- ``modes``: named control modes as element masks.
- ``latent``: composition and modulation in the prior's latent space.
- ``policy``: the deployable BFM (load, latent rule, act, save); imports nothing from training.
- ``config``, ``masks``, ``dagger``: the distillation's configs, the mask curriculum, the trainer.
"""
