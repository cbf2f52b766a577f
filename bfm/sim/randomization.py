"""Domain randomisation of the paper's Table II: dynamics per episode, perturbations during it.

Dynamics (resampled for a world each time it resets): base CoM offset U(-0.1, 0.1) m per axis, link
masses U(0.9, 1.1) x default, friction U(0.5, 1.2), P and D gains U(0.9, 1.1) x default. Torque RFI
(random force injection, Campanaro et al.): a joint torque U(-1, 1) x 0.05 x torque limit, resampled each
control step. Pushes: every U(5, 10) s a world's root gets a random planar velocity change of up to 1 m/s.

Three training-only knobs change how often and how hard training pushes, never the evaluation protocol
(see ``for_evaluation``): ``push_phase_at_reset``, ``training_push_interval_s`` and
``training_push_max_velocity``. With reference state initialisation, training episodes last ~4.4 s on
average (iteration 15778 of the shipped run), shorter than the 5-10 s before a world's first push, so most
training episodes never met one while every 12-14 s evaluation clip meets one or two.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

from bfm.robot import G1


@dataclasses.dataclass(frozen=True)
class RandomizationConfig:
    enabled: bool = True
    com_offset: tuple[float, float] = (-0.1, 0.1)  # metres, per axis, base (pelvis) only
    link_mass_scale: tuple[float, float] = (0.9, 1.1)
    friction: tuple[float, float] = (0.5, 1.2)
    kp_scale: tuple[float, float] = (0.9, 1.1)
    kd_scale: tuple[float, float] = (0.9, 1.1)
    torque_rfi: float = 0.05  # fraction of each joint's torque limit
    push_interval_s: tuple[float, float] = (5.0, 10.0)
    push_max_velocity: float = 1.0  # m/s
    randomize_dynamics: bool = True
    randomize_torque: bool = True
    randomize_pushes: bool = True
    # Training only. True: an episode's first push comes after U(0, 1) x one sampled interval, as if the
    # push process had been running before the reset, so short (RSI) episodes meet pushes at the Table II
    # rate; False: a full interval after the reset, as in evaluation.
    push_phase_at_reset: bool = False
    # Training only: push interval used instead of push_interval_s while training (more pushes per sample);
    # evaluation keeps push_interval_s. None: push_interval_s.
    training_push_interval_s: tuple[float, float] | None = None
    # Training only: the largest push used instead of push_max_velocity while training, so that Table II's
    # pushes sit inside what training practised rather than at its edge (the usual margin in sim-to-real
    # pipelines; evaluation keeps push_max_velocity). None: push_max_velocity.
    training_push_max_velocity: float | None = None

    def __post_init__(self):
        if self.training_push_max_velocity is not None and not self.training_push_max_velocity >= 0:
            raise ValueError(
                f"training_push_max_velocity must be >= 0 m/s, got {self.training_push_max_velocity}")

    @classmethod
    def off(cls) -> RandomizationConfig:
        return cls(enabled=False)

    def for_evaluation(self) -> RandomizationConfig:
        """The same ranges with the training-only push knobs removed: the protocol evaluations share."""
        return dataclasses.replace(self, push_phase_at_reset=False, training_push_interval_s=None,
                                   training_push_max_velocity=None)

    # What a world is pushed with: the training override where one is set, else Table II's value. Both
    # knobs resolve here, so a training override of 0 m/s means no pushes rather than falling back.
    @property
    def effective_push_interval_s(self) -> tuple[float, float]:
        return self.push_interval_s if self.training_push_interval_s is None else self.training_push_interval_s

    @property
    def effective_push_max_velocity(self) -> float:
        return self.push_max_velocity if self.training_push_max_velocity is None else self.training_push_max_velocity


@dataclasses.dataclass
class DynamicsSample:
    com_offset: np.ndarray  # (3,)
    mass_scale: np.ndarray  # (nbody,)
    friction: float
    kp_scale: np.ndarray  # (nu,)
    kd_scale: np.ndarray  # (nu,)


class DomainRandomizer:
    def __init__(self, config: RandomizationConfig, nominal: mujoco.MjModel, seed: int = 0):
        self.config = config
        self.nominal = nominal
        self.rng = np.random.default_rng(seed)
        self.root_body = nominal.body(G1.root_body).id
        self.robot_bodies = np.arange(1, nominal.nbody)
        floor = nominal.geom("floor").id
        self.contact_geoms = np.array(
            [g for g in range(nominal.ngeom) if g != floor and (nominal.geom_contype[g] or nominal.geom_conaffinity[g])]
        )
        self.torque_limit = G1.torque_limit
        # qvel index of each actuated joint, for torque injection.
        self.actuated_dofs = np.array([nominal.jnt_dofadr[nominal.actuator_trnid[a, 0]] for a in range(nominal.nu)])

    @property
    def dynamics_on(self) -> bool:
        return self.config.enabled and self.config.randomize_dynamics

    def sample_dynamics(self) -> DynamicsSample:
        c, u = self.config, self.rng.uniform
        nu = self.nominal.nu
        return DynamicsSample(
            com_offset=u(*c.com_offset, size=3),
            mass_scale=u(*c.link_mass_scale, size=self.nominal.nbody),
            friction=float(u(*c.friction)),
            kp_scale=u(*c.kp_scale, size=nu),
            kd_scale=u(*c.kd_scale, size=nu),
        )

    def apply(self, model: mujoco.MjModel, sample: DynamicsSample) -> None:
        """Write a dynamics sample into a world's model copy, starting from the nominal values."""
        nom = self.nominal
        model.body_mass[self.robot_bodies] = nom.body_mass[self.robot_bodies] * sample.mass_scale[self.robot_bodies]
        model.body_inertia[self.robot_bodies] = (
            nom.body_inertia[self.robot_bodies] * sample.mass_scale[self.robot_bodies, None]
        )
        model.body_ipos[self.root_body] = nom.body_ipos[self.root_body] + sample.com_offset
        model.geom_friction[self.contact_geoms, 0] = sample.friction
        kp = nom.actuator_gainprm[:, 0] * sample.kp_scale
        kd = -nom.actuator_biasprm[:, 2] * sample.kd_scale
        model.actuator_gainprm[:, 0] = kp
        model.actuator_biasprm[:, 1] = -kp
        model.actuator_biasprm[:, 2] = -kd

    def randomize_world(self, model: mujoco.MjModel) -> DynamicsSample | None:
        if not self.dynamics_on:
            return None
        sample = self.sample_dynamics()
        self.apply(model, sample)
        return sample

    def torque_injection(self, num_envs: int, nv: int) -> np.ndarray | None:
        if not (self.config.enabled and self.config.randomize_torque and self.config.torque_rfi > 0):
            return None
        qfrc = np.zeros((num_envs, nv))
        qfrc[:, self.actuated_dofs] = self.rng.uniform(-1.0, 1.0, (num_envs, len(self.actuated_dofs))) * (
            self.config.torque_rfi * self.torque_limit
        )
        return qfrc

    def next_push_delay(self, n: int) -> np.ndarray:
        return self.rng.uniform(*self.config.effective_push_interval_s, size=n)

    def first_push_delay(self, n: int) -> np.ndarray:
        """Time from a reset to the episode's first push."""
        delay = self.next_push_delay(n)
        return delay * self.rng.uniform(0.0, 1.0, n) if self.config.push_phase_at_reset else delay

    def push_velocity(self, n: int) -> np.ndarray:
        """Planar velocity changes with norm at most the (training) push_max_velocity."""
        angle = self.rng.uniform(0.0, 2 * np.pi, n)
        speed = self.rng.uniform(0.0, self.config.effective_push_max_velocity, n)
        return np.stack((speed * np.cos(angle), speed * np.sin(angle)), axis=1)

    @property
    def pushes_on(self) -> bool:
        return self.config.enabled and self.config.randomize_pushes and self.config.effective_push_max_velocity > 0
