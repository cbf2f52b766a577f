"""The session playing a sequence (``studio.sequence``): load one, play it from a standing start, stop it,
and before each tick's decision start the segment that is due and say what to blend from.

``SequencePlayback`` is part of ``Session``: its methods act on the session's state under its lock, like
the session's other commands, and each change is announced by ``_changed`` so the next tick uses it.
"""

from __future__ import annotations

import torch

from bfm.robot import G1
from studio import control
from studio.control import Controls
from studio.sequence import Segment, SequenceRun, check_sequence
from studio.session_errors import ConflictError, SessionError

VR_BODIES = G1.tracked_index(G1.vr_bodies)


class SequencePlayback:
    sequence: list[Segment]  # the loaded sequence
    sequence_run: SequenceRun | None  # where a playing one is (None: not playing)

    def set_sequence(self, segments: list[Segment]) -> None:
        with self.lock:
            if self.sequence_run is not None:
                raise ConflictError("a sequence is playing: stop it first")
            try:
                check_sequence(segments, self.library.names)  # an unknown clip: KeyError, a 404
            except ValueError as exc:
                raise SessionError(str(exc)) from None
            self.sequence = list(segments)
            self._changed()

    def play_sequence(self, standing: bool = True) -> None:
        """Play the sequence from the next tick, from the standing pose where the robot is by default."""
        with self.lock:
            if not self.sequence:
                raise ConflictError("no sequence to play: PUT one first")
            if standing:
                self._stand("sequence", "standing for the sequence")
            self.sequence_run = SequenceRun(self.sequence)
            self._event("sequence", f"playing {len(self.sequence)} segments")
            self._changed()

    def stop_sequence(self) -> None:
        with self.lock:
            if self.sequence_run is not None:
                self._event("sequence", f"stopped in segment {self.sequence_run.index + 1}")
            self.sequence_run = None
            self._changed()

    def _advance_sequence(self) -> tuple[Controls, float] | None:
        """Before a tick's decision: start the next segment when it is due; what to blend from."""
        run = self.sequence_run
        if run.due(self.dt):
            run.previous, run.index, run.elapsed = self.controls.copy(), run.index + 1, 0.0
            if run.finished:
                self.sequence_run = None
                self._event("sequence", "the sequence ended")
                return None
            self._start_segment(run.segments[run.index])
        return None if run.previous is None else (run.previous, run.weight())

    def _start_segment(self, segment: Segment) -> None:
        robot = self.env.robot
        on_robot = control.vr_targets_on_robot(robot.body_pos[0, VR_BODIES].double().numpy(),
                                               robot.root_quat[0].double().numpy())
        self.controls = segment.controls(self.controls, on_robot, control.heading_rotation(robot.root_quat[0]))
        if segment.clip is not None:
            self.clip_id = self.library.clip_index(segment.clip)
            self.env.move_reference(torch.tensor([self.clip_id]), torch.tensor([segment.clip_time]))
        self._changed()
