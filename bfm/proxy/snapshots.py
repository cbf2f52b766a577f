"""Proxy snapshots scored side by side on the acceptance clips (the locomotion and turning clips of
motions/splits.json) over many seeds of randomised worlds: the protocol the shipped snapshots are chosen by.

One seed of four worlds per clip moves by about a clip between neighbouring snapshots, and by more between
seeds of one snapshot, so a choice needs many seeds: the default is twenty, because two sets of ten seeds
gave one snapshot means 0.37 apart. With several checkpoints, each one after the first is also compared with
the first, seed by seed on the same worlds: the mean difference and its standard error. Each cell is one
``bfm eval proxy CKPT --split train --randomize on --repeats R --seed S``: the acceptance clips tracked,
where a clip tracked in 3 of 4 worlds counts 0.75.

With an output folder, each evaluation is written as NAME_sSEED.json (``bfm eval proxy --output``'s format,
without its per-category summary, plus the worlds per clip), and an existing file is read instead of
evaluated again, so an interrupted scoring resumes; a file of another repeat count is refused. NAME is the
checkpoint's file stem, prefixed with its run folder's name for a run's checkpoints
(``RUN/checkpoints/[best/]FILE.pt``).
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path

from bfm.evaluation import evaluate, make_eval_env
from bfm.motion.library import MotionLibrary
from bfm.proxy.policy import ProxyPolicy

DEFAULT_SEEDS = (11, 23, 37, 53, 71, 101, 103, 107, 109, 113, 127, 131, 137, 139, 149, 151, 157, 163, 167, 173)


def snapshot_name(checkpoint: Path) -> str:
    folder = checkpoint.resolve().parent
    if folder.name == "best":
        folder = folder.parent
    return f"{folder.parent.name}_{checkpoint.stem}" if folder.name == "checkpoints" else checkpoint.stem


def score(clips: list[dict], accepted: set[str]) -> float:
    return sum(c["success"] for c in clips if c["clip"] in accepted)


def paired_difference(scores: dict[int, float], baseline: dict[int, float]) -> tuple[float, float]:
    """Mean and standard error of scores - baseline over the seeds both were scored on. The worlds of a
    seed are the same for every checkpoint, so the pairing removes the seed-to-seed spread."""
    differences = [scores[s] - baseline[s] for s in scores if s in baseline]
    if not differences:
        raise ValueError("no seed in common")
    if len(differences) == 1:
        return differences[0], float("nan")
    return statistics.fmean(differences), statistics.stdev(differences) / len(differences) ** 0.5


def seed_scores(checkpoint: Path, library: MotionLibrary, accepted: set[str], seeds: tuple[int, ...], repeats: int,
                output_dir: Path | None) -> tuple[dict[int, float], dict[str, int]]:
    """One checkpoint's score per seed, and the worlds each acceptance clip lost over all seeds."""
    name = snapshot_name(checkpoint)
    policy = None
    per_seed, lost = {}, {clip: 0 for clip in sorted(accepted)}
    for seed in seeds:
        path = output_dir / f"{name}_s{seed}.json" if output_dir is not None else None
        if path is not None and path.exists():
            saved = json.loads(path.read_text())
            if saved.get("repeats", repeats) != repeats:  # files of `bfm eval proxy --output` do not record it
                raise ValueError(f"{path} holds {saved['repeats']} worlds per clip, not --repeats {repeats}")
            clips = saved["on"]["clips"]
        else:
            if policy is None:
                policy = ProxyPolicy.load(checkpoint)
            env = make_eval_env(library, policy.config.env, randomize=True, repeats=repeats, seed=seed)
            on = evaluate(policy, env, repeats=repeats).to_dict()
            env.close()
            clips = on["clips"]
            if path is not None:
                path.write_text(json.dumps({"on": on, "repeats": repeats}, indent=2))
        per_seed[seed] = score(clips, accepted)
        for c in clips:
            if c["clip"] in accepted:
                lost[c["clip"]] += round(repeats * (1.0 - c["success"]))
    return per_seed, lost


def score_snapshots(checkpoints: list[Path], library: MotionLibrary, accepted: set[str],
                    seeds: tuple[int, ...] = DEFAULT_SEEDS, repeats: int = 4, output_dir: Path | None = None) -> dict:
    """Each checkpoint's scores (per seed, mean, worlds lost per clip, and after the first its paired
    difference to the first), printed as they come."""
    if output_dir is not None:
        output_dir.mkdir(parents=True, exist_ok=True)
    table: dict[str, dict] = {}
    for checkpoint in checkpoints:
        name = snapshot_name(checkpoint)
        per_seed, lost = seed_scores(checkpoint, library, accepted, seeds, repeats, output_dir)
        mean = sum(per_seed.values()) / len(per_seed)
        table[name] = {"seeds": per_seed, "mean": mean, "worlds_lost": lost}
        cells = " ".join(f"{s}={v:g}" for s, v in per_seed.items())
        print(f"{name}: {mean:.3f} of {len(accepted)} over {len(per_seed)} seeds | {cells}", flush=True)
        worst = {clip: n for clip, n in sorted(lost.items(), key=lambda kv: -kv[1]) if n}
        print(f"  worlds lost of {repeats * len(per_seed)} per clip: {worst or 'none'}", flush=True)
        first = next(iter(table))
        if name != first:
            difference, error = paired_difference(per_seed, table[first]["seeds"])
            table[name]["against_first"] = {"difference": difference, "standard_error": error}
            print(f"  against {first}, seed by seed: {difference:+.3f} +- {error:.3f}", flush=True)
    return table
