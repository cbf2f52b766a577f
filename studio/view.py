"""The viser 3D view: a thin adapter over the session and the job manager.

Every control calls a session (or job manager) method; every displayed value is read back from
``Session.snapshot()`` on a refresh loop, so a change made through the REST API shows here too. The only
things kept here are the viser handles and what is needed not to echo a value back (the value last
pushed, the last time a person dragged a gizmo).

Drawing: the G1's visual meshes (trimesh, decimated for software WebGL), one batched handle per body
holding the robot and its translucent reference (hidden when no clip plays underneath), poses by forward
kinematics of both qpos, pushed in one ``atomic()`` batch at ``POSE_HZ``, and not at all while nothing
moves. The camera follows the robot smoothly at the same rate (``follow_step``) and holds still while a
gizmo is dragged.
"""

from __future__ import annotations

import html
import threading
import time

import mujoco
import numpy as np
import trimesh
import viser

from bfm.interface import INTERFACE
from bfm.sim.model import PhysicsConfig, build_model
from studio import latents
from studio.control import MODES, VR_TARGETS
from studio.job_kinds import JOB_KINDS
from studio.policy import bfm_for_jobs, residuals_for, scan_checkpoints
from studio.session import FALL_ACTIONS

POSE_HZ = 25.0
GUI_HZ = 4.0
FACES_PER_BODY = 1500
ROBOT_COLOR = (170, 180, 200)
GHOST_COLOR = (255, 150, 60)
GIZMO_SCALE = 0.3  # arrows shorter than the hands are apart; larger than that is easy to grab
VR_LABELS = {"head": "head", "left_hand": "left hand", "right_hand": "right hand"}
FOLLOW_TAU_S = 0.25  # the camera closes on the robot with this time constant: smooth, never a jump
# The panel is docked on the right: the camera aims this share of its distance to the robot's right, so
# the robot sits a little left of the middle, clear of the panel (a browser run with 0.18 put it up to
# 0.6 of the half-width left while walking).
PANEL_SHIFT = 0.06
TELEPORT_M = 0.5  # the robot moved this far in one pose step: a reset, caught up at once
FALL_LABELS = dict(zip(FALL_ACTIONS, ("reset onto the clip", "stand up where it is", "pause"), strict=True))


def _status_html(lines: list[str]) -> str:
    """The status panel: always three single lines, each cut with an ellipsis, so the tabs below never
    move when the text changes."""
    rows = "".join(f'<div style="white-space:nowrap;overflow:hidden;text-overflow:ellipsis">{line}</div>'
                   for line in lines[:3])
    return f'<div style="height:4.2em;line-height:1.4em;font-size:0.85em;overflow:hidden">{rows}</div>'


LOOK_HEIGHT = 0.75  # m: the camera looks at the robot's waist
# A new page's camera is placed again until it reports the placement (at most this long): a placement sent
# before the page's scene is ready is lost, and the follow camera keeps the height it finds.
PLACE_NEW_CAMERA_S = 5.0


def follow_step(position: np.ndarray, look_at: np.ndarray, robot: np.ndarray, dt: float,
                velocity: np.ndarray | None = None, tau: float = FOLLOW_TAU_S) -> tuple[np.ndarray, np.ndarray]:
    """One step of the follow camera: the look-at point eases towards the robot (at waist height, shifted
    to clear the panel, and ahead by its velocity times tau, which cancels the easing's lag behind a
    walking robot), and the camera moves with it, keeping the person's angle and distance."""
    position, look_at = np.asarray(position, float), np.asarray(look_at, float)
    view = look_at - position
    right = np.cross(view, [0.0, 0.0, 1.0])
    norm = np.linalg.norm(right)
    right = right / norm if norm > 1e-6 else np.zeros(3)
    goal = np.array([robot[0], robot[1], LOOK_HEIGHT]) + PANEL_SHIFT * np.linalg.norm(view) * right
    if velocity is not None:
        goal[:2] += tau * np.asarray(velocity)[:2]
    delta = goal - look_at
    delta[2] = 0.0  # height is the person's to choose
    gain = 1.0 - np.exp(-dt / tau)
    return position + gain * delta, look_at + gain * delta


def body_meshes(model: mujoco.MjModel, faces_per_body: int = FACES_PER_BODY) -> dict[int, trimesh.Trimesh]:
    """The visual meshes of each body, in the body frame, merged and decimated (cached on disk)."""
    from bfm.assets import cache_dir

    cache = cache_dir() / "studio" / f"g1_meshes_{faces_per_body}_{model.nmeshface}.npz"
    if cache.exists():
        data = np.load(cache)
        bodies = [int(k.split("_")[1]) for k in data.files if k.startswith("v_")]
        return {b: trimesh.Trimesh(data[f"v_{b}"], data[f"f_{b}"], process=False) for b in bodies}
    meshes = _decimated_meshes(model, faces_per_body)
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp.npz")
    np.savez(tmp, **{f"v_{b}": m.vertices.astype(np.float32) for b, m in meshes.items()},
             **{f"f_{b}": m.faces.astype(np.int32) for b, m in meshes.items()})
    tmp.replace(cache)
    return meshes


