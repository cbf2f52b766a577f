"""The clips the BFM is distilled on: the split's, and the takes built from them (standing still, turns on the
spot, reaches from standing, entries from standing, retimed, strided, mirrored, reversed and restyled takes)
with each added take's share of episode starts, and the command tracks that command worlds are given
(``BFMTrainConfig`` says which and how many)."""

from __future__ import annotations

import math

import torch

from bfm.foundation.config import BFMTrainConfig
from bfm.goals import command_track
from bfm.motion.clip import (
    RETIMED_MARK,
    REVERSED_MARK,
    STANDING_NAME,
    STRIDED_MARK,
    TURNING_MARK,
    ClipError,
    reaching_clip,
    standing_clip,
    turning_clip,
)
from bfm.motion.library import MotionLibrary, load_splits
from bfm.motion.mirror import MIRROR_SUFFIX, mirror_clip
from bfm.motion.styles import STYLED_MARK, style_variants
from bfm.motion.transitions import ENTRY_HOLD_S, ENTRY_SUFFIX, HOLD_MARK, entry_hold, standing_start

STANDING_SECONDS = 20.0  # the standing clip's length: one whole episode (EnvConfig.max_episode_s)


def category_names(category: str, split: MotionLibrary) -> set[str]:
    """The clip names of a category of motions/splits.json ("all": every clip of the split; "a+b": the
    clips of both)."""
    if category == "all":
        return set(split.names)
    categories = load_splits()["categories"]
    names: set[str] = set()
    for part in category.split("+"):
        if part not in categories:
            raise ValueError(f"unknown clip category '{part}'; motions/splits.json has {sorted(categories)} "
                             "(or 'all')")
        names |= set(categories[part])
    return names


