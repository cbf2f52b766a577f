"""`bfm retarget ...`: human motion capture to the G1 (docs/retargeting.md)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import tyro
from tyro.conf import Positional


def bvh(
    input: Positional[Annotated[Path, tyro.conf.arg(metavar="INPUT.bvh")]],
    output: Positional[Annotated[Path, tyro.conf.arg(metavar="OUTPUT.npz")]],
    skeleton: str = "auto",
    units: Literal["auto", "m", "cm", "mm", "inch"] = "auto",
    up: Literal["y", "z"] = "y",
    name: str | None = None,
    start: int = 0,
    stop: int | None = None,
    iterations: int = 25,
    report: Path | None = None,
    quiet: bool = False,
) -> int:
    """Retarget a human BVH capture to the G1 and write a clip in the project's format.

    Prints the report: matched-link error, joint-limit violations, foot penetration and skating, jerk.

    Args:
        input: The BVH file.
        output: The clip to write (.npz, the project's format).
        skeleton: Mapping table: auto (by the file's joint names), a table's name (lafan1), or a .json map.
        units: The file's length units; auto guesses m, cm or mm from the skeleton's size.
        up: The file's up axis (BVH's usual is y).
        name: The clip's name (default: the file's stem).
        start: First frame to use.
        stop: One past the last frame to use (default: the end).
        iterations: Stage 2 Levenberg-Marquardt iterations at most.
        report: Also write the report here as JSON.
        quiet: No progress bar.
    """
    from bfm.retarget import RetargetConfig, retarget_bvh

    if not input.exists():
        raise FileNotFoundError(f"no such BVH file: {input}")
    config = RetargetConfig(skeleton=skeleton, units=units, up=up, name=name or input.stem, start=start, stop=stop,
                            iterations=iterations, progress=not quiet)
    clip, result = retarget_bvh(input, config)
    clip.save(output)
    print(result.summary())
    print(f"wrote {output}: {clip.num_frames} frames at {clip.fps:g} fps")
    if report is not None:
        report.parent.mkdir(parents=True, exist_ok=True)
        report.write_text(json.dumps(result.to_dict(), indent=2))
        print(f"wrote {report}")
    return 0


def human(force: bool = False, quiet: bool = False) -> int:
    """Retarget the fetched human captures into the cache: the unseen-human-motion evaluation set.

    Args:
        force: Retarget again even when a current clip is cached.
        quiet: No progress bars or reports.
    """
    from bfm.retarget.human_set import human_clip_paths

    for path in human_clip_paths(force=force, progress=not quiet):
        print(path)
    return 0
