"""`bfm eval ...`: the paper's metrics for the proxy and the BFM, its tables, the composition sweep."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import tyro
from tyro.conf import Positional

from bfm.tables import TablesConfig


def eval_proxy(checkpoint: Positional[Path], split: Literal["train", "test", "all"] = "train",
               randomize: Literal["off", "on", "both"] = "both", repeats: int = 1,
               output: Path | None = None, motion_dir: Path | None = None, seed: int = 1234,
               without: tuple[Literal["dynamics", "torque", "pushes"], ...] = (),
               windows: tuple[float, float] | None = None) -> int:
    """Track every clip of a split from its start with the proxy; print success and the paper's metrics.

    Args:
        checkpoint: A proxy policy file or training checkpoint.
        split: Which clips.
        randomize: Domain randomisation off, on, or both (two tables).
        repeats: Worlds per clip (with randomisation, each draws other dynamics).
        output: Also write the results as JSON here.
        motion_dir: Clips from this folder instead of the fetched ones (e.g. .cache/motions/human).
        seed: Seed of the randomised worlds (the reported tables use the default; choose snapshots with
            another, so the choice does not pick the luck of the reported worlds).
        without: Parts of the randomisation left out with it on (dynamics: CoM, masses, friction, gains;
            torque: the random torque injection; pushes), to see which of them the failures come from.
        windows: SECONDS STRIDE: judge every window of SECONDS starting each STRIDE s of each clip, each from
            its reference state, instead of whole clips (success: the share of windows tracked to their end).
    """
    from bfm.proxy.policy import ProxyPolicy

    return _evaluate_and_report(ProxyPolicy.load(checkpoint), "proxy", split, motion_dir, randomize, repeats, output,
                                seed, without, windows=windows)


def _evaluate_and_report(policy, label: str, split: str, motion_dir: Path | None, randomize: str, repeats: int,
                         output: Path | None, seed: int = 1234, without: tuple[str, ...] = (),
                         by_falling: bool = False, windows: tuple[float, float] | None = None) -> int:
    """The evaluation runner over a split, with randomisation off and / or on; tables printed, JSON saved."""
    import torch

    from bfm.evaluation import evaluate, fallen, make_eval_env
    from bfm.motion.library import MotionLibrary

    # The batch is one world per clip and repeat, so the matmuls are tiny and the physics pool owns the
    # cores; a second torch thread only spins against it (a 4-repeat train eval beside training: 157 s
    # with torch's default 2 threads, 31 s with 1; alone 26 s and 23 s).
    torch.set_num_threads(1)
    library = MotionLibrary.from_split(split, motion_dir)
    if windows is not None:
        library = library.windowed(*windows)
    results = {}
    for setting in (("off", "on") if randomize == "both" else (randomize,)):
        env = make_eval_env(library, policy.config.env, randomize=setting == "on", repeats=repeats, seed=seed,
                            without=without, **({"success_distance": float("inf")} if by_falling else {}))
        result = evaluate(policy, env, repeats=repeats, failure=fallen if by_falling else None)
        env.close()
        left_out = f" without {', '.join(without)}" if setting == "on" and without else ""
        parts = f" in {windows[0]:g} s windows every {windows[1]:g} s" if windows else ""
        print(result.table(f"{label} on {motion_dir or split}{parts}, randomisation {setting}{left_out}"))
        results[setting] = result.to_dict()
        if windows:
            results[setting]["windows"] = {"seconds": windows[0], "stride": windows[1]}
        if left_out:
            results[setting]["without"] = list(without)
        groups = _by_category(result)
        if groups:
            print(_category_line(groups))
            results[setting]["categories"] = {name: {"clips": len(sub.clips), "success_rate": sub.success_rate}
                                              for name, sub in groups.items()}
        print()
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(results, indent=2))
    return 0


def _by_category(result) -> dict:
    """The evaluated clips of each category of motions/splits.json, and of locomotion + turning together
    (the proxy's acceptance set)."""
    from bfm.motion.library import acceptance_clips, load_splits

    groups = {**load_splits()["categories"], "locomotion+turning": acceptance_clips()}
    subsets = {name: result.subset(set(clips)) for name, clips in groups.items()}
    return {name: sub for name, sub in subsets.items() if sub.clips}


def _category_line(groups: dict) -> str:
    parts = [f"{name} {sub.success_rate:.2f} ({sub.success_rate * len(sub.clips):.1f} of {len(sub.clips)})"
             for name, sub in groups.items()]
    return ("success by category: " + ", ".join(parts)) if parts else ""


def eval_bfm(checkpoint: Positional[Path], mode: str = "tracking", split: Literal["train", "test", "all"] = "train",
             randomize: Literal["off", "on", "both"] = "off", repeats: int = 1, output: Path | None = None,
             motion_dir: Path | None = None, latent: Literal["prior", "posterior"] = "prior",
             judge: Literal["auto", "distance", "falling"] = "auto", windows: tuple[float, float] | None = None,
             modulation: float = 0.0) -> int:
    """Track every clip of a split with the BFM in a control mode; print success and the paper's metrics.

    Args:
        checkpoint: A BFM policy file or training checkpoint.
        mode: Control mode: tracking, vr, locomotion, root_only, keypoints_only, joints_only.
        split: Which clips.
        randomize: Domain randomisation off, on, or both.
        repeats: Worlds per clip.
        output: Also write the results as JSON here.
        motion_dir: Clips from this folder instead of the fetched ones (e.g. .cache/motions/human).
        latent: "prior" (the deployed BFM) or "posterior" (the encoder's mean on the privileged state: how
            much of the gap to the teacher is the prior's).
        judge: What ends a world and so what "success" counts: "distance" (mean link distance to the
            reference over 0.5 m), "falling" (the root below 60% of the reference's height: success is
            not falling), or "auto": falling for vr and locomotion, whose goals leave most of the body or
            the place free, distance otherwise.
        windows: SECONDS STRIDE: judge every window of SECONDS starting each STRIDE s of each clip, each from
            its reference state, instead of whole clips (success: the share of windows tracked to their end).
        modulation: Behaviour modulation lambda >= 0 (paper V.C): z = (1 + lambda) mu(s, g) - lambda mu(s, empty
            goal); 0 is the plain prior mean.
    """
    from bfm.foundation.policy import BFMPolicy

    if not (modulation >= 0):  # also NaN
        raise SystemExit(f"--modulation must be a number >= 0, got {modulation}")
    by_falling = judge == "falling" or (judge == "auto" and mode in ("vr", "locomotion"))
    policy = BFMPolicy.load(checkpoint).with_mode(mode).with_latent(latent).with_modulation(modulation)
    label = (f"BFM ({mode}, {latent}{f', lambda {modulation:g}' if modulation else ''}"
             f"{', judged by falling' if by_falling else ''})")
    return _evaluate_and_report(policy, label, split, motion_dir, randomize, repeats, output, by_falling=by_falling,
                                windows=windows)


def eval_tables(config: TablesConfig = TablesConfig(), output: Path = Path("reports/tables")) -> int:
    """Write the paper's Table III (VR teleoperation, motion tracking) and Table IV (locomotion) on our data.

    Rows: proxy, specialist per task, HOVER-style, BFM by RL from scratch, BFM, BFM with modulation lambda;
    columns: train split, test split, held-out human clips. Rows whose model path is empty say "not
    trained". Writes table3.md/.csv, table4.md/.csv and tables.json under OUTPUT.

    Args:
        config: Which policy files fill which rows (--config.models.hover PATH, ...), lambdas, sets.
        output: Folder for the tables.
    """
    import shlex
    import sys

    from bfm.tables import TableBuilder, write_tables

    builder = TableBuilder(config)
    command = "bfm " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    for path in write_tables(builder, output, command):
        print(f"wrote {path}")
    print((output / "table3.md").read_text())
    print((output / "table4.md").read_text())
    return 0


# Training clips the composition sweep tracks by default: a jog, a walk, a sidestep and a turn on the spot.
COMPOSE_CLIPS = ("jog_forward_loop_003__A021", "walk_forward_loop_002__A022", "walk_sideway_left_loop_002__A021",
                 "idle_turn_360_001__A047")


def eval_compose(checkpoint: Positional[Path],
                 clips: Annotated[tuple[str, ...], tyro.conf.arg(aliases=("--clip",))] = COMPOSE_CLIPS,
                 mode_a: str = "root_only", mode_b: str = "keypoints_only", steps: int = 11,
                 seconds: float | None = None, output: Path = Path("reports/composition")) -> int:
    """Composition sweep: alpha from 0 to 1 between two control modes on several clips; one PNG and JSON.

    Args:
        checkpoint: A BFM policy file.
        clips: Clip names of the fetched set (see `bfm motions list`), each tracked from its start.
        mode_a: The mode at alpha = 0.
        mode_b: The mode at alpha = 1.
        steps: Number of alphas, evenly from 0 to 1.
        seconds: Track only each clip's first SECONDS.
        output: Folder for composition.png and composition.json.
    """
    import numpy as np

    from bfm.foundation.policy import BFMPolicy
    from bfm.motion.library import MotionLibrary
    from bfm.tables import composition_sweeps, plot_sweep

    if steps < 2:
        raise SystemExit("--steps must be at least 2")
    if not clips:
        raise SystemExit("--clips needs at least one clip")
    library = MotionLibrary.from_split("all")
    unknown = [c for c in clips if c not in library.names]
    if unknown:
        raise SystemExit(f"unknown clips {unknown}; see `bfm motions list`")
    policy = BFMPolicy.load(checkpoint)
    sweep = composition_sweeps(policy, library, clips, mode_a, mode_b, np.linspace(0.0, 1.0, steps), seconds)
    sweep["checkpoint"] = str(checkpoint)
    output.mkdir(parents=True, exist_ok=True)
    (output / "composition.json").write_text(json.dumps(sweep, indent=2))
    png = plot_sweep(sweep, output / "composition.png")
    print(f"alpha from {mode_a} (0) to {mode_b} (1); MPKPE in mm over the steps tracked, tracked = share of the clip")
    width = max(len(e["clip"]) for e in sweep["clips"])
    print(f"{'alpha':>{width}s}  " + " ".join(f"{a:>11.2f}" for a in sweep["alphas"]))
    for e in sweep["clips"]:
        print(f"{e['clip']:>{width}s}  " + " ".join(f"{m:6.0f} {t:4.2f}" for m, t in zip(e["mpkpe"], e["tracked"],
                                                                                      strict=True)))
    print(f"wrote {png} and {output / 'composition.json'}")
    return 0


def eval_commands(checkpoint: Positional[Path], worlds: int = 4, seconds: float = 20.0,
                  randomize: Literal["off", "on", "both"] = "both", seed: int = 1234,
                  output: Path | None = None, teacher: Path | None = None) -> int:
    """The BFM following velocity commands from a standing start (the studio's locomotion mode): stand still,
    0.5 and 1.0 m/s forward, 0.3 m/s backward, left and right, +-0.5 rad/s turning on the spot, 0.5 m/s
    forward turning at 0.3 rad/s. Per command: falls per world-minute (a fallen world is reset to standing
    and goes on), mean |v_xy - command| and |yaw rate - command| over the time upright, and the mean velocity
    and yaw rate it went at ("went", from 3 s after each start: too fast, too slow, or astray); the last line,
    ``commands: falls_per_min=F speed_err=E yaw_err=Y``, pools every command.

    Args:
        checkpoint: A BFM policy file or training checkpoint.
        worlds: Worlds per command (all commands' worlds run as one batch).
        seconds: Seconds each world is driven.
        randomize: Domain randomisation off, on (Table II, pushes included), or both (two tables).
        seed: Seed of the randomised worlds.
        output: Also write the results as JSON here.
        teacher: A proxy policy file (the BFM's teacher): also print, per setting, what it does on the clips
            nearest two of the commands (``bfm.velocity_eval.teacher_reference``): its falls a minute
            standing, and its speed error walking a take at about 0.5 m/s.
    """
    import torch

    from bfm.foundation.policy import BFMPolicy
    from bfm.velocity_eval import follow_commands, table, teacher_line, teacher_reference, to_dict

    torch.set_num_threads(1)  # as for _evaluate_and_report: small matmuls, the physics pool owns the cores
    policy = BFMPolicy.load(checkpoint)
    proxy = None
    if teacher is not None:
        from bfm.proxy.policy import ProxyPolicy

        proxy = ProxyPolicy.load(teacher)
    results = {}
    for setting in (("off", "on") if randomize == "both" else (randomize,)):
        per_command, overall = follow_commands(policy, policy.config.env, worlds, seconds, setting == "on", seed)
        results[setting] = to_dict(per_command, overall)
        if proxy is not None:  # before the table, whose last line pools the commands
            results[setting]["teacher"] = teacher_reference(proxy, worlds, seconds, setting == "on", seed)
            print(f"randomisation {setting}: " + teacher_line(results[setting]["teacher"]))
        print(table(per_command, overall, f"BFM velocity commands, randomisation {setting} "
                                          f"({worlds} worlds x {seconds:g} s each)"))
        print()
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps(results, indent=2))
    return 0


