"""Training checkpoints written atomically, with the last few kept and ``latest.pt`` beside them."""

from __future__ import annotations

from pathlib import Path

import torch


def save_rotating(state: dict, directory: Path, iteration: int, keep: int = 3) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"model_{iteration:06d}.pt"
    for target in (path, directory / "latest.pt"):
        tmp = target.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(target)  # a crash mid-write never leaves a truncated checkpoint
    for old in sorted(directory.glob("model_*.pt"))[:-keep]:
        old.unlink()
    return path


class RunFolder:
    """A trainer's run folder: checkpoints under ``log_dir/checkpoints``, resumed from ``latest.pt`` by the
    trainer's own ``load``."""

    log_dir: Path

    def load(self, path: str | Path) -> None:
        raise NotImplementedError

    def save(self) -> Path:
        raise NotImplementedError

    def mine(self) -> None:
        raise NotImplementedError

    def end_iteration(self, mining, save_interval: int, target: int, last: bool = False) -> None:
        """What every trainer does after an iteration: a mining evaluation and a checkpoint when they are due
        (``self.iteration`` counts the iterations done; ``last``: the run stops here, on its time limit)."""
        if mining.enabled and self.iteration % mining.interval == 0:
            self.mine()
        if self.iteration % save_interval == 0 or self.iteration == target or last:
            self.save()

    @property
    def checkpoint_dir(self) -> Path:
        return self.log_dir / "checkpoints"

    def resume_latest(self) -> bool:
        latest = self.checkpoint_dir / "latest.pt"
        if latest.exists():
            self.load(latest)
            return True
        return False


def _score_text(score: float) -> str:
    return f"{round(score):02d}" if abs(score - round(score)) < 1e-9 else f"{score:05.2f}"


def keep_best(state: dict, directory: Path, iteration: int, score: float, keep: int = 3) -> Path | None:
    """Keep ``state`` among the ``keep`` best-scoring checkpoints in DIRECTORY (``it<iteration>_score<score>.pt``,
    e.g. ``score10`` or ``score08.75``); a newer checkpoint replaces the oldest of the lowest score when it
    scores at least that. Returns the written path, or None when the checkpoint did not qualify."""
    directory.mkdir(parents=True, exist_ok=True)
    kept = []
    for path in directory.glob("it*_score*.pt"):
        it, sc = path.stem.removeprefix("it").split("_score")
        kept.append((float(sc), int(it), path))
    kept.sort()
    if len(kept) >= keep and score < kept[0][0]:
        return None
    for _, _, old in kept[:max(0, len(kept) - keep + 1)]:  # the lowest (oldest first on ties) make way
        old.unlink()
    path = directory / f"it{iteration:06d}_score{_score_text(score)}.pt"
    tmp = path.with_suffix(".tmp")
    torch.save(state, tmp)
    tmp.replace(path)
    return path


def stored_config(log_dir: Path, config_type):
    """The typed config inside LOG_DIR/checkpoints/latest.pt, for ``--resume``."""
    from bfm.configs import from_dict

    latest = log_dir / "checkpoints" / "latest.pt"
    if not latest.exists():
        raise FileNotFoundError(f"--resume: no checkpoint at {latest}")
    state = torch.load(latest, map_location="cpu", weights_only=False)
    return from_dict(config_type, state["config"]), state


# Settings of how a run uses this machine, not of what it learns: on --resume they come from the command
# line (e.g. one update thread while another run shares the cores; how far to train), everything else
# from the checkpoint.
RUNTIME_FIELDS = ("run.torch_threads", "run.update_threads", "run.max_iterations", "run.max_wall_s")
RUNTIME_ENV_FIELDS = ("compile_tensor_ops", "nthread")


def resume_config(log_dir: Path, config_type, command_line, retake: tuple[str, ...] = ()):
    """The stored config of a run, with the command line's runtime settings; and the checkpoint state.

    ``retake`` names further sections, top-level (``"mining"``) or nested (``"env.reward"``), to take from
    the command line: a deliberate change of recipe mid-run, asked for explicitly so a plain --resume never
    alters it.
    """
    import dataclasses

    stored, state = stored_config(log_dir, config_type)
    config = retake_fields(stored, command_line, RUNTIME_FIELDS)
    if hasattr(stored, "env") and hasattr(command_line, "env"):
        env = {f: getattr(command_line.env, f) for f in RUNTIME_ENV_FIELDS}
        config = dataclasses.replace(config, env=dataclasses.replace(config.env, **env))
    return retake_fields(config, command_line, retake), state


def retake_fields(config, command_line, paths: tuple[str, ...]):
    """``config`` with the fields or sections at the dotted ``paths`` taken from ``command_line``."""
    for path in paths:
        config = _replace_at(config, path.split("."), _get_at(command_line, path))
    return config


def _get_at(config, path: str):
    value = config
    for name in path.split("."):
        if not hasattr(value, name):
            raise ValueError(f"cannot retake {path!r}: the config has no {name!r}")
        value = getattr(value, name)
    return value


def _replace_at(config, names: list[str], value):
    """``config`` with the field at ``names`` replaced (the path was checked by ``_get_at`` on the same type)."""
    import dataclasses

    if len(names) == 1:
        return dataclasses.replace(config, **{names[0]: value})
    return dataclasses.replace(config, **{names[0]: _replace_at(getattr(config, names[0]), names[1:], value)})


def save_policy_file(path: str | Path, kind: str, config, card: dict | None, **payload) -> Path:
    """A deployable policy file: its kind, format, the config that made it (``deployable``), a card and the
    model's own entries (weights, dimensions); every policy kind is written by this one function."""
    import torch

    from bfm.configs import to_dict

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"kind": kind, "format": 1, "config": to_dict(deployable(config)), **payload, "card": card or {}}, path)
    return path


def deployable(config):
    """A config as a policy file stores it: the training machine's runtime choices (compiled tensor ops,
    physics threads) reset to their defaults, so whoever loads the policy starts instantly."""
    import dataclasses

    if not hasattr(config, "env"):
        return config
    return dataclasses.replace(config, env=dataclasses.replace(config.env, compile_tensor_ops=False, nthread=None))


def load_checkpoint(path: str | Path, kinds: tuple[str, ...], what: str) -> dict:
    """A saved dict whose ``kind`` is one of ``kinds``, or a clear error naming what was expected."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no {what} checkpoint at {path}")
    data = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(data, dict) or data.get("kind") not in kinds:
        found = data.get("kind") if isinstance(data, dict) else type(data).__name__
        raise ValueError(f"{path} is not a {what} checkpoint (found kind {found!r})")
    return data


def weights_fingerprint(state_dict: dict) -> str:
    """A short content hash of a network's weights: names a teacher across re-exports of the same weights
    (file bytes would differ), so a run can tell if the file behind a path has changed since it started."""
    import hashlib

    digest = hashlib.sha256()
    for name in sorted(state_dict):
        value = state_dict[name]
        digest.update(name.encode())
        if isinstance(value, torch.Tensor):
            digest.update(value.detach().to("cpu", torch.float32).contiguous().numpy().tobytes())
    return digest.hexdigest()[:16]

