"""`bfm train ...` and `bfm eval ...`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from tyro.conf import Positional

from bfm.checkpoints import RUNTIME_ENV_FIELDS, resume_config, retake_fields
from bfm.dagger import BFMTrainConfig
from bfm.proxy.config import ProxyTrainConfig
from bfm.residual import ResidualTrainConfig
from bfm.scratch import ScratchTrainConfig
from bfm.tables import TablesConfig


def _run_training(make_trainer, config_type, config, log_dir: Path, iterations: int, resume: bool, progress: bool,
                  output: Path | None = None, on_fresh_start=None, retake: tuple[str, ...] = ()) -> int:
    """The shared body of the train commands: resume (stored config, runtime settings from the command
    line), write config.json, train, optionally write the policy file, print where the run stands."""
    state = None
    if resume:
        config, state = resume_config(log_dir, config_type, config, retake)
    trainer = make_trainer(config, state)
    if resume:
        trainer.resume_latest()
        print(f"resumed at iteration {trainer.iteration} ({trainer.env_steps} env steps)")
    elif on_fresh_start is not None:
        on_fresh_start(trainer)
    (log_dir / "config.json").write_text(json.dumps(dataclasses.asdict(trainer.config), indent=2))
    trainer.train(iterations, progress=progress)
    if output is not None:
        trainer.policy().save(output, card={"iteration": trainer.iteration, "env_steps": trainer.env_steps})
        print(f"wrote {output}")
    print(f"iteration {trainer.iteration}, {trainer.env_steps} env steps, {trainer.wall_time / 3600:.2f} h")
    return 0


# Settings that change what training sees and that every evaluation strips (RandomizationConfig.for_evaluation).
TRAINING_ONLY_ENV_FIELDS = ("env.randomization.push_phase_at_reset", "env.randomization.training_push_interval_s",
                            "env.randomization.training_push_max_velocity")


def train_proxy(config: ProxyTrainConfig = ProxyTrainConfig(), log_dir: Path = Path("runs/proxy"),
                iterations: int = 1000, resume: bool = False, init_from: Path | None = None,
                progress: bool = True, resume_mining: bool = False, resume_reward: bool = False,
                take: tuple[str, ...] = ()) -> int:
    """Train the proxy agent with PPO (resumable; TensorBoard logs under LOG_DIR/tb).

    Args:
        config: The training configuration (env, PPO, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl, filtered_clips.json.
        iterations: PPO iterations to run in this call (each num_envs x num_steps_per_env samples).
        resume: Continue from LOG_DIR/checkpoints/latest.pt (with the config stored there; thread counts from this command line).
        init_from: Start a new run from a proxy policy file (e.g. checkpoints/proxy/proxy.pt): its actor, and
            the critic, learning rate, curricula and counters from its ``*_learner.pt`` beside it when present
            (else the untrained critic warms up with the actor frozen). PPO, env and mining settings
            come from the policy's config (the training-only push knobs ``push-phase-at-reset`` and
            ``training-push-interval-s`` from this command line), ``--config.mining.carried-filters`` adding to its carried
            filters; its mirrored clips too, unless ``--config.mirror-clips`` names others. Mining
            weights start fresh (clips filtered in its run come back unless carried).
        progress: Show a progress bar.
        resume_mining: With --resume, take the mining schedule (interval, weight factors and bounds,
            filtering) from this command line instead of the checkpoint; current weights are clamped to the
            new bounds, and clips filtered on fewer consecutive failures than a new filter-after-failures (or
            no longer carried) come back into the training set, at the top weight.
        resume_reward: With --resume, take the reward (weights and kernel widths, ``--config.env.reward.*``)
            from this command line instead of the checkpoint; the critic adapts to the new returns.
        take: With --resume or --init-from, further config fields or sections, as dotted paths (e.g.
            ``env.termination_distance``), taken from this command line instead of the checkpoint or policy.
    """
    from bfm.proxy.trainer import ProxyTrainer

    if init_from is not None:
        from bfm.proxy.policy import ProxyPolicy

        saved = ProxyPolicy.load(init_from).config
        # Carried filters from the command line add to the policy's (e.g. keep out clips its card records).
        carried = tuple(dict.fromkeys(saved.mining.carried_filters + config.mining.carried_filters))
        # The mirrored clips are part of the data the policy learnt: kept unless the command line names others.
        mirrors = config.mirror_clips or saved.mirror_clips
        command_line = config
        config = dataclasses.replace(config, ppo=saved.ppo, env=saved.env, mirror_clips=mirrors,
                                     mining=dataclasses.replace(saved.mining, carried_filters=carried))
        # The policy file stores deployable env settings: this machine's runtime ones, and the training-only
        # push schedule (what training sees, not the policy's protocol), come from the command line.
        runtime = tuple(f"env.{name}" for name in RUNTIME_ENV_FIELDS)
        config = retake_fields(config, command_line, runtime + TRAINING_ONLY_ENV_FIELDS + tuple(take))

    def warm_start(trainer):
        if init_from is not None:
            restored = trainer.init_actor_from(init_from)
            print(f"starting at iteration {trainer.iteration} ({trainer.env_steps} env steps): {restored}")

    return _run_training(lambda cfg, _: ProxyTrainer(cfg, log_dir), ProxyTrainConfig, config, log_dir, iterations,
                         resume, progress, on_fresh_start=warm_start,
                         retake=("mining",) * resume_mining + ("env.reward",) * resume_reward + tuple(take))


# The committed proxy policy: export-proxy's output and a fresh distillation's teacher.
DEFAULT_TEACHER = Path("checkpoints/proxy/proxy.pt")


def export_proxy(run: Positional[Path], output: Path = DEFAULT_TEACHER, learner: bool = True) -> int:
    """Write the deployable proxy actor (weights, normaliser, config) from a run's latest checkpoint, or
    from one training checkpoint file; its card records iteration, samples, wall time, curricula and the clips
    mining filtered. Beside it, the learner file (critic, learning rate, curricula, counters) with which
    ``bfm train proxy --init-from OUTPUT`` continues the run when its folder is gone.

    Args:
        run: The training run folder (with checkpoints/latest.pt), or a training checkpoint file.
        output: Where to write the small policy file.
        learner: Also write OUTPUT's ``*_learner.pt``.
    """
    from bfm.checkpoints import load_checkpoint
    from bfm.proxy.policy import CHECKPOINT_KIND, ProxyPolicy, learner_file_for, learner_state_from

    import torch

    path = run / "checkpoints" / "latest.pt" if run.is_dir() else run
    data = load_checkpoint(path, (CHECKPOINT_KIND + ".train",), "proxy training")
    policy = ProxyPolicy.from_data(data)
    filtered = [f["clip"] for f in data.get("miner", {}).get("filtered", [])]
    counters = {"iteration": data["iteration"], "env_steps": data["env_steps"], "wall_time": data["wall_time"],
                "curriculum_scale": data["curriculum_scale"], "termination_distance": data["termination_distance"]}
    policy.save(output, card={**counters, "filtered_clips": filtered, "source": str(path)})
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB): iteration {data['iteration']}, "
          f"{data['env_steps']} env steps, fingerprint {policy.fingerprint}")
    if learner:
        state = learner_state_from(data["alg"]["critic_state_dict"], data["learning_rate"],
                                   data["curriculum_scale"], data["termination_distance"], data["iteration"],
                                   data["env_steps"], data["wall_time"], policy.fingerprint)
        learner_path = learner_file_for(output)
        torch.save(state, learner_path)
        print(f"wrote {learner_path} ({learner_path.stat().st_size / 1e6:.1f} MB)")
    return 0


def eval_proxy(checkpoint: Positional[Path], split: Literal["train", "test", "all"] = "train",
               randomize: Literal["off", "on", "both"] = "both", repeats: int = 1,
               output: Path | None = None, motion_dir: Path | None = None, seed: int = 1234,
               without: tuple[Literal["dynamics", "torque", "pushes"], ...] = ()) -> int:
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
    """
    from bfm.proxy.policy import ProxyPolicy

    return _evaluate_and_report(ProxyPolicy.load(checkpoint), "proxy", split, motion_dir, randomize, repeats, output,
                                seed, without)