def _decimated_meshes(model: mujoco.MjModel, faces_per_body: int) -> dict[int, trimesh.Trimesh]:
    parts: dict[int, list[trimesh.Trimesh]] = {}
    for g in range(model.ngeom):
        if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
            continue
        m = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
        mesh = trimesh.Trimesh(model.mesh_vert[v0:v0 + nv].copy(), model.mesh_face[f0:f0 + nf].copy(), process=False)
        transform = np.eye(4)
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        transform[:3, :3], transform[:3, 3] = rot.reshape(3, 3), model.geom_pos[g]
        mesh.apply_transform(transform)
        parts.setdefault(int(model.geom_bodyid[g]), []).append(mesh)
    out = {}
    for body, meshes in parts.items():
        mesh = trimesh.util.concatenate(meshes)
        if len(mesh.faces) > faces_per_body:
            try:
                mesh = mesh.simplify_quadric_decimation(face_count=faces_per_body)
            except (ImportError, ValueError):
                pass  # without fast_simplification the full mesh is drawn
        out[body] = mesh
    return out


class _Robots:
    """The robot and its translucent reference: one batched handle per body with two instances, placed by
    forward kinematics (one message per body and frame for both, not one per robot)."""

    def __init__(self, server: viser.ViserServer, model: mujoco.MjModel, meshes: dict[int, trimesh.Trimesh]):
        self.model, self.data = model, mujoco.MjData(model)
        self.bodies = sorted(meshes)
        colors = np.array([ROBOT_COLOR, GHOST_COLOR], dtype=np.uint8)
        self.handles = [
            server.scene.add_batched_meshes_simple(
                f"/g1/{mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)}", meshes[b].vertices.astype(np.float32),
                meshes[b].faces.astype(np.uint32), batched_wxyzs=np.tile([1.0, 0, 0, 0], (2, 1)),
                batched_positions=np.zeros((2, 3)), batched_colors=colors, batched_opacities=np.array([1.0, 0.3]),
                lod="off", cast_shadow=True, receive_shadow=True)
            for b in self.bodies]

    def _fk(self, qpos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.data.qpos[:] = qpos
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.xpos[self.bodies].copy(), self.data.xquat[self.bodies].copy()

    def show_reference(self, shown: bool) -> None:
        for handle in self.handles:
            handle.batched_opacities = np.array([1.0, 0.3 if shown else 0.0])

    def pose(self, robot_qpos: np.ndarray, ref_qpos: np.ndarray) -> None:
        if not (np.all(np.isfinite(robot_qpos)) and np.all(np.isfinite(ref_qpos))):
            return
        (p0, q0), (p1, q1) = self._fk(robot_qpos), self._fk(ref_qpos)
        for k, handle in enumerate(self.handles):
            handle.batched_positions = np.stack((p0[k], p1[k]))
            handle.batched_wxyzs = np.stack((q0[k], q1[k]))


def status_lines(snap: dict) -> list[str]:
    """The status panel's three lines (HTML): model, what runs and how, the last event."""
    e = html.escape
    label = f"<b>⚠ {e(snap['notice'])}</b>" if snap["notice"] else f"<code>{e(snap['policy']['label'])}</code>"
    model = f"Model: {label}"
    clip = f"clip {e(snap['clip'])} · t = {snap['time']:.2f} s" if snap["on_clip"] else "no clip underneath"
    recording = f" · ⏺ {snap['recording']['seconds']:.0f} s" if snap.get("recording") else ""
    run = f"{'paused' if snap['paused'] else 'running'} · mode <b>{e(snap['mode_label'])}</b> · {clip}{recording}"
    event = snap["last_event"]
    last = f"{e(event['kind'])}: {e(event['message'])}" if event else "no event yet"
    return [model, run, f"Falls: {snap['falls']} · {last}"]


def _segment_source(segment) -> str:
    """What a segment's goals come from, in a few words."""
    if segment.compose is not None:
        a, b, alpha = segment.compose
        return f"{a} → {b} (α {alpha:.2f})"
    if segment.velocity is not None:
        vx, vy, yaw = segment.velocity
        return f"velocity {vx:+.2f}, {vy:+.2f} m/s, {yaw:+.2f} rad/s"
    if segment.vr is not None:
        return "VR targets" + (" offset" if segment.vr else " on the robot")
    return f"clip {segment.clip} from {segment.clip_time:.1f} s" if segment.clip else "the clip playing"


def timeline_html(segments: list, playing: dict | None) -> str:
    """The sequence as a compact timeline: a bar of segments proportional to their durations, then one row
    each (mode, goal source, seconds, blend-in), the playing segment highlighted with its progress."""
    e = html.escape
    if not segments:
        return '<div style="font-size:0.85em">No sequence loaded (PUT /api/sequence).</div>'
    total = sum(seg.seconds for seg in segments)
    current = playing["segment"] if playing else None
    bar = "".join(
        f'<div title="{k + 1}. {e(seg.mode)}" style="flex:{seg.seconds / total:.4f};height:0.6em;margin-right:1px;'
        f'background:{"#2563eb" if k == current else "#cbd5e1"}"></div>' for k, seg in enumerate(segments))
    rows = []
    for k, seg in enumerate(segments):
        here = k == current
        clock = f"{playing['elapsed']:.1f} / " if here else ""
        style = "background:#dbeafe;font-weight:600" if here else ""
        rows.append(f'<tr data-segment="{k}" style="{style}"><td>{"▶" if here else k + 1}</td><td>{e(seg.mode)}'
                    f'<div style="font-size:0.85em;opacity:0.7">{e(_segment_source(seg))}</div></td>'
                    f'<td>{clock}{seg.seconds:.1f} s</td><td>{seg.blend_in:.1f} s</td></tr>')
    state = (f"playing segment {current + 1} of {len(segments)}" if playing and current is not None and current >= 0
             else "not playing")
    return (f'<div style="font-size:0.85em"><div style="display:flex;margin:0.2em 0">{bar}</div>'
            f'<div>{len(segments)} segments, {total:.1f} s · {state}</div>'
            '<div style="max-height:14em;overflow:auto"><table style="width:100%;border-collapse:collapse">'
            '<tr><th></th><th align="left">mode</th><th align="left">length</th><th align="left">blend-in</th></tr>'
            f'{"".join(rows)}</table></div></div>')


class StudioView:
    def __init__(self, server: viser.ViserServer, session, jobs, checkpoint_root=None,
                 faces_per_body: int = FACES_PER_BODY, lite: bool = False, recordings=None):
        self.server, self.session, self.jobs = server, session, jobs
        self.recordings = recordings  # a RecordingStore: where "Stop and keep" puts a recording
        self.checkpoint_root = checkpoint_root
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pushed: dict[str, object] = {}  # last value pushed to each control (echo guard)
        self._dragged_at: dict[str, float] = {}
        self._dragging: set[str] = set()  # gizmos held by a person right now: the camera holds still
        self._robot_xy: np.ndarray | None = None  # where the robot was at the last pose step
        self._robot_velocity = np.zeros(2)  # smoothed, for the follow camera's lead
        self._unplaced: dict[int, float] = {}  # new clients whose camera has not taken its place yet
        self._ghost_shown = True
        self._seen_event = 0
        model = build_model(PhysicsConfig(), keep_visual_geoms=True)
        meshes = body_meshes(model, faces_per_body)
        server.scene.set_up_direction("+z")
        if lite:  # software WebGL: no image-based lighting, no shadow maps
            server.scene.configure_environment_map(hdri=None)
            server.scene.configure_default_lights(enabled=True, cast_shadow=False)
            server.scene.add_light_hemisphere("/sky", sky_color=(235, 240, 255), ground_color=(120, 110, 100),
                                              intensity=1.2, position=(0.0, 0.0, 10.0))
        server.scene.add_grid("/ground", width=20.0, height=20.0, cell_size=0.5, plane="xy")
        self.robots = _Robots(server, model, meshes)
        self.gizmos = {n: server.scene.add_transform_controls(f"/vr/{n}", scale=GIZMO_SCALE, disable_rotations=True,
                                                              depth_test=False, visible=False) for n in VR_TARGETS}
        for name, gizmo in self.gizmos.items():
            gizmo.on_update(self._gizmo_moved(name))
            gizmo.on_drag_start(lambda e, n=name: self._dragging.add(n))
            gizmo.on_drag_end(lambda e, n=name: self._dragging.discard(n))
            server.scene.add_label(f"/vr/{name}/label", VR_LABELS[name], position=(0.0, 0.0, 0.06),
                                   anchor="bottom-center")
        self._build_gui()
        server.on_client_connect(self._on_connect)

    # --- helpers ----------------------------------------------------------------------------------
    @staticmethod
    def _from_person(event) -> bool:
        return event is not None and getattr(event, "client", None) is not None

    def _push(self, key: str, handle, value) -> None:
        """Set a control to a session value, only when it differs from what it shows."""
        if self._pushed.get(key) != value:
            self._pushed[key] = value
            handle.value = value

    def _call(self, fn, *args, **kwargs) -> None:
        try:
            fn(*args, **kwargs)
        except Exception as exc:  # a refused command is shown, never raised into viser
            for client in self.server.get_clients().values():
                client.add_notification("Not done", str(exc), auto_close_seconds=5.0, color="red")

    def _gizmo_moved(self, name: str):
        def moved(event) -> None:
            if not self._from_person(event):
                return
            self._dragged_at[name] = time.time()
            pos = [float(x) for x in event.target.position]
            self._call(self.session.set_vr, True, {name: pos})
        return moved

    # --- the panel --------------------------------------------------------------------------------
    def _build_gui(self) -> None:
        """The status above the tabs, one tab per panel (each built by its own ``_build_*`` method), the
        live metrics below."""
        gui = self.server.gui
        snap = self.session.snapshot()
        self.status = gui.add_html(_status_html(["", "", ""]))
        tabs = gui.add_tab_group()
        for title, build in (("Play", self._build_play_tab), ("Control", self._build_control_tab),
                             ("Goals", self._build_goals_tab), ("Blend", self._build_blend_tab),
                             ("Sequence", self._build_sequence_tab)):
            with tabs.add_tab(title):
                build(snap)
        self.latents_tab = tabs.add_tab("Latents")
        with self.latents_tab:
            self._build_latents_tab()
        with tabs.add_tab("Jobs"):
            self._build_jobs_tab()
        self._build_live_metrics()

    def _build_play_tab(self, snap: dict) -> None:
        """The clip and its clock, resets, what a fall does, the camera, recording, speed; then learning the
        clip and the model, each a folder."""
        gui, s = self.server.gui, self.session
        self.clip = gui.add_dropdown("Clip", tuple(s.library.names), initial_value=snap["clip"])
        self.clip.on_update(lambda e: self._from_person(e) and self._call(s.set_clip, self.clip.value))
        self.timeline = gui.add_slider("Time (s)", 0.0, max(snap["duration"], 0.1), 0.02, 0.0)
        self.timeline.on_update(lambda e: self._from_person(e) and self._call(s.seek, float(self.timeline.value)))
        self.play = gui.add_button("Pause" if not snap["paused"] else "Play")
        self.play.on_click(lambda e: self._call(s.set_paused, not s.snapshot()["paused"]))
        gui.add_markdown("Play a clip, scrub it, reset the robot, choose the model.")
        reset = gui.add_button("Reset onto the clip")
        reset.on_click(lambda e: self._call(s.reset))
        stand = gui.add_button("Stand here")
        stand.on_click(lambda e: self._call(s.stand))
        self.on_fall = gui.add_dropdown("After a fall", tuple(FALL_LABELS.values()),
                                        initial_value=FALL_LABELS[snap["on_fall"]])
        self.on_fall.on_update(lambda e: self._from_person(e) and self._call(
            s.set_on_fall, next(k for k, v in FALL_LABELS.items() if v == self.on_fall.value)))
        look = gui.add_button("Look at the robot")
        look.on_click(lambda e: e.client is not None and self.look_at_robot(e.client))
        self.follow = gui.add_checkbox("Camera follows the robot", True)
        self.record = gui.add_button("Start recording")
        self.record.on_click(lambda e: self._call(self._toggle_recording))
        self.speed = gui.add_slider("Speed", 0.0, 2.0, 0.05, snap["speed"])
        self.speed.on_update(lambda e: self._from_person(e) and self._call(s.set_speed, float(self.speed.value)))
        with gui.add_folder("Learn this clip", expand_by_default=False):
            self._build_learn_folder()
        with gui.add_folder("Model", expand_by_default=False):
            self._build_model_folder()

    def _build_learn_folder(self) -> None:
        """Learn a residual on the clip playing, then perform it with what was learned."""
        gui = self.server.gui
        gui.add_markdown("When the BFM cannot track this clip: learn a residual on it (a job on the "
                         "loaded BFM), then perform the clip with what it learned.")
        self.learn_iterations = gui.add_number("Iterations", 200, min=1, max=100_000, step=1)
        learn = gui.add_button("Learn it")
        learn.on_click(lambda e: self._call(self._learn_clip))
        self.learned = gui.add_dropdown("Learned policy", ("(none)",), initial_value="(none)")
        perform = gui.add_button("Perform with it")
        perform.on_click(lambda e: self._call(self._perform_clip))

    def _build_model_folder(self) -> None:
        """The checkpoint picker: load one, or unload (no model)."""
        gui, s = self.server.gui, self.session
        self.checkpoint = gui.add_dropdown("Checkpoint", ("(none)",), initial_value="(none)")
        load = gui.add_button("Load checkpoint")
        load.on_click(lambda e: self._load_checkpoint())
        unload = gui.add_button("Unload (no model)")
        unload.on_click(lambda e: self._call(s.unload_checkpoint))

    def _build_control_tab(self, snap: dict) -> None:
        """Mode presets and one toggle per mask element, grouped root / keypoints / joints."""
        gui, s = self.server.gui, self.session
        gui.add_markdown("Which goal elements the BFM sees: a mode preset, or element by element.")
        self.mode = gui.add_dropdown("Mode preset", tuple(MODES) + ("custom",), initial_value=snap["mode"])
        self.mode.on_update(lambda e: self._from_person(e) and self.mode.value != "custom"
                            and self._call(s.set_mode, self.mode.value))
        self.bits: dict[str, object] = {}
        for group, names in INTERFACE.groups().items():
            with gui.add_folder(f"Mask: {group}", expand_by_default=group == "root"):
                on = gui.add_button_group(f"{group}", ("all", "none"))
                on.on_click(lambda e, g=group: self._call(s.set_mask_bits, {g: e.target.value == "all"}))
                for name in names:
                    box = gui.add_checkbox(name.split(".", 1)[1], name in snap["mask"], hint=name)
                    box.on_update(lambda e, n=name, b=box: self._from_person(e)
                                  and self._call(s.set_mask_bits, {n: bool(b.value)}))
                    self.bits[name] = box

    def _build_goals_tab(self, snap: dict) -> None:
        """VR targets (on, snap) and the velocity command."""
        gui, s = self.server.gui, self.session
        gui.add_markdown("Live goals with no clip underneath: drag the labelled head and hand gizmos "
                         "(VR), or set a velocity command (locomotion).")
        self.vr = gui.add_checkbox("VR targets on", snap["vr"]["enabled"])
        self.vr.on_update(lambda e: self._from_person(e) and self._call(s.set_vr, bool(self.vr.value)))
        snap_btn = gui.add_button("Snap targets to the robot")
        snap_btn.on_click(lambda e: self._call(s.snap_vr))
        gui.add_markdown("**Locomotion** command")
        self.vel_on = gui.add_checkbox("Velocity command on", snap["velocity"]["enabled"])
        self.vel_on.on_update(lambda e: self._from_person(e)
                              and self._call(s.set_velocity, bool(self.vel_on.value)))
        self.vel = {}
        commands = (("vx", "vx (m/s)", 1.5), ("vy", "vy (m/s)", 1.0), ("yaw_rate", "yaw rate (rad/s)", 1.5))
        for key, label, lim in commands:
            slider = gui.add_slider(label, -lim, lim, 0.05, snap["velocity"][key])
            slider.on_update(lambda e, k=key, sl=slider: self._from_person(e)
                             and self._call(s.set_velocity, **{k: float(sl.value)}))
            self.vel[key] = slider

    def _build_blend_tab(self, snap: dict) -> None:
        """Composition of two modes (α) and modulation (λ)."""
        gui, s = self.server.gui, self.session
        gui.add_markdown("Compose two modes in the latent (α) and modulate it away from the goal-free prior (λ).")
        self.latent_note = gui.add_markdown("")
        self.blend_on = gui.add_checkbox("Compose two modes", snap["blend"]["enabled"])
        self.blend_on.on_update(lambda e: self._from_person(e)
                                and self._call(s.set_blend, bool(self.blend_on.value)))
        self.mode_a = gui.add_dropdown("Mode A", tuple(MODES), initial_value=snap["blend"]["mode_a"])
        self.mode_a.on_update(lambda e: self._from_person(e) and self._call(s.set_blend, mode_a=self.mode_a.value))
        self.mode_b = gui.add_dropdown("Mode B", tuple(MODES), initial_value=snap["blend"]["mode_b"])
        self.mode_b.on_update(lambda e: self._from_person(e) and self._call(s.set_blend, mode_b=self.mode_b.value))
        self.alpha = gui.add_slider("α (A → B)", 0.0, 1.0, 0.05, snap["blend"]["alpha"])
        self.alpha.on_update(lambda e: self._from_person(e)
                             and self._call(s.set_blend, alpha=float(self.alpha.value)))
        self.lam = gui.add_slider("λ (modulation)", 0.0, 3.0, 0.05, snap["lambda"]["value"])
        self.lam.on_update(lambda e: self._from_person(e) and self._call(s.set_lambda, float(self.lam.value)))

    def _build_sequence_tab(self, snap: dict) -> None:
        """The loaded sequence as a timeline, with play and stop."""
        gui, s = self.server.gui, self.session
        gui.add_markdown("The loaded sequence, segment by segment (PUT /api/sequence loads one): play it "
                         "from a standing start, or stop it.")
        self.sequence_view = gui.add_html(timeline_html([], None))
        self.sequence_play = gui.add_button("Play sequence")
        self.sequence_play.on_click(lambda e: self._call(s.play_sequence))
        self.sequence_stop = gui.add_button("Stop sequence")
        self.sequence_stop.on_click(lambda e: self._call(s.stop_sequence))

    def _build_latents_tab(self) -> None:
        """The latest t-SNE with the live point (drawn once there is one), and "Recompute"."""
        gui = self.server.gui
        gui.add_markdown("Where the live latent sits among the latents of known behaviours.")
        self.tsne_note = gui.add_markdown("No t-SNE yet.")
        recompute = gui.add_button("Recompute t-SNE")
        recompute.on_click(lambda e: self._call(self._submit_tsne))
        self.tsne_plot = None
        self._tsne_job = None

    def _build_jobs_tab(self) -> None:
        """Launch a job, follow one (progress, status, log), cancel it, load its result."""
        gui, s = self.server.gui, self.session
        gui.add_markdown("Train in the background (residual on the loaded BFM, proxy, imitation, t-SNE).")
        self.job_kind = gui.add_dropdown("Kind", tuple(JOB_KINDS), initial_value="residual")
        with gui.add_folder("Clips", expand_by_default=False):
            self.job_clips = {n: gui.add_checkbox(n, k == 0) for k, n in enumerate(s.library.names)}
        self.job_steps = gui.add_number("Steps / iterations", 200, min=1, max=100_000, step=1)
        launch = gui.add_button("Launch job")
        launch.on_click(lambda e: self._call(self._launch_job))
        self.job_pick = gui.add_dropdown("Job", ("(none)",), initial_value="(none)")
        self.job_bar = gui.add_progress_bar(0.0)
        self.job_status = gui.add_markdown("")
        cancel = gui.add_button("Cancel job")
        cancel.on_click(lambda e: self._job_selected() and self._call(self.jobs.cancel, self._job_selected()))
        load_job = gui.add_button("Load result into the session")
        load_job.on_click(lambda e: self._call(self._load_job))
        self.job_log = gui.add_markdown("")

    def _build_live_metrics(self) -> None:
        """Keypoint error to the reference and velocity error to the goal, over the last seconds."""
        gui = self.server.gui
        with gui.add_folder("Live metrics"):
            empty = np.zeros(1)
            self.plot = gui.add_uplot(
                (empty, empty, empty),
                ({"label": "session time (s)"}, {"label": "keypoint error (mm)", "stroke": "#e4572e", "scale": "mm"},
                 {"label": "velocity error (m/s)", "stroke": "#2e86ab", "scale": "mps"}),
                scales={"x": {"time": False}, "mm": {"auto": True}, "mps": {"auto": True}},
                axes=({}, {"scale": "mm"}, {"scale": "mps", "side": 1}), aspect=1.6)

    # --- actions that need more than one call -----------------------------------------------------
    def _job_selected(self) -> str | None:
        value = self.job_pick.value
        return None if value == "(none)" else value.split(" ", 1)[0]

    def _launch_job(self) -> None:
        clips = [n for n, box in self.job_clips.items() if box.value]
        kind = self.job_kind.value
        n = int(self.job_steps.value)
        params = {"imitation": {"clips": clips, "steps": n}, "proxy": {"clips": clips, "iterations": n},
                  "residual": {"clips": clips, "iterations": n, "bfm_checkpoint": bfm_for_jobs(
                      self.session.policy, self._checkpoints())},
                  "tsne": {"clips": clips}}[kind]
        if kind == "residual" and params["bfm_checkpoint"] is None:
            raise ValueError("residual fine-tuning needs a BFM: load one or put it under checkpoints/bfm/")
        job = self.jobs.submit(kind, params)
        self._refresh_jobs(select=job["id"])

    def _learn_clip(self) -> dict:
        """A residual job on the clip playing now, on the loaded BFM (else the one the jobs would take)."""
        clip = self.session.snapshot()["clip"]
        bfm = bfm_for_jobs(self.session.policy, self._checkpoints())
        if bfm is None:
            raise ValueError("learning a clip needs a BFM: load one or put it under checkpoints/bfm/")
        job = self.jobs.submit("residual", {"clips": [clip], "iterations": int(self.learn_iterations.value),
                                            "bfm_checkpoint": bfm})
        self._refresh_jobs(select=job["id"])
        for client in self.server.get_clients().values():
            client.add_notification("Learning", f"'{clip}': residual job {job['id']} (progress in the Jobs tab)",
                                    auto_close_seconds=5.0)
        return job

    def _perform_clip(self) -> None:
        clip = self.session.snapshot()["clip"]
        entry = next((e for e in residuals_for(self._checkpoints(), clip) if e.id == self.learned.value), None)
        if entry is None:
            raise ValueError(f"no learned policy of '{clip}' chosen (a residual job on it has to finish first)")
        self.session.perform(clip, entry.kind, entry.path)

    def _load_job(self) -> None:
        job_id = self._job_selected()
        rows = [c for c in self.jobs.checkpoints() if c["job_id"] == job_id]
        if not rows:
            raise ValueError(f"job {job_id} has registered no checkpoint (yet)")
        self.session.load_checkpoint(rows[-1]["kind"], rows[-1]["path"])

    def _toggle_recording(self) -> None:
        if self.session.snapshot()["recording"] is None:
            self.session.start_recording()
            return
        if self.recordings is None:
            raise ValueError("this view keeps no recordings (use the API or the drive page)")
        name = time.strftime("recording-%Y%m%d-%H%M%S")
        info = self.recordings.save(self.session.stop_recording(), name)
        for client in self.server.get_clients().values():
            client.add_notification("Recorded", f"{info['name']}: {info['seconds']} s (download it from the "
                                    "drive page or GET /api/recordings)", auto_close_seconds=5.0)

    def _submit_tsne(self) -> None:
        snap = self.session.snapshot()
        params = {"clips": self.session.library.names[:5]}
        if snap["policy"]["latent"]:
            params.update(checkpoint_kind=snap["policy"]["kind"], checkpoint_path=snap["policy"]["path"])
        self.jobs.submit("tsne", params)

    def _checkpoints(self) -> list:
        return scan_checkpoints(self.checkpoint_root, self.jobs.checkpoints())

    def _load_checkpoint(self) -> None:
        entry = next((e for e in self._checkpoints() if e.id == self.checkpoint.value), None)
        if entry is not None:
            self._call(self.session.load_checkpoint, entry.kind, entry.path)

    # --- refresh ----------------------------------------------------------------------------------
    def _on_connect(self, client) -> None:
        self._unplaced[client.client_id] = time.time()
        self.look_at_robot(client)

    def _place_new_cameras(self) -> None:
        for client in self.server.get_clients().values():
            since = self._unplaced.get(client.client_id)
            if since is None:
                continue
            if abs(client.camera.look_at[2] - LOOK_HEIGHT) < 0.05 or time.time() - since > PLACE_NEW_CAMERA_S:
                del self._unplaced[client.client_id]
            else:
                self.look_at_robot(client)

    def look_at_robot(self, client) -> None:
        """Camera in front of the robot and to its left, looking at its waist."""
        qpos = self.session.render_state()["robot_qpos"]
        w, x, y, z = qpos[3:7]
        yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        offset = np.array([1.9 * np.cos(yaw) - 1.3 * np.sin(yaw), 1.9 * np.sin(yaw) + 1.3 * np.cos(yaw), 0.5])
        client.camera.position = tuple(qpos[:3] + offset)
        client.camera.look_at = (float(qpos[0]), float(qpos[1]), LOOK_HEIGHT)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="viser-view", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        period, gui_every = 1.0 / POSE_HZ, max(1, int(POSE_HZ / GUI_HZ))
        k = 0
        while not self._stop.wait(period):
            try:
                self._refresh_poses()
                if k % gui_every == 0:
                    self._refresh_gui()
                if k % (gui_every * 2) == 0:
                    self._refresh_jobs()
                if k % (gui_every * 4) == 0:
                    self._refresh_latents()
            except Exception as exc:  # a drawing problem must never stop the studio
                print(f"viser view: {type(exc).__name__}: {exc}")
            k += 1

    def _refresh_poses(self) -> None:
        if not self.server.get_clients():
            return
        state = self.session.render_state()
        self._place_new_cameras()
        self._follow_robot(state["robot_qpos"], 1.0 / POSE_HZ)
        key = (state["ticks"], state["robot_qpos"][:3].tobytes(), state["vr_targets"].tobytes(),
               len(self.server.get_clients()))
        if self._pushed.get("poses") == key:
            return  # nothing moved (paused): send nothing
        self._pushed["poses"] = key
        with self.server.atomic():
            self.robots.pose(state["robot_qpos"], state["ref_qpos"])
            if state["on_clip"] != self._ghost_shown:
                self._ghost_shown = state["on_clip"]
                self.robots.show_reference(self._ghost_shown)
            for k, name in enumerate(VR_TARGETS):
                if time.time() - self._dragged_at.get(name, 0.0) > 0.5:
                    target = state["vr_targets"][k]
                    if np.linalg.norm(self.gizmos[name].position - target) > 1e-3:
                        self.gizmos[name].position = target

    def _follow_robot(self, qpos: np.ndarray, dt: float) -> None:
        """Ease every camera towards the robot (``follow_step``); still while a gizmo is held, or off; a
        reset (a jump of the robot) is caught up at once."""
        if not np.all(np.isfinite(qpos[:3])):
            return
        xy, last = qpos[:2].copy(), self._robot_xy
        self._robot_xy = xy
        jumped = last is None or np.linalg.norm(xy - last) > TELEPORT_M
        self._robot_velocity = np.zeros(2) if jumped else (
            self._robot_velocity + (1.0 - np.exp(-dt / FOLLOW_TAU_S)) * ((xy - last) / dt - self._robot_velocity))
        if not self.follow.value or self._dragging:
            return
        for client in self.server.get_clients().values():
            camera = client.camera
            step = np.inf if jumped else dt  # after a reset: all the way at once, the same angle
            position, look_at = follow_step(camera.position, camera.look_at, qpos[:3], step, self._robot_velocity)
            if np.linalg.norm(look_at - np.asarray(camera.look_at)) < 2e-3:
                continue  # settled: leave the camera to the person
            with client.atomic():
                camera.position = tuple(position)
                camera.look_at = tuple(look_at)

    def _refresh_gui(self) -> None:
        snap = self.session.snapshot()
        status = _status_html(status_lines(snap))
        if self._pushed.get("status") != status:
            self._pushed["status"] = status
            self.status.content = status
        self._push("on_fall", self.on_fall, FALL_LABELS[snap["on_fall"]])
        self._notify_events()
        self._refresh_sequence()
        self._push("clip", self.clip, snap["clip"])
        if self._pushed.get("duration") != snap["duration"]:
            self._pushed["duration"] = snap["duration"]
            self.timeline.max = max(snap["duration"], 0.1)
        self._push("timeline", self.timeline, round(min(snap["time"], snap["duration"]) / 0.02) * 0.02)
        self.play.label = "Play" if snap["paused"] else "Pause"
        rec = snap["recording"]
        self.record.label = "Start recording" if rec is None else f"Stop and keep ({rec['seconds']:.0f} s)"
        self._push("speed", self.speed, snap["speed"])
        self._push("mode", self.mode, snap["mode"])
        on = set(snap["mask"])
        for name, box in self.bits.items():
            self._push(f"bit:{name}", box, name in on)
        self._push("vr", self.vr, snap["vr"]["enabled"])
        for gizmo in self.gizmos.values():
            gizmo.visible = snap["vr"]["enabled"]
        self._push("vel_on", self.vel_on, snap["velocity"]["enabled"])
        for key, slider in self.vel.items():
            self._push(f"vel:{key}", slider, round(snap["velocity"][key], 4))
        self._push("blend_on", self.blend_on, snap["blend"]["enabled"])
        self._push("mode_a", self.mode_a, snap["blend"]["mode_a"])
        self._push("mode_b", self.mode_b, snap["blend"]["mode_b"])
        self._push("alpha", self.alpha, snap["blend"]["alpha"])
        self._push("lam", self.lam, snap["lambda"]["value"])
        self.latent_note.content = (f"*{snap['latent_note']}.*" if snap["latent_note"]
                                    else "Composition and modulation act on the BFM's latent.")
        history = self.session.read(lambda s: list(s.metrics)[-250:])
        if len(history) > 1:
            self.plot.data = (np.array([m["session_t"] for m in history]),
                              np.array([m["keypoint_error_mm"] for m in history]),
                              np.array([m["velocity_error_mps"] for m in history]))
        entries = self._checkpoints()
        ids = ("(none)",) + tuple(e.id for e in entries)
        if tuple(self.checkpoint.options) != ids:
            self.checkpoint.options = ids
        learned = ("(none)",) + tuple(e.id for e in residuals_for(entries, snap["clip"]))
        if tuple(self.learned.options) != learned:
            current = self.learned.value
            self.learned.options = learned
            newest = learned[min(1, len(learned) - 1)]
            self.learned.value = current if current in learned[1:] else newest

    def _refresh_sequence(self) -> None:
        segments, playing = self.session.read(
            lambda s: (list(s.sequence), None if s.sequence_run is None else s.sequence_run.state()))
        content = timeline_html(segments, playing)
        if self._pushed.get("sequence") != content:
            self._pushed["sequence"] = content
            self.sequence_view.content = content

    def _notify_events(self) -> None:
        """Unstable physics, errors and model changes as pop-ups (falls are on the status line)."""
        fresh = self.session.read(lambda s: [e for e in s.events if e["time"] > self._seen_event])
        if fresh:
            self._seen_event = fresh[-1]["time"]
            shown = [e for e in fresh if e["kind"] in ("unstable", "error", "checkpoint")][-1:]
            for e in shown:
                for client in self.server.get_clients().values():
                    client.add_notification(e["kind"].capitalize(), e["message"], auto_close_seconds=3.0,
                                            color="red" if e["kind"] in ("unstable", "error") else "blue")

    def _refresh_jobs(self, select: str | None = None) -> None:
        jobs = self.jobs.list()[:20]
        labels = ("(none)",) + tuple(f"{j['id']} {j['kind']} {j['status']}" for j in jobs)
        if tuple(self.job_pick.options) != labels:
            current = self._job_selected()
            self.job_pick.options = labels
            want = select or current
            match = next((label for label in labels if want and label.startswith(want)), None)
            self.job_pick.value = match or (labels[1] if len(labels) > 1 else "(none)")
        job_id = self._job_selected()
        if job_id is None:
            return
        job = self.jobs.get(job_id)
        self.job_bar.value = 100.0 * job["progress"]
        self.job_status.content = f"**{job['status']}** · {job['message']}"
        tail = self.jobs.logs(job_id, 10)
        self.job_log.content = f"```\n{tail}\n```" if tail else ""

    def _refresh_latents(self) -> None:
        view = latents.live_view(self.jobs, self.session)
        if not view["available"] or not self.server.get_clients():
            return
        key = (view["job"], tuple(view["live"] or ()))
        if self._pushed.get("tsne") == key:
            return
        self._pushed["tsne"] = key
        self.tsne_note.content = f"t-SNE of {view['message']} (job {view['job']})."
        import plotly.graph_objects as go

        points = np.array(view["points"])
        labels = np.array(view["labels"])
        fig = go.Figure()
        for c, name in enumerate(view["clips"]):
            sel = labels == c
            fig.add_trace(go.Scattergl(x=points[sel, 0], y=points[sel, 1], mode="markers", name=name[:24],
                                       marker={"size": 4}))
        if view["live"] is not None:
            fig.add_trace(go.Scatter(x=[view["live"][0]], y=[view["live"][1]], mode="markers", name="live",
                                     marker={"size": 14, "symbol": "x", "color": "black"}))
        fig.update_layout(margin={"l": 0, "r": 0, "t": 0, "b": 0}, showlegend=True,
                          legend={"font": {"size": 8}}, xaxis={"visible": False}, yaxis={"visible": False})
        if self.tsne_plot is None:
            with self.latents_tab:
                self.tsne_plot = self.server.gui.add_plotly(fig, aspect=1.0)
        else:
            self.tsne_plot.figure = fig
