"""Make the example performance under motions/examples/: a sequence of velocity commands and VR targets only
(no clip is tracked, so the motion is the project's own data), played by the BFM in the studio's session
from a standing start, recorded at 50 fps and written as the project's npz (with the goals, masks and
latents that drove it), BVH on the G1's skeleton and CSV.

    python scripts/record_example.py [--sequence motions/examples/stand_turn_walk_reach.json]
        [--checkpoint checkpoints/bfm/bfm.pt] [--output motions/examples]

The sequence file is what `PUT /api/sequence` takes (and `GET /api/sequence` gives back), so the same
performance plays in the running studio. Nothing is written when the robot falls during it.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import tyro

from studio.recording import bvh_bytes, csv_bytes
from studio.routes.sequence import SequenceRequest
from studio.session import Session, SessionConfig


def main(sequence: Path = Path("motions/examples/stand_turn_walk_reach.json"),
         checkpoint: Path = Path("checkpoints/bfm/bfm.pt"), output: Path = Path("motions/examples")) -> int:
    request = SequenceRequest.model_validate(json.loads(sequence.read_text()))
    if any(segment.clip for segment in request.segments):
        raise SystemExit("the example is driven by commands and targets only: a segment names a clip")
    # on_fall "pause": a fall stops the performance where it happened, and is counted
    session = Session(SessionConfig(clips=("walk_forward_loop_002__A022",), on_fall="pause", realtime=False))
    session.load_checkpoint("bfm", str(checkpoint))
    session.set_paused(True)
    session.set_sequence([segment.segment() for segment in request.segments])
    session.play_sequence(standing=True)
    session.start_recording()
    seconds = sum(segment.seconds for segment in request.segments)
    for _ in range(int(round(seconds / session.dt)) + 2):
        session.step(1)
        if session.sequence_run is None:
            break
    recorder = session.stop_recording()
    if session.falls:
        raise SystemExit(f"the robot fell {session.falls} time(s) during the sequence: nothing written")
    name = sequence.stem
    clip, controls = recorder.to_clip(name)
    output.mkdir(parents=True, exist_ok=True)
    npz = output / f"{name}.npz"
    clip.save(npz)
    with np.load(npz) as data:
        arrays = dict(data)
    np.savez_compressed(npz, **arrays, **controls)
    (output / f"{name}.bvh").write_bytes(bvh_bytes(clip))
    (output / f"{name}.csv").write_bytes(csv_bytes(clip))
    travelled = np.linalg.norm(clip.root_pos[-1, :2] - clip.root_pos[0, :2])
    print(f"wrote {npz}, {name}.bvh, {name}.csv: {clip.num_frames} frames ({clip.duration:.1f} s), "
          f"{travelled:.2f} m from the start, no fall")
    return 0


if __name__ == "__main__":
    raise SystemExit(tyro.cli(main))
