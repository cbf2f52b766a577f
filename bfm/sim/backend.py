"""Physics backends: N G1 worlds held as arrays and stepped together.

Tasks and training talk only to ``PhysicsBackend``; the CPU backend below runs ``mujoco.rollout`` on a
thread pool, and a GPU backend (MuJoCo Warp) can implement the same few methods later.
"""

from __future__ import annotations

import abc
import copy
import os

import mujoco
import numpy as np
from mujoco import rollout

_STATE_SPEC = mujoco.mjtState.mjSTATE_FULLPHYSICS
_CONTROL_SPEC = mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_QFRC_APPLIED
# A state this fast (rad/s or m/s) means the integration blew up, though the numbers are still finite.
_UNSTABLE_SPEED = 1.0e3


class PhysicsBackend(abc.ABC):
    """State of N worlds: ``qpos`` (N, nq), ``qvel`` (N, nv), ``sensordata`` (N, nsensordata) after the
    last physics step, and ``sensor_mean`` averaged over the substeps of the last control step."""

    num_envs: int
    model: mujoco.MjModel
    qpos: np.ndarray
    qvel: np.ndarray
    sensordata: np.ndarray
    sensor_mean: np.ndarray

    @abc.abstractmethod
    def set_state(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Place the given worlds at (qpos, qvel) and refresh their sensors without stepping."""

    @abc.abstractmethod
    def step(self, ctrl: np.ndarray, qfrc_applied: np.ndarray | None, nstep: int) -> np.ndarray:
        """Advance all worlds nstep physics steps under constant controls; returns a bool (N,) array
        marking worlds whose state became non-finite or unstable (their state is left as it is)."""

    @abc.abstractmethod
    def env_model(self, env_id: int) -> mujoco.MjModel:
        """The model of one world, which domain randomisation may edit in place."""

    @abc.abstractmethod
    def close(self) -> None:
        ...


class MujocoRolloutBackend(PhysicsBackend):
    def __init__(self, model: mujoco.MjModel, num_envs: int, nthread: int | None = None,
                 per_env_models: bool = False):
        self.model = model
        self.num_envs = num_envs
        self.nthread = max(1, nthread or os.cpu_count() or 1)
        # One model per world only when randomisation needs it (copies are a few hundred kB each).
        self.models = [copy.copy(model) for _ in range(num_envs)] if per_env_models else [model] * num_envs
        self._datas = [mujoco.MjData(model) for _ in range(self.nthread)]
        self._scratch = mujoco.MjData(model)
        self._runner = rollout.Rollout(nthread=self.nthread)
        self.nstate = mujoco.mj_stateSize(model, _STATE_SPEC)
        self.state = np.zeros((num_envs, self.nstate))
        self.sensordata = np.zeros((num_envs, model.nsensordata))
        self.sensor_mean = np.zeros((num_envs, model.nsensordata))
        self._out_states: np.ndarray | None = None
        self._out_sensors: np.ndarray | None = None
        self._control: np.ndarray | None = None  # (N, nstep, nu + nv): ctrl and qfrc_applied, reused
        self._qpos_slice = slice(1, 1 + model.nq)
        self._qvel_slice = slice(1 + model.nq, 1 + model.nq + model.nv)
        for env_id in range(num_envs):
            self._scratch_forward(env_id, model.qpos0, np.zeros(model.nv))

    @property
    def qpos(self) -> np.ndarray:
        return self.state[:, self._qpos_slice]

    @property
    def qvel(self) -> np.ndarray:
        return self.state[:, self._qvel_slice]

    def env_model(self, env_id: int) -> mujoco.MjModel:
        if self.models[env_id] is self.model and self.num_envs > 1:
            raise RuntimeError("this backend shares one model between worlds; build it with per_env_models=True")
        return self.models[env_id]

    def _scratch_forward(self, env_id: int, qpos: np.ndarray, qvel: np.ndarray) -> None:
        data = self._scratch
        mujoco.mj_resetData(self.models[env_id], data)
        data.qpos[:] = qpos
        data.qvel[:] = qvel
        mujoco.mj_forward(self.models[env_id], data)
        mujoco.mj_getState(self.models[env_id], data, self.state[env_id], _STATE_SPEC)
        self.sensordata[env_id] = data.sensordata
        self.sensor_mean[env_id] = data.sensordata

    def set_state(self, env_ids: np.ndarray, qpos: np.ndarray, qvel: np.ndarray) -> None:
        # Only at resets (a few worlds per step): a Python loop here is off the hot path.
        for k, env_id in enumerate(np.asarray(env_ids).reshape(-1)):
            self._scratch_forward(int(env_id), qpos[k], qvel[k])

    def step(self, ctrl: np.ndarray, qfrc_applied: np.ndarray | None, nstep: int) -> np.ndarray:
        nu = self.model.nu
        if self._out_states is None or self._out_states.shape[1] != nstep:
            self._out_states = np.zeros((self.num_envs, nstep, self.nstate))
            self._out_sensors = np.zeros((self.num_envs, nstep, self.model.nsensordata))
            self._control = np.zeros((self.num_envs, nstep, nu + self.model.nv))
        states, sensors, control = self._out_states, self._out_sensors, self._control
        control[:, :, :nu] = ctrl[:, None]
        control[:, :, nu:] = 0.0 if qfrc_applied is None else qfrc_applied[:, None]
        # skip_checks needs preallocated outputs; it saves per-call validation of N models.
        self._runner.rollout(
            self.models, self._datas, self.state, control, control_spec=_CONTROL_SPEC, nstep=nstep,
            skip_checks=True, state=states, sensordata=sensors,
        )
        final = states[:, -1]
        # MuJoCo resets a world whose state went bad (NaN, huge values) to qpos0 with a warning; its
        # clock restarting is how we see that through rollout.
        expected_time = self.state[:, 0] + nstep * self.model.opt.timestep
        bad = np.abs(final[:, 0] - expected_time) > 0.5 * self.model.opt.timestep
        bad |= ~np.all(np.isfinite(final), axis=1)
        bad |= np.abs(final[:, self._qvel_slice]).max(axis=1) > _UNSTABLE_SPEED
        self.state[:] = final
        self.sensordata[:] = sensors[:, -1]
        np.add.reduce(sensors, axis=1, out=self.sensor_mean)
        self.sensor_mean *= 1.0 / nstep
        return bad

    def close(self) -> None:
        self._runner.close()