def command_tracks(library: MotionLibrary, split: MotionLibrary, category: str, window_s: float,
                   entry_step_s: float = 0.0, hold_s: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Every clip's command track (``bfm.goals.command_track``), packed in the library's frame order
    (clip c's frames from ``library.start[c]``), and (clips,) whether a clip gives commands: the clips of
    ``category`` (motions/splits.json, "a+b" for several, or "all"), their entries, retimed, strided and
    mirrored takes, the standing clip and the turns on the spot. An entry from standing says, from 0.5 s
    before its blend (at once for the usual hold) until ``entry_step_s`` later, what its track says then: one
    command, as a user gives it to a standing robot. With ``hold_s`` the track is held
    for ``hold_s`` at a time at its value in the middle of each span, a command as steady as a user's."""
    steady_names = category_names(category, split)
    steady = [c.name == STANDING_NAME or c.name.startswith(TURNING_MARK) or take_base_name(c.name) in steady_names
              for c in library.clips]
    tracks = []
    for clip in library.clips:
        track = command_track(clip, window_s)
        if entry_step_s > 0 and clip.name.endswith(ENTRY_SUFFIX):
            # from ENTRY_HOLD_S before the blend on (at once in an entry of the usual hold); before that, a
            # longer-held entry's command is its own track's, standing: told to go after standing a while
            start = int(round((entry_hold(clip.name) - ENTRY_HOLD_S) * clip.fps))
            step = min(start + int(round(entry_step_s * clip.fps)), len(track) - 1)
            track[start:step] = track[step]
        if hold_s > 0:
            span = max(int(round(hold_s * clip.fps)), 1)
            frames = torch.arange(len(track))
            track = track[((frames // span) * span + span // 2).clamp(max=len(track) - 1)]
        tracks.append(track)
    return torch.cat(tracks), torch.tensor(steady, dtype=torch.bool)


def take_base_name(name: str) -> str:
    """The fetched clip a take was made from: ``name`` less its entry, hold, retiming, stride, mirror, reversal
    and style marks."""
    base = name.removesuffix(ENTRY_SUFFIX).split(HOLD_MARK)[0].removesuffix(REVERSED_MARK).split(STYLED_MARK)[0]
    return base.split(RETIMED_MARK)[0].split(STRIDED_MARK)[0].removesuffix(MIRROR_SUFFIX)


def added_clips(config: BFMTrainConfig, split: MotionLibrary) -> tuple[list, torch.Tensor]:
    """The clips appended to the split's (standing still; turns on the spot; reaches; the chosen category entered from
    standing at each hold; the named clips played faster and slower; the named walks with shorter strides,
    and their entries; the named clips mirrored, and played backwards; style variants of a category) and each
    one's share of episode starts."""
    added_shares = (config.standing_share, config.standing_start_share, config.retimed_share,
                    config.strided_share, config.mirrored_share, config.turning_share, config.reaching_share,
                    config.reversed_share, config.styled_share)
    if not all(0.0 <= share < 1.0 for share in added_shares):
        raise ValueError("standing_share, standing_start_share, retimed_share, strided_share, mirrored_share, "
                         "turning_share, reaching_share, reversed_share and styled_share must be in [0, 1)")
    if sum(added_shares) >= 1.0:
        raise ValueError("standing_share + standing_start_share + retimed_share + strided_share + mirrored_share + "
                         "turning_share + reaching_share + reversed_share + styled_share must leave a share for the "
                         "split's clips")
    clips, shares = [], []
    if config.standing_share > 0:
        clips.append(standing_clip(STANDING_SECONDS))
        shares.append(config.standing_share)
    if config.turning_share > 0 and config.turning_rates:
        clips += [turning_clip(rate, STANDING_SECONDS) for rate in config.turning_rates]
        shares += [config.turning_share / len(config.turning_rates)] * len(config.turning_rates)
    reaches = reaching_clips(config)
    clips += reaches
    shares += [config.reaching_share / len(reaches)] * len(reaches) if reaches else []
    category = config.standing_start_category
    if config.standing_start_share > 0 and category:
        names = category_names(category, split)
        entered = [standing_start(c, hold_s=hold, after_s=config.entry_after_s)
                   for c in split.clips if c.name in names for hold in config.entry_holds_s]
        clips += entered
        shares += [config.standing_start_share / len(entered)] * len(entered) if entered else []
    for takes, share in ((retimed_clips(config, split), config.retimed_share),
                         (strided_clips(config, split), config.strided_share),
                         (mirrored_clips(config, split), config.mirrored_share),
                         (reversed_clips(config, split), config.reversed_share),
                         (styled_clips(config, split), config.styled_share)):
        clips += takes
        shares += [share / len(takes)] * len(takes) if takes else []
    return clips, torch.tensor(shares, dtype=torch.float32)


def _named_clips(names: tuple[str, ...], field: str, split: MotionLibrary) -> list:
    """The split's clips named in the config field ``field``. A fetched clip of another split is left out
    (the defaults name train clips); a name no clip has is an error."""
    names = [name for name in names if name]
    splits = load_splits()
    known = set(split.names) | set(splits["test"]) | {n for clips in splits["categories"].values() for n in clips}
    unknown = sorted(set(names) - known)
    if unknown:
        raise ValueError(f"unknown clip(s) {unknown} in {field}; the split has {split.names}")
    return [c for c in split.clips if c.name in names]


def retimed_clips(config: BFMTrainConfig, split: MotionLibrary) -> list:
    """The ``retimed_clips`` of the split, played at each of ``retime_factors``."""
    if config.retimed_share <= 0 or not config.retime_factors:
        return []
    bad = [f for f in config.retime_factors if not (f > 0 and math.isfinite(f))]
    if bad:
        raise ValueError(f"retime_factors must be positive numbers, got {list(config.retime_factors)}")
    return [c.retimed(f) for c in _named_clips(config.retimed_clips, "retimed_clips", split)
            for f in config.retime_factors]


def reaching_clips(config: BFMTrainConfig) -> list:
    """The ``reaching_clips``: each "<pose>_<side>" a reach from standing (``bfm.motion.clip.reaching_clip``)."""
    if config.reaching_share <= 0:
        return []
    clips = []
    for name in config.reaching_clips:
        pose, _, side = name.rpartition("_")
        try:
            clips.append(reaching_clip(pose, side, STANDING_SECONDS / 2))
        except ClipError as error:
            raise ValueError(f"reaching_clips: {name!r} is not <pose>_<side> ({error})") from None
    return clips


def mirrored_clips(config: BFMTrainConfig, split: MotionLibrary) -> list:
    """The left-right mirrors of the ``mirrored_clips`` of the split."""
    if config.mirrored_share <= 0:
        return []
    return [mirror_clip(c) for c in _named_clips(config.mirrored_clips, "mirrored_clips", split)]


def reversed_clips(config: BFMTrainConfig, split: MotionLibrary) -> list:
    """The ``reversed_clips`` of the split played backwards in time."""
    if config.reversed_share <= 0:
        return []
    return [c.reversed() for c in _named_clips(config.reversed_clips, "reversed_clips", split)]


def styled_clips(config: BFMTrainConfig, split: MotionLibrary) -> list:
    """``styles_per_clip`` style variants (``bfm.motion.styles``) of each clip of ``styled_category``, and with
    ``styles_mirrored`` their mirrors."""
    if config.styled_share <= 0 or not config.styled_category:
        return []
    if config.styles_per_clip < 1:
        raise ValueError(f"styles_per_clip must be >= 1 where styled_share > 0, got {config.styles_per_clip}")
    names = category_names(config.styled_category, split)
    variants = [v for c in split.clips if c.name in names
                for v in style_variants(c, config.styles_per_clip, leg_bend=tuple(config.style_leg_bend),
                                        retime=tuple(config.style_retime))]
    return variants + [mirror_clip(v) for v in variants] if config.styles_mirrored else variants


def strided_clips(config: BFMTrainConfig, split: MotionLibrary) -> list:
    """The ``strided_clips`` of the split with strides at each of ``stride_factors`` (and the
    ``slow_strided_clips`` at ``slow_stride_factor``), each take followed by its entry from standing."""
    if config.strided_share <= 0 or not config.stride_factors:
        return []
    bad = [f for f in config.stride_factors if not (0 < f <= 1 and math.isfinite(f))]
    if bad:
        raise ValueError(f"stride_factors must be in (0, 1], got {list(config.stride_factors)}")
    takes = [c.strided(f) for c in _named_clips(config.strided_clips, "strided_clips", split)
             for f in config.stride_factors]
    if config.slow_strided_clips and not (0 < config.slow_stride_factor <= 1):
        raise ValueError(f"slow_stride_factor must be in (0, 1], got {config.slow_stride_factor}")
    takes += [c.strided(config.slow_stride_factor)
              for c in _named_clips(config.slow_strided_clips, "slow_strided_clips", split)]
    return [clip for take in takes for clip in (take, standing_start(take, after_s=config.entry_after_s))]
