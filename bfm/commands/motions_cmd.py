"""`bfm motions ...`"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from tyro.conf import Positional

from bfm.motion.clip import ClipError, MotionClip, import_mjlab_clip, load_clip
from bfm.motion.export import export_mjlab_clip
from bfm.motion.library import load_splits


def resolve_clip(clip: str) -> Path:
    """A clip given by file path, or by name among the fetched clips."""
    path = Path(clip)
    if path.suffix == ".npz" and path.exists():
        return path
    from bfm.assets import require_assets

    candidate = require_assets().motion_dir / f"{clip}.npz"
    if not candidate.exists():
        names = sorted(p.stem for p in require_assets().motion_dir.glob("*.npz"))
        raise ClipError(f"no clip named '{clip}' (and no such .npz file); fetched clips: {', '.join(names)}")
    return candidate


def clip_summary(clip: MotionClip) -> dict[str, float]:
    planar = np.linalg.norm(clip.root_lin_vel[:, :2], axis=1)
    return {
        "frames": clip.num_frames, "fps": clip.fps, "duration_s": clip.duration,
        "mean_speed_mps": float(planar.mean()), "max_speed_mps": float(planar.max()),
        "mean_abs_yaw_rate": float(np.abs(clip.root_ang_vel[:, 2]).mean()),
        "root_height_min": float(clip.root_pos[:, 2].min()), "root_height_max": float(clip.root_pos[:, 2].max()),
        "distance_m": float(np.linalg.norm(clip.root_pos[-1, :2] - clip.root_pos[0, :2])),
    }


def _split_of(name: str) -> tuple[str, str]:
    splits = load_splits()
    split = "test" if name in splits["test"] else "train"
    category = next((c for c, names in splits["categories"].items() if name in names), "-")
    return split, category


def list_clips() -> int:
    """List the fetched clips with split, category, duration and speed."""
    from bfm.assets import require_assets

    files = sorted(require_assets().motion_dir.glob("*.npz"))
    print(f"{'clip':40s} {'split':5s} {'category':10s} {'dur s':>6s} {'fps':>4s} {'speed':>6s}")
    total = 0.0
    for path in files:
        clip = load_clip(path)
        s = clip_summary(clip)
        split, category = _split_of(clip.name)
        total += s["duration_s"]
        print(f"{clip.name:40s} {split:5s} {category:10s} {s['duration_s']:6.1f} {s['fps']:4.0f} "
              f"{s['mean_speed_mps']:6.2f}")
    print(f"{len(files)} clips, {total:.1f} s")
    return 0


def show(clip: Positional[str]) -> int:
    """Show one clip: duration, fps, speeds, heights.

    Args:
        clip: A fetched clip's name or a path to a clip file.
    """
    loaded = load_clip(resolve_clip(clip))
    split, category = _split_of(loaded.name)
    print(f"clip: {loaded.name}  (split {split}, category {category})")
    print(f"source: {loaded.source}")
    for key, value in clip_summary(loaded).items():
        print(f"  {key:18s} {value:.3f}" if isinstance(value, float) else f"  {key:18s} {value}")
    return 0


def import_clip(source: Positional[Path], output: Positional[Path], layout: Literal["mjlab", "bfm"] = "mjlab",
                name: str | None = None) -> int:
    """Convert a clip file into the project's format (validating it).

    Args:
        source: Input npz.
        output: Output npz in the project's clip format.
        layout: Layout of the input: mjlab / BeyondMimic (body_*_w keys) or the project's own.
        name: Clip name (default: the file's stem).
    """
    clip = import_mjlab_clip(source, name=name) if layout == "mjlab" else load_clip(source)
    clip.save(output)
    print(f"wrote {output}: {clip.num_frames} frames at {clip.fps} fps")
    return 0


def export_clip(clip: Positional[str], output: Positional[Path]) -> int:
    """Export a clip to the mjlab / BeyondMimic layout (bodies by forward kinematics).

    Args:
        clip: A fetched clip's name or a path to a clip file.
        output: Output npz.
    """
    loaded = load_clip(resolve_clip(clip))
    export_mjlab_clip(loaded, output)
    print(f"wrote {output}")
    return 0