def eval_gap(checkpoint: Positional[Path], proxy: Path = Path("checkpoints/proxy/proxy.pt"), mode: str = "tracking",
             split: Literal["train", "test", "all"] = "test", motion_dir: Path | None = None,
             output: Path | None = None) -> int:
    """The distillation gap on the teacher's own states: the teacher tracks each clip (randomisation off) and at
    every state the BFM's action is compared with the teacher's, on the deployed path and the encoder's. On
    unseen takes it says whether the BFM learned the motions or the takes (bfm.foundation.distillation_gap).

    Args:
        checkpoint: A BFM policy file or training checkpoint.
        proxy: The teacher: a proxy policy file or training checkpoint.
        mode: The BFM's control mode (the teacher always sees the whole reference).
        split: Which clips.
        motion_dir: Clips from this folder instead of the fetched ones.
        output: Also write the rows as JSON here.
    """
    import dataclasses

    import torch

    from bfm.foundation.distillation_gap import distillation_gap
    from bfm.foundation.policy import BFMPolicy
    from bfm.motion.library import MotionLibrary
    from bfm.proxy.policy import ProxyPolicy

    torch.set_num_threads(1)  # one world per clip: the matmuls are tiny (as in _evaluate_and_report)
    student = BFMPolicy.load(checkpoint).with_mode(mode)
    rows = distillation_gap(student, ProxyPolicy.load(proxy), MotionLibrary.from_split(split, motion_dir))
    print(f"BFM ({mode}) on the teacher's states, {motion_dir or split}: squared action error summed over joints")
    print(f"{'clip':44s} {'steps':>6s} {'teacher mm':>10s} {'prior':>7s} {'posterior':>9s}")
    for row in rows:
        print(f"{row.clip[:44]:44s} {row.steps:6d} {row.teacher_mpkpe_mm:10.1f} {row.prior:7.2f} {row.posterior:9.2f}")
    weights = torch.tensor([float(r.steps) for r in rows])
    mean = {key: float((torch.tensor([getattr(r, key) for r in rows]) * weights).sum() / weights.sum())
            for key in ("prior", "posterior")}
    print(f"gap: prior={mean['prior']:.3f} posterior={mean['posterior']:.3f} (per step, over all clips)")
    if output is not None:
        output.parent.mkdir(parents=True, exist_ok=True)
        output.write_text(json.dumps({"mode": mode, "split": str(motion_dir or split), "mean": mean,
                                      "clips": [dataclasses.asdict(r) for r in rows]}, indent=2))
    return 0