def _evaluate_and_report(policy, label: str, split: str, motion_dir: Path | None, randomize: str, repeats: int,
                         output: Path | None, seed: int = 1234, without: tuple[str, ...] = ()) -> int:
    """The evaluation runner over a split, with randomisation off and / or on; tables printed, JSON saved."""
    import torch

    from bfm.evaluation import evaluate, make_eval_env
    from bfm.motion.library import MotionLibrary

    # The batch is one world per clip and repeat, so the matmuls are tiny and the physics pool owns the
    # cores; a second torch thread only spins against it (a 4-repeat train eval beside training: 157 s
    # with torch's default 2 threads, 31 s with 1; alone 26 s and 23 s).
    torch.set_num_threads(1)
    library = MotionLibrary.from_split(split, motion_dir)
    results = {}
    for setting in (("off", "on") if randomize == "both" else (randomize,)):
        env = make_eval_env(library, policy.config.env, randomize=setting == "on", repeats=repeats, seed=seed,
                            without=without)
        result = evaluate(policy, env, repeats=repeats)
        env.close()
        left_out = f" without {', '.join(without)}" if setting == "on" and without else ""
        print(result.table(f"{label} on {motion_dir or split}, randomisation {setting}{left_out}"))
        results[setting] = result.to_dict()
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
    (the proxy issue's acceptance set)."""
    from bfm.motion.library import acceptance_clips, load_splits

    groups = {**load_splits()["categories"], "locomotion+turning": acceptance_clips()}
    subsets = {name: result.subset(set(clips)) for name, clips in groups.items()}
    return {name: sub for name, sub in subsets.items() if sub.clips}


def _category_line(groups: dict) -> str:
    parts = [f"{name} {sub.success_rate:.2f} ({sub.success_rate * len(sub.clips):.1f} of {len(sub.clips)})"
             for name, sub in groups.items()]
    return ("success by category: " + ", ".join(parts)) if parts else ""


COMMANDS = {"proxy": train_proxy, "export-proxy": export_proxy}
EVAL_COMMANDS = {"proxy": eval_proxy}


def teacher_path(state: dict | None, proxy: Path | None) -> Path:
    """The teacher a DAgger run distils from: a fresh run's --proxy (default: the committed proxy); a resumed
    run's own teacher file unless --proxy names another copy (its weights must match: the trainer checks the
    fingerprint), e.g. when the committed proxy has moved on since the run began."""
    if proxy is not None:
        return proxy
    return Path(state["proxy_checkpoint"]) if state is not None else DEFAULT_TEACHER


def train_bfm(proxy: Path | None = None, config: BFMTrainConfig = BFMTrainConfig(),
              log_dir: Path = Path("runs/bfm"), iterations: int = 1000, resume: bool = False,
              progress: bool = True, take: tuple[str, ...] = ()) -> int:
    """Distil the BFM (CVAE) from a proxy checkpoint with DAgger under Bernoulli masks (resumable).

    Args:
        proxy: The frozen teacher: a proxy policy file or training checkpoint (default:
            checkpoints/proxy/proxy.pt). With --resume, the run's own teacher file unless this names a copy
            of the same weights (checked by fingerprint).
        config: The BFM training configuration (env, CVAE, DAgger, masks, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl.
        iterations: DAgger iterations in this call.
        resume: Continue from LOG_DIR/checkpoints/latest.pt with the config stored there.
        progress: Show a progress bar.
        take: With --resume, config fields or sections as dotted paths (e.g. ``dagger.prior_path_weight``)
            taken from this command line instead of the checkpoint.
    """
    from bfm.dagger import DAggerTrainer

    def make(cfg, state):  # a resumed run keeps the teacher weights it started with
        return DAggerTrainer(cfg, teacher_path(state, proxy), log_dir)

    return _run_training(make, BFMTrainConfig, config, log_dir, iterations, resume, progress, retake=tuple(take))


def export_bfm(run: Positional[Path], output: Path = Path("checkpoints/bfm/bfm.pt"), onnx: Path | None = None,
               half: bool = False) -> int:
    """Write the BFM policy file (and optionally its prior + decoder as ONNX) from a run's latest checkpoint.

    Args:
        run: The BFM training run folder.
        output: The policy file to write.
        onnx: Also export the deployable prior + decoder to this ONNX file.
        half: Store the network weights as fp16 (half the size; they load as fp32, results move by ~0.1 mm).
    """
    from bfm.checkpoints import load_checkpoint
    from bfm.dagger import CHECKPOINT_KIND, BFMPolicy
    from bfm.onnx_export import export_onnx

    state = load_checkpoint(run / "checkpoints" / "latest.pt", (CHECKPOINT_KIND + ".train",), "BFM training")
    policy = BFMPolicy.from_data(state)
    card = {"iteration": state["iteration"], "env_steps": state["env_steps"]}
    if state.get("teacher"):
        card["teacher"] = state["teacher"]
    policy.save(output, card=card, half=half)
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB)")
    if onnx is not None:
        export_onnx(policy.model, onnx)
        print(f"wrote {onnx}")
    return 0


