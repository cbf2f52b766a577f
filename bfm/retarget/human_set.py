"""The unseen-human-motion set: the fetched human captures, retargeted to the G1 once and cached.

No training split includes these clips (they live outside ``motions/g1``, which the splits read), so
evaluation can use them as motion no model has seen. Each clip has its report beside it as JSON; a clip
made by an older version of the retargeter is made again.
"""

from __future__ import annotations

import json
from pathlib import Path

from bfm.retarget.pipeline import RetargetConfig, retarget_bvh

# Bump when the retargeter's output changes, so cached clips are remade.
RETARGET_VERSION = 2


def _report_path(clip_path: Path) -> Path:
    return clip_path.with_suffix(".report.json")


def is_current(clip_path: Path) -> bool:
    report = _report_path(clip_path)
    if not (clip_path.exists() and report.exists()):
        return False
    try:
        return json.loads(report.read_text()).get("retarget_version") == RETARGET_VERSION
    except json.JSONDecodeError:
        return False


def human_clip_paths(force: bool = False, progress: bool = False, config: RetargetConfig | None = None,
                     kinematics=None) -> list[Path]:
    """Paths of the retargeted human clips (``<cache>/motions/human/*.npz``), retargeting any missing."""
    from bfm.assets import asset_paths, fetch_human_bvh

    sources = fetch_human_bvh(progress=progress)
    out_dir = asset_paths().human_motion_dir
    out = []
    for source in sources:
        target = out_dir / f"{source.stem}.npz"
        if force or not is_current(target):
            cfg = config or RetargetConfig(progress=progress)
            clip, report = retarget_bvh(source, cfg, kinematics)
            clip.save(target)
            record = {"retarget_version": RETARGET_VERSION, "source": source.name, **report.to_dict()}
            _report_path(target).write_text(json.dumps(record, indent=2))
            if progress:
                print(report.summary())
        out.append(target)
    return out
