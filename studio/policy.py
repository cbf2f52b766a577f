"""What drives the studio's robot: a small Protocol per kind of model, and checkpoints found on disk.

Two kinds of model slot in:

- a *tracker* (the proxy agent, or the stand-in imitation policy a job trains): ``policy(env) -> joint
  targets (N, 23)``, the signature ``bfm.evaluation`` measures policies by. It tracks the clip; masks,
  goals, blend and λ do not reach it.
- a *latent* model (the BFM): ``encode_prior(proprio, goal, mask) -> (mu, sigma)`` and
  ``decode(proprio, z) -> action``. The studio computes z itself (``studio.control``), so composition
  and modulation work on any model with those two methods.

With neither, ``HoldReference`` holds PD targets at the reference's joints (reference-anchored zero
action) and everything says "no checkpoint loaded".

Checkpoints are torch files with the config inside, under ``checkpoints/<kind>/*.pt`` or registered by a
finished job. Each kind's loader is one dotted path in ``LOADERS``.
"""

from __future__ import annotations

import dataclasses
import importlib
from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import torch

from bfm.sim.env import TrackingEnv

NO_CHECKPOINT = "no checkpoint loaded"


@runtime_checkable
class Tracker(Protocol):
    def __call__(self, env: TrackingEnv) -> torch.Tensor: ...


@runtime_checkable
class LatentModel(Protocol):
    def encode_prior(self, proprio: torch.Tensor, goal: torch.Tensor, mask: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]: ...

    def decode(self, proprio: torch.Tensor, z: torch.Tensor) -> torch.Tensor: ...


class HoldReference:
    """No model: PD targets at the next reference frame's joints."""

    def __call__(self, env: TrackingEnv) -> torch.Tensor:
        return env.ref_next.joint_pos.clone()


@dataclasses.dataclass
class LoadedPolicy:
    """The model driving the session and where it came from."""

    kind: str  # "none", or a key of LOADERS
    model: object
    path: str | None = None

    @property
    def is_latent(self) -> bool:
        return isinstance(self.model, LatentModel)

    @property
    def label(self) -> str:
        return NO_CHECKPOINT if self.kind == "none" else f"{self.kind}: {Path(self.path).name}"


NONE = LoadedPolicy("none", HoldReference())

# kind -> "module:callable" taking a path and returning a Tracker or a LatentModel; a new kind is one line.
LOADERS: dict[str, str] = {
    "bfm": "studio.policy:load_bfm",
    "proxy": "bfm.proxy.policy:ProxyPolicy.load",
    "residual": "bfm.residual:ResidualPolicy.load",  # BFM + residual, a tracker in tracking mode
    "imitation": "studio.train_jobs:ImitationPolicy.load",
}
# Preference when the studio starts without being told which checkpoint to load.
PREFERENCE = ("bfm", "proxy", "imitation")


class BFMLatent:
    """The BFM's CVAE seen as a latent model, with the action space its trainer used."""

    def __init__(self, model, action_anchor: str, action_scale: float):
        self.model = model
        self.action_anchor = action_anchor
        self.action_scale = action_scale

    def encode_prior(self, proprio, goal, mask):
        return self.model.encode_prior(proprio, goal, mask)

    def decode(self, proprio, z):
        return self.model.decode(proprio, z)


def load_bfm(path: str | Path) -> BFMLatent:
    from bfm.foundation.policy import ACTION_ANCHOR, BFMPolicy

    policy = BFMPolicy.load(path)
    return BFMLatent(policy.model, ACTION_ANCHOR, policy.config.env.action_scale)


class CheckpointError(ValueError):
    """A checkpoint that cannot be found or loaded; the message says why."""


def resolve(dotted: str) -> Callable:
    module_name, _, attr = dotted.partition(":")
    target: object = importlib.import_module(module_name)
    for part in attr.split("."):
        target = getattr(target, part)
    return target  # type: ignore[return-value]


def load_policy(kind: str, path: str | Path) -> LoadedPolicy:
    if kind not in LOADERS:
        raise CheckpointError(f"unknown checkpoint kind '{kind}'; known: {sorted(LOADERS)}")
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"no checkpoint file at {path}")
    try:
        loader = resolve(LOADERS[kind])
    except (ImportError, AttributeError) as exc:
        raise CheckpointError(f"the {kind} loader ({LOADERS[kind]}) cannot be imported: {exc}") from exc
    try:
        model = loader(path)
    except Exception as exc:  # a bad file must not take the studio down
        raise CheckpointError(f"could not load {kind} checkpoint {path}: {exc}") from exc
    if not isinstance(model, (LatentModel, Tracker)):
        raise CheckpointError(f"{LOADERS[kind]} returned {type(model).__name__}, which is neither a tracker "
                              "(callable on the env) nor a latent model (encode_prior / decode)")
    return LoadedPolicy(kind, model, str(path))


@dataclasses.dataclass(frozen=True)
class CheckpointEntry:
    id: str
    kind: str
    path: str
    source: str  # "folder" or "job:<id>"
    size_bytes: int
    modified: float


def scan_checkpoints(root: Path, registered: list[dict] = ()) -> list[CheckpointEntry]:
    """Files under ``root/<kind>/`` for every known kind, then those that finished jobs registered."""
    found: dict[str, CheckpointEntry] = {}
    for kind in LOADERS:
        folder = root / kind
        for path in sorted(folder.glob("*.pt")) if folder.is_dir() else []:
            stat = path.stat()
            entry = CheckpointEntry(f"{kind}/{path.stem}", kind, str(path.resolve()), "folder", stat.st_size,
                                    stat.st_mtime)
            found[entry.id] = entry
    for row in registered:
        path = Path(row["path"])
        if path.is_file() and row["kind"] in LOADERS:
            stat = path.stat()
            entry = CheckpointEntry(f"job/{row['job_id']}", row["kind"], str(path.resolve()),
                                    f"job:{row['job_id']}", stat.st_size, stat.st_mtime)
            found[entry.id] = entry
    return list(found.values())


def bfm_for_jobs(loaded: LoadedPolicy, entries: list[CheckpointEntry]) -> str | None:
    """The BFM a residual job builds on: the one loaded in the session, else the newest BFM found."""
    if loaded.kind == "bfm":
        return loaded.path
    bfms = [e for e in entries if e.kind == "bfm"]
    return max(bfms, key=lambda e: e.modified).path if bfms else None


def preferred(entries: list[CheckpointEntry]) -> CheckpointEntry | None:
    """The newest checkpoint of the most capable kind present (BFM, then proxy, then imitation)."""
    for kind in PREFERENCE:
        of_kind = [e for e in entries if e.kind == kind and e.source == "folder"]
        if of_kind:
            return max(of_kind, key=lambda e: e.modified)
    return None
