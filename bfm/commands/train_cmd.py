"""`bfm train ...`: the trainers (proxy PPO, DAgger distillation of the BFM, residual learning, the
from-scratch baseline) and the export of their deployable files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from tyro.conf import Positional

from bfm.checkpoints import RUNTIME_ENV_FIELDS, resume_config, retake_fields
from bfm.foundation.config import BFMTrainConfig
from bfm.proxy.config import ProxyTrainConfig
from bfm.residual import ResidualTrainConfig
from bfm.scratch import ScratchTrainConfig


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


def compiled(config):
    """A training config as the train commands default to it: the env's tensor work under torch.compile
    (``EnvConfig.compile_tensor_ops``), which a run pays for once (~45 s, then cached on disk) and which took
    the env from 0.46 to 0.56 of raw physics at N=256 (benchmarks/sim_throughput.py, medians). A runtime choice,
    like the thread counts: policy files store it off; ``--config.env.no-compile-tensor-ops`` turns it off."""
    return dataclasses.replace(config, env=dataclasses.replace(config.env, compile_tensor_ops=True))


# Settings that change what training sees and that every evaluation strips (RandomizationConfig.for_evaluation).
TRAINING_ONLY_ENV_FIELDS = ("env.randomization.push_phase_at_reset", "env.randomization.training_push_interval_s",
                            "env.randomization.training_push_max_velocity")


def train_proxy(config: ProxyTrainConfig = compiled(ProxyTrainConfig()), log_dir: Path = Path("runs/proxy"),
                iterations: int = 1000, resume: bool = False, init_from: Path | None = None,
                progress: bool = True, resume_mining: bool = False, resume_reward: bool = False,
                take: tuple[str, ...] = ()) -> int:
    """Train the proxy agent with PPO (resumable; TensorBoard logs under LOG_DIR/tb).

    Args:
        config: The training configuration (env, PPO, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl, filtered_clips.json.
        iterations: PPO iterations to run in this call (each num_envs x num_steps_per_env samples).
        resume: Continue from LOG_DIR/checkpoints/latest.pt (with the config stored there; thread counts from
            this command line).
        init_from: Start a new run from a proxy policy file (e.g. checkpoints/proxy/proxy.pt): its actor, and
            the critic, learning rate, curricula and counters from its ``*_learner.pt`` beside it when present
            (else the untrained critic warms up with the actor frozen). PPO, env and mining settings
            come from the policy's config (the training-only push knobs ``push-phase-at-reset`` and
            ``training-push-interval-s`` from this command line), ``--config.mining.carried-filters`` adding to its
            carried filters; its mirrored clips too, unless ``--config.mirror-clips`` names others. Mining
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
    import torch

    from bfm.checkpoints import load_checkpoint
    from bfm.proxy.policy import CHECKPOINT_KIND, ProxyPolicy, learner_file_for, learner_state_from

    path = run / "checkpoints" / "latest.pt" if run.is_dir() else run
    data = load_checkpoint(path, (CHECKPOINT_KIND + ".train",), "proxy training")
    policy = ProxyPolicy.from_data(data)
    filtered = [f["clip"] for f in data.get("miner", {}).get("filtered", [])]
    counters = {"iteration": data["iteration"], "env_steps": data["env_steps"], "wall_time": data["wall_time"],
                "curriculum_scale": data["curriculum_scale"], "termination_distance": data["termination_distance"]}
    # the file's name only: a policy file travels, the folder it was exported from does not
    policy.save(output, card={**counters, "filtered_clips": filtered, "source": path.name})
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


def teacher_path(state: dict | None, proxy: Path | None) -> Path:
    """The teacher a DAgger run distils from: a fresh run's --proxy (default: the committed proxy); a resumed
    run's own teacher file unless --proxy names another copy (its weights must match: the trainer checks the
    fingerprint), e.g. when the committed proxy has moved on since the run began."""
    if proxy is not None:
        return proxy
    return Path(state["proxy_checkpoint"]) if state is not None else DEFAULT_TEACHER


