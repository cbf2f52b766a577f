"""Score proxy snapshots on the acceptance clips (the locomotion and turning clips of motions/splits.json)
over many seeds of randomised worlds, side by side: the protocol the shipped snapshots are chosen by.

One seed of four worlds per clip moves by about a clip between neighbouring snapshots, and by more between
seeds of one snapshot (the proxy card, sessions 13-14), so a choice needs many seeds: the default is twenty,
because two sets of ten seeds gave one snapshot means 0.37 apart (session 16). With several checkpoints,
each one after the first is also compared with the first, seed by seed on the same worlds: the mean
difference and its standard error. Each cell is one
``bfm eval proxy CKPT --split train --randomize on --repeats R --seed S``: the acceptance clips tracked, out
of 13, where a clip tracked in 3 of 4 worlds counts 0.75.

    python scripts/score_snapshots.py RUN/checkpoints/best/it023300_score11.25.pt checkpoints/proxy/proxy.pt \\
        --seeds 11 23 37 53 71 --output-dir /tmp/scores

With --output-dir, each evaluation is written as NAME_sSEED.json (the CLI's --output format, without its
per-category summary, plus the worlds per clip), and an existing file is read instead of evaluated again, so
an interrupted scoring resumes; a file of another --repeats is refused. NAME is the checkpoint's file stem,
prefixed with its run folder's name for a run's checkpoints (``RUN/checkpoints/[best/]FILE.pt``).
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import torch

from bfm.evaluation import evaluate, make_eval_env
from bfm.motion.library import MotionLibrary, acceptance_clips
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


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoints", type=Path, nargs="+", help="proxy policy files or training checkpoints")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(DEFAULT_SEEDS))
    parser.add_argument("--repeats", type=int, default=4, help="randomised worlds per clip and seed")
    parser.add_argument("--motion-dir", type=Path, default=None, help="clips from this folder instead of the training split")
    parser.add_argument("--output-dir", type=Path, default=None, help="write (and reuse) one JSON per checkpoint and seed")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error("--repeats must be at least 1")
    missing = [str(c) for c in args.checkpoints if not c.is_file()]
    if missing:
        parser.error(f"no such checkpoint: {', '.join(missing)}")
    torch.set_num_threads(1)  # one world per clip and repeat: tiny matmuls, and the physics pool owns the cores

    library = MotionLibrary.from_split("train", args.motion_dir)
    accepted = acceptance_clips() & set(library.names)
    if not accepted:
        raise SystemExit("none of the acceptance clips of motions/splits.json is in this library")
    if args.output_dir is not None:
        args.output_dir.mkdir(parents=True, exist_ok=True)
    table = {}
    for checkpoint in args.checkpoints:
        name = snapshot_name(checkpoint)
        policy = None
        per_seed, lost = {}, {clip: 0 for clip in sorted(accepted)}
        for seed in args.seeds:
            path = args.output_dir / f"{name}_s{seed}.json" if args.output_dir is not None else None
            if path is not None and path.exists():
                saved = json.loads(path.read_text())
                if saved.get("repeats", args.repeats) != args.repeats:  # the CLI's files do not record it
                    raise SystemExit(f"{path} holds {saved['repeats']} worlds per clip, not --repeats {args.repeats}")
                clips = saved["on"]["clips"]
            else:
                if policy is None:
                    policy = ProxyPolicy.load(checkpoint)
                env = make_eval_env(library, policy.config.env, randomize=True, repeats=args.repeats, seed=seed)
                on = evaluate(policy, env, repeats=args.repeats).to_dict()
                env.close()
                clips = on["clips"]
                if path is not None:
                    path.write_text(json.dumps({"on": on, "repeats": args.repeats}, indent=2))
            per_seed[seed] = score(clips, accepted)
            for c in clips:
                if c["clip"] in accepted:
                    lost[c["clip"]] += round(args.repeats * (1.0 - c["success"]))
        mean = sum(per_seed.values()) / len(per_seed)
        table[name] = {"seeds": per_seed, "mean": mean, "worlds_lost": lost}
        cells = " ".join(f"{s}={v:g}" for s, v in per_seed.items())
        print(f"{name}: {mean:.3f} of {len(accepted)} over {len(per_seed)} seeds | {cells}", flush=True)
        worst = {clip: n for clip, n in sorted(lost.items(), key=lambda kv: -kv[1]) if n}
        print(f"  worlds lost of {args.repeats * len(per_seed)} per clip: {worst or 'none'}", flush=True)
        first = next(iter(table))
        if name != first:
            difference, error = paired_difference(per_seed, table[first]["seeds"])
            table[name]["against_first"] = {"difference": difference, "standard_error": error}
            print(f"  against {first}, seed by seed: {difference:+.3f} +- {error:.3f}", flush=True)
    return table


if __name__ == "__main__":
    main()
