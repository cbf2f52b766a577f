"""Build the MuJoCo model the simulator steps: the fetched G1 scene, wrists frozen, chosen contact geometry
and solver settings, and the sensors the batched backend reads back.

The defaults are a measured choice (``benchmarks/physics_choice.py``, figures in ``docs/physics.md``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

import mujoco
import numpy as np

from bfm.robot import FROZEN_JOINTS, G1, JOINT_NAMES

FootGeometry = Literal["full", "two_capsules", "four_spheres"]

# Foot sole of the G1 in the ankle-roll link frame (from the MJCF's seven capsules).
_SOLE_X = (-0.05, 0.125)
_SOLE_Y = 0.022
_SOLE_Z = -0.025
_SOLE_RADIUS = 0.01
_SOLE_FRICTION = 0.6


@dataclasses.dataclass(frozen=True)
class PhysicsConfig:
    """Physics of one simulated G1. 200 Hz physics and 50 Hz control are the paper's setting."""

    timestep: float = 0.005
    decimation: int = 4  # physics steps per control step (0.005 s x 4 = 50 Hz control)
    foot_geometry: FootGeometry = "two_capsules"
    self_collision: bool = False
    solver_iterations: int = 10
    line_search_iterations: int = 20
    integrator: Literal["implicitfast", "euler"] = "implicitfast"
    # The shipped MJCF makes every non-foot collision frictionless (condim 1): a fallen robot then slides
    # away on the floor at constant speed (seen), and getting up from the ground is impossible. Friction
    # on all robot geoms costs nothing while only the feet touch the floor.
    body_friction: bool = True

    @property
    def control_dt(self) -> float:
        return self.timestep * self.decimation


@dataclasses.dataclass(frozen=True)
class SensorLayout:
    """Where each quantity sits in a sensordata row."""

    num_tracked: int
    num_joints: int

    @property
    def body_pos(self) -> slice:
        return slice(0, 3 * self.num_tracked)

    @property
    def body_quat(self) -> slice:
        start = 3 * self.num_tracked
        return slice(start, start + 4 * self.num_tracked)

    @property
    def body_lin_vel(self) -> slice:
        start = 7 * self.num_tracked
        return slice(start, start + 3 * self.num_tracked)

    @property
    def body_ang_vel(self) -> slice:
        start = 10 * self.num_tracked
        return slice(start, start + 3 * self.num_tracked)

    @property
    def foot_force(self) -> slice:
        start = 13 * self.num_tracked
        return slice(start, start + 2)

    @property
    def actuator_force(self) -> slice:
        start = 13 * self.num_tracked + 2
        return slice(start, start + self.num_joints)

    @property
    def size(self) -> int:
        return 13 * self.num_tracked + 2 + self.num_joints


def _replace_feet(spec: mujoco.MjSpec, geometry: FootGeometry) -> None:
    if geometry == "full":
        return
    for side in ("left", "right"):
        body = spec.body(f"{side}_ankle_roll_link")
        for i in range(1, 8):
            spec.delete(spec.geom(f"{side}_foot{i}_collision"))
        if geometry == "two_capsules":
            for k, y in enumerate((-_SOLE_Y, _SOLE_Y)):
                body.add_geom(
                    name=f"{side}_sole{k}_collision", type=mujoco.mjtGeom.mjGEOM_CAPSULE,
                    fromto=[_SOLE_X[0], y, _SOLE_Z, _SOLE_X[1], y, _SOLE_Z], size=[_SOLE_RADIUS, 0, 0],
                    friction=[_SOLE_FRICTION, 0.005, 0.0001], condim=3, priority=1, group=3,
                )
        elif geometry == "four_spheres":
            k = 0
            for x in _SOLE_X:
                for y in (-_SOLE_Y, _SOLE_Y):
                    body.add_geom(
                        name=f"{side}_sole{k}_collision", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                        pos=[x, y, _SOLE_Z], size=[_SOLE_RADIUS, 0, 0],
                        friction=[_SOLE_FRICTION, 0.005, 0.0001], condim=3, priority=1, group=3,
                    )
                    k += 1
        else:
            raise ValueError(f"unknown foot geometry '{geometry}'")