def train_bfm(proxy: Path | None = None, config: BFMTrainConfig = compiled(BFMTrainConfig()),
              log_dir: Path = Path("runs/bfm"), iterations: int = 1000, resume: bool = False,
              init_from: Path | None = None, progress: bool = True, take: tuple[str, ...] = ()) -> int:
    """Distil the BFM (CVAE) from a proxy checkpoint with DAgger under Bernoulli masks (resumable).

    Args:
        proxy: The frozen teacher: a proxy policy file or training checkpoint (default:
            checkpoints/proxy/proxy.pt). With --resume, the run's own teacher file unless this names a copy
            of the same weights (checked by fingerprint).
        config: The BFM training configuration (env, CVAE, DAgger, masks, mining).
        log_dir: Run folder: checkpoints/, tb/, progress.jsonl, mining.jsonl.
        iterations: DAgger iterations in this call.
        resume: Continue from LOG_DIR/checkpoints/latest.pt with the config stored there.
        init_from: Start a new run from a BFM policy file (e.g. checkpoints/bfm/bfm.pt), for when the run
            folder behind it is gone: its weights and normalisers, and from its card the mask-curriculum p
            and the counters when recorded (Adam starts fresh). The settings come from the policy's config
            (run settings, physics threads and --take fields from this command line). Its card's teacher
            fingerprint must match the teacher's, else the run is refused.
        progress: Show a progress bar.
        take: With --resume or --init-from, config fields or sections as dotted paths (e.g.
            ``dagger.prior_path_weight``) taken from this command line instead of the checkpoint or policy.
    """
    from bfm.foundation.dagger import DAggerTrainer

    if init_from is not None:
        if resume:
            raise ValueError("--resume and --init-from exclude each other")
        from bfm.foundation.policy import BFMPolicy

        runtime = ("run",) + tuple(f"env.{name}" for name in RUNTIME_ENV_FIELDS)
        config = retake_fields(BFMPolicy.load(init_from).config, config, runtime + tuple(take))

    def make(cfg, state):  # a resumed run keeps the teacher weights it started with
        return DAggerTrainer(cfg, teacher_path(state, proxy), log_dir)

    def warm_start(trainer):
        if init_from is not None:
            restored = trainer.init_from_policy(init_from)
            print(f"starting at iteration {trainer.iteration} ({trainer.env_steps} env steps): {restored}")

    return _run_training(make, BFMTrainConfig, config, log_dir, iterations, resume, progress,
                         on_fresh_start=warm_start, retake=tuple(take))


def export_bfm(run: Positional[Path], output: Path = Path("checkpoints/bfm/bfm.pt"), onnx: Path | None = None,
               half: bool = False, learner: bool = False) -> int:
    """Write the BFM policy file (and optionally its prior + decoder as ONNX) from a run's latest checkpoint.

    Args:
        run: The BFM training run folder (its latest checkpoint), or one of its checkpoint files.
        output: The policy file to write.
        onnx: Also export the deployable prior + decoder to this ONNX file.
        half: Store the network weights as fp16 (half the size; they load as fp32, results move by ~0.1 mm).
        learner: Write it as the run's state to continue from (e.g. checkpoints/bfm/bfm_learner.pt, which
            ``bfm train bfm --init-from`` takes and the studio does not list) rather than a model to ship.
    """
    from bfm.checkpoints import load_checkpoint
    from bfm.foundation.policy import CHECKPOINT_KIND, LEARNER_KIND, BFMPolicy
    from bfm.onnx_export import export_onnx

    path = run / "checkpoints" / "latest.pt" if run.is_dir() else run
    state = load_checkpoint(path, (CHECKPOINT_KIND + ".train",), "BFM training")
    policy = BFMPolicy.from_data(state)
    # What `bfm train bfm --init-from` carries on from (older checkpoints have no wall time or mask p): the
    # counters, the mask p, the clips' mining weights and the env's curriculum, so that a run whose folder
    # is gone goes on from its last exported file much as if resumed (Adam's moments are left out).
    card = {key: state[key] for key in ("iteration", "env_steps", "wall_time", "mask_p", "curriculum_scale")
            if key in state}
    if "miner" in state:
        card["miner"] = {key: state["miner"][key] for key in ("clip_names", "weights", "consecutive_failures")}
    if state.get("command_weights", {}).get("clip_names"):
        card["command_weights"] = state["command_weights"]
    if state.get("teacher"):
        card["teacher"] = state["teacher"]
    policy.save(output, card=card, half=half, kind=LEARNER_KIND if learner else CHECKPOINT_KIND)
    print(f"wrote {output} ({output.stat().st_size / 1e6:.1f} MB)")
    if onnx is not None:
        export_onnx(policy.model, onnx)
        print(f"wrote {onnx}")
    return 0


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


def train_bfm_scratch(config: ScratchTrainConfig = compiled(ScratchTrainConfig()),
                      log_dir: Path = Path("runs/bfm_scratch"), iterations: int = 1000, resume: bool = False,
                      progress: bool = True, output: Path | None = None) -> int:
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


COMMANDS = {"proxy": train_proxy, "export-proxy": export_proxy, "bfm": train_bfm, "export-bfm": export_bfm,
            "residual": train_residual, "bfm-scratch": train_bfm_scratch}