def eval_snapshots(checkpoints: Positional[list[Path]], seeds: tuple[int, ...] = (), repeats: int = 4,
                   motion_dir: Path | None = None, output_dir: Path | None = None) -> int:
    """Score proxy snapshots side by side on the acceptance clips (locomotion + turning) over many seeds of
    randomised worlds, each after the first also against the first, seed by seed (mean difference and
    standard error): how the shipped snapshots are chosen. Each cell is one ``bfm eval proxy CKPT --split
    train --randomize on --repeats R --seed S``, the acceptance clips tracked (3 of 4 worlds count 0.75).

    Args:
        checkpoints: Proxy policy files or training checkpoints.
        seeds: Seeds of the randomised worlds (default: twenty fixed ones; one seed moves by about a clip).
        repeats: Randomised worlds per clip and seed.
        motion_dir: Clips from this folder instead of the training split.
        output_dir: Write one JSON per checkpoint and seed (NAME_sSEED.json), and read those already
            there instead of evaluating again, so an interrupted scoring resumes.
    """
    import torch

    from bfm.motion.library import MotionLibrary, acceptance_clips
    from bfm.proxy.snapshots import DEFAULT_SEEDS, score_snapshots

    if repeats < 1:
        raise ValueError("--repeats must be at least 1")
    missing = [str(c) for c in checkpoints if not c.is_file()]
    if missing:
        raise FileNotFoundError(f"no such checkpoint: {', '.join(missing)}")
    torch.set_num_threads(1)  # as for _evaluate_and_report: small matmuls, the physics pool owns the cores
    library = MotionLibrary.from_split("train", motion_dir)
    accepted = acceptance_clips() & set(library.names)
    if not accepted:
        raise ValueError("none of the acceptance clips of motions/splits.json is in this library")
    score_snapshots(checkpoints, library, accepted, seeds or DEFAULT_SEEDS, repeats, output_dir)
    return 0


COMMANDS = {"proxy": eval_proxy, "snapshots": eval_snapshots, "bfm": eval_bfm, "commands": eval_commands,
            "gap": eval_gap, "tables": eval_tables, "compose": eval_compose}