def _filter_self_collision(spec: mujoco.MjSpec) -> None:
    # Robot geoms collide with the floor only: robot (type 2, affinity 1) x floor (type 1, affinity 2).
    for geom in spec.geoms:
        if geom.name == "floor":
            geom.contype, geom.conaffinity = 1, 2
        elif geom.contype or geom.conaffinity:
            geom.contype, geom.conaffinity = 2, 1


def _add_sensors(spec: mujoco.MjSpec) -> None:
    for sensor in list(spec.sensors):
        spec.delete(sensor)
    kinds = (
        mujoco.mjtSensor.mjSENS_FRAMEPOS, mujoco.mjtSensor.mjSENS_FRAMEQUAT,
        mujoco.mjtSensor.mjSENS_FRAMELINVEL, mujoco.mjtSensor.mjSENS_FRAMEANGVEL,
    )
    for kind in kinds:
        for body in G1.tracked_bodies:
            spec.add_sensor(
                name=f"{body}_{kind.name.lower()}", type=kind,
                objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=body,
            )
    for foot in G1.feet:
        site = spec.body(foot).add_site(
            name=f"{foot}_sole", type=mujoco.mjtGeom.mjGEOM_BOX,
            pos=[0.04, 0.0, -0.03], size=[0.1, 0.045, 0.02],
        )
        spec.add_sensor(name=f"{foot}_touch", type=mujoco.mjtSensor.mjSENS_TOUCH,
                        objtype=mujoco.mjtObj.mjOBJ_SITE, objname=site.name)
    for joint in JOINT_NAMES:
        spec.add_sensor(name=f"{joint}_force", type=mujoco.mjtSensor.mjSENS_ACTUATORFRC,
                        objtype=mujoco.mjtObj.mjOBJ_ACTUATOR, objname=joint)


def build_spec(config: PhysicsConfig = PhysicsConfig(), scene_xml: str | None = None,
               keep_visual_geoms: bool = False) -> mujoco.MjSpec:
    """The simulation spec. Visual meshes are dropped unless asked for: physics never reads them, and
    without them a per-world model copy (for randomisation) is small."""
    if scene_xml is None:
        from bfm.assets import require_assets

        scene_xml = str(require_assets().scene_xml)
    spec = mujoco.MjSpec.from_file(scene_xml)
    for joint in FROZEN_JOINTS:
        spec.delete(spec.actuator(joint))
        spec.delete(spec.joint(joint))
    for key in list(spec.keys):
        spec.delete(key)  # the scene's keyframes are sized for 29 joints
    _replace_feet(spec, config.foot_geometry)
    if config.body_friction:
        for geom in spec.geoms:
            if geom.name != "floor" and (geom.contype or geom.conaffinity) and geom.condim == 1:
                geom.condim = 3
    if not config.self_collision:
        _filter_self_collision(spec)
    _add_sensors(spec)
    spec.compiler.discardvisual = not keep_visual_geoms
    spec.option.timestep = config.timestep
    spec.option.iterations = config.solver_iterations
    spec.option.ls_iterations = config.line_search_iterations
    spec.option.integrator = (
        mujoco.mjtIntegrator.mjINT_IMPLICITFAST if config.integrator == "implicitfast"
        else mujoco.mjtIntegrator.mjINT_EULER
    )
    return spec


def build_model(config: PhysicsConfig = PhysicsConfig(), scene_xml: str | None = None,
                keep_visual_geoms: bool = False) -> mujoco.MjModel:
    model = build_spec(config, scene_xml, keep_visual_geoms).compile()
    _check_layout(model)
    return model


def sensor_layout() -> SensorLayout:
    return SensorLayout(num_tracked=len(G1.tracked_bodies), num_joints=len(JOINT_NAMES))


def _check_layout(model: mujoco.MjModel) -> None:
    layout = sensor_layout()
    if model.nsensordata != layout.size:
        raise RuntimeError(f"sensor layout mismatch: model has {model.nsensordata}, expected {layout.size}")
    if model.nu != len(JOINT_NAMES) or model.nq != 7 + len(JOINT_NAMES):
        raise RuntimeError(f"unexpected model size nq={model.nq} nu={model.nu}")


def qpos_from_reference(root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray) -> np.ndarray:
    """(N, 7 + 23) MuJoCo qpos from root position, wxyz quaternion and controlled joint positions."""
    return np.concatenate([root_pos, root_quat, joint_pos], axis=-1)