def eval_bfm(checkpoint: Positional[Path], mode: str = "tracking", split: Literal["train", "test", "all"] = "train",
             randomize: Literal["off", "on", "both"] = "off", repeats: int = 1, output: Path | None = None,
             motion_dir: Path | None = None, latent: Literal["prior", "posterior"] = "prior") -> int:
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
    """
    from bfm.dagger import BFMPolicy

    policy = BFMPolicy.load(checkpoint).with_mode(mode).with_latent(latent)
    return _evaluate_and_report(policy, f"BFM ({mode}, {latent})", split, motion_dir, randomize, repeats, output)


COMMANDS["bfm"] = train_bfm
COMMANDS["export-bfm"] = export_bfm
EVAL_COMMANDS["bfm"] = eval_bfm


def train_residual(config: ResidualTrainConfig, log_dir: Path = Path("runs/residual"), iterations: int = 500,
                   resume: bool = False, progress: bool = True, output: Path | None = None) -> int:
    """Learn a new clip as a residual on the frozen BFM with PPO (tracking mode; resumable).

    Args:
        config: Residual training config; set --config.clip and --config.bfm-checkpoint.
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl.
        iterations: PPO iterations in this call.
        resume: Continue from LOG_DIR/checkpoints/latest.pt with the config stored there.
        progress: Show a progress bar.
        output: Also write the BFM-plus-residual policy file here at the end.
    """
    from bfm.residual import ResidualTrainer

    return _run_training(lambda cfg, _: ResidualTrainer(cfg, log_dir), ResidualTrainConfig, config, log_dir,
                         iterations, resume, progress, output)


def tsne(checkpoint: Path = Path("checkpoints/bfm/bfm.pt"), output: Path = Path("reports/tsne"),
         seconds: float = 4.0, perplexity: float = 30.0) -> int:
    """t-SNE of BFM latents for standing, walking forward/backward and sidesteps; writes PNG and JSON.

    Args:
        checkpoint: A BFM policy file.
        output: Folder for tsne.png and tsne.json.
        seconds: Seconds of tracking per behaviour.
        perplexity: t-SNE perplexity.
    """
    from bfm import tsne as tsne_lib
    from bfm.dagger import BFMPolicy

    policy = BFMPolicy.load(checkpoint)
    latents, labels = tsne_lib.collect_latents(policy, seconds=seconds)
    points = tsne_lib.project(latents, perplexity=perplexity)
    png, js = tsne_lib.save(points, labels, output)
    print(f"{len(labels)} latents -> {png}, {js}")
    return 0


COMMANDS["residual"] = train_residual


def curve(run: Positional[Path], output: Path = Path("reports/curve.png"), title: str = "") -> int:
    """Plot a training run's learning curve (episode length, return, link distance, mining evals).

    Args:
        run: A run folder with progress.jsonl.
        output: The PNG to write.
        title: Figure title.
    """
    from bfm.reports import learning_curve

    print(f"wrote {learning_curve(run, output, title)}")
    return 0


def compare(runs: Positional[list[Path]], labels: list[str] | None = None, output: Path = Path("reports/compare.png"),
            title: str = "") -> int:
    """Curves of several runs side by side over samples: mean keypoint deviation and episode length
    (residual learning on the BFM versus PPO from scratch on the same clip, paper V.D); PNG and JSON.

    Args:
        runs: Run folders with progress.jsonl.
        labels: One label per run (default: the folder names).
        output: The PNG to write (the summary goes beside it as .json).
        title: Figure title.
    """
    from bfm.reports import compare_runs

    png, summary = compare_runs(runs, labels or [r.name for r in runs], output, title)
    png.with_suffix(".json").write_text(json.dumps(summary, indent=2))
    for label, s in summary.items():
        print(f"{label}: {s['env_steps']} steps, deviation final {s['final_deviation_mm']:.1f} mm, "
              f"best {s['best_deviation_mm']:.1f} mm, episode length {s['final_episode_length']:.1f}")
    print(f"wrote {png}")
    return 0


def mining(runs: Positional[list[Path]], since: int = 0, until: int | None = None) -> int:
    """Mining evaluations of proxy runs (all training clips, randomisation on) averaged over an iteration
    window, side by side: success rate (of the clips not filtered then), MPKPE, how many acceptance clips
    (locomotion + turning) an evaluation tracked (over the window and its two halves), and each clip's
    share of evaluations tracked to the end (filtered clips are still evaluated).

    Args:
        runs: Proxy run folders with mining.jsonl.
        since: Only evaluations after this iteration (e.g. where two runs forked).
        until: Only evaluations up to this iteration (default: all).
    """
    from bfm.reports import mining_summary

    summaries = [mining_summary(run, since, until) for run in runs]
    names = sorted({c for s in summaries for c in s["clip_success"]})
    width = max(len(n) for n in names)
    print(f"{'':{width}}  " + "  ".join(f"{r.name[:14]:>14}" for r in runs))
    print(f"{'evaluations (iterations)':{width}}  " + "  ".join(
        f"{s['evaluations']:>3} ({s['iterations'][0]}-{s['iterations'][1]})".rjust(14) for s in summaries))
    print(f"{'success rate':{width}}  " + "  ".join(f"{s['success_rate']:>14.3f}" for s in summaries))
    print(f"{'MPKPE mm':{width}}  " + "  ".join(f"{s['mpkpe_mm']:>14.1f}" for s in summaries))
    print(f"{'acceptance clips tracked':{width}}  " + "  ".join(
        f"{s['acceptance_tracked']:.2f} of {s['acceptance_clips']}".rjust(14) for s in summaries))
    print(f"{'  first half, second half':{width}}  " + "  ".join(
        f"{s['acceptance_tracked_halves'][0]:.2f}, {s['acceptance_tracked_halves'][1]:.2f}".rjust(14)
        for s in summaries))
    for name in names:
        cells = [s["clip_success"].get(name) for s in summaries]
        print(f"{name:{width}}  " + "  ".join(f"{c:>14.2f}" if c is not None else f"{'-':>14}" for c in cells))
    return 0


def archive(run: Positional[Path], output: Path = Path("reports/proxy_run"), every: int = 10) -> int:
    """Copy a run's logs, thinned, into a committed folder that keeps its history across sessions
    (progress every EVERY-th iteration, every mining evaluation, filtered clips); rows the archive holds
    from the run's first iteration on are replaced. `bfm report curve OUTPUT` draws the whole history.

    Args:
        run: The run folder (progress.jsonl, mining.jsonl).
        output: The archive folder.
        every: Keep every EVERY-th progress row.
    """
    from bfm.reports import archive_run

    counts = archive_run(run, output, every)
    print(f"archived {run} into {output}: " + ", ".join(f"{n} {k}" for k, n in counts.items()))
    return 0


REPORT_COMMANDS = {"curve": curve, "compare": compare, "mining": mining, "archive": archive}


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


def eval_compose(checkpoint: Positional[Path], clip: str, mode_a: str = "root_only", mode_b: str = "keypoints_only",
                 steps: int = 11, seconds: float | None = None, output: Path = Path("reports/composition")) -> int:
    """Composition sweep: alpha from 0 to 1 between two control modes on one clip; PNG and JSON.

    Args:
        checkpoint: A BFM policy file.
        clip: A clip name of the fetched set (see `bfm motions list`).
        mode_a: The mode at alpha = 0.
        mode_b: The mode at alpha = 1.
        steps: Number of alphas, evenly from 0 to 1.
        seconds: Track only the clip's first SECONDS.
        output: Folder for composition.png and composition.json.
    """
    import numpy as np

    from bfm.dagger import BFMPolicy
    from bfm.motion.library import MotionLibrary
    from bfm.tables import composition_sweep, plot_sweep

    if steps < 2:
        raise SystemExit("--steps must be at least 2")
    policy = BFMPolicy.load(checkpoint)
    sweep = composition_sweep(policy, MotionLibrary.from_split("all"), clip, mode_a, mode_b,
                              np.linspace(0.0, 1.0, steps), seconds)
    output.mkdir(parents=True, exist_ok=True)
    (output / "composition.json").write_text(json.dumps(sweep, indent=2))
    png = plot_sweep(sweep, output / "composition.png")
    for a, e, s in zip(sweep["alphas"], sweep["mpkpe"], sweep["survival"]):
        print(f"alpha {a:.2f}: MPKPE {e:7.1f} mm, tracked {s:.2f} of the clip")
    print(f"wrote {png}")
    return 0


EVAL_COMMANDS["tables"] = eval_tables
EVAL_COMMANDS["compose"] = eval_compose


def train_bfm_scratch(config: ScratchTrainConfig = ScratchTrainConfig(), log_dir: Path = Path("runs/bfm_scratch"),
                      iterations: int = 1000, resume: bool = False, progress: bool = True,
                      output: Path | None = None) -> int:
    """Baseline for the paper's tables: the BFM's CVAE trained by PPO from scratch (no proxy), same masks.

    Args:
        config: Training config (env, CVAE, PPO, masks, lambda_KL, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl.
        iterations: PPO iterations in this call.
        resume: Continue from LOG_DIR/checkpoints/latest.pt (stored config; thread counts from this command line).
        progress: Show a progress bar.
        output: Also write the trained CVAE as a BFM policy file here (loads with `bfm eval bfm`).
    """
    from bfm.scratch import ScratchTrainer

    return _run_training(lambda cfg, _: ScratchTrainer(cfg, log_dir), ScratchTrainConfig, config, log_dir,
                         iterations, resume, progress, output)


COMMANDS["bfm-scratch"] = train_bfm_scratch
