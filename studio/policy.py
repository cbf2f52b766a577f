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

Checkpoints are torch files with their kind and config inside, under ``checkpoints/<folder>/*.pt`` or
registered by a finished job; a file is listed by the kind it stores (``STORED_KINDS``), never by its name
or its time. Each kind's loader is one dotted path in ``LOADERS``. The last model loaded is remembered
in the studio's state folder (``remember``, ``recalled``) so a restart loads it again.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
from collections.abc import Callable
from pathlib import Path
from typing import Protocol, runtime_checkable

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
    clips: tuple[str, ...] = ()  # the clips it learned, as its file's card names them

    @property
    def is_latent(self) -> bool:
        return isinstance(self.model, LatentModel)

    @property
    def label(self) -> str:
        if self.kind == "none":
            return NO_CHECKPOINT
        learned = f" (learned {', '.join(self.clips[:2])})" if self.kind == "residual" and self.clips else ""
        return f"{self.kind}: {Path(self.path).name}{learned}"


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
    """The BFM's deployed path (its prior and decoder, folded for inference: ``FoldedBFM``) seen as a latent
    model, with the action space its trainer used."""

    def __init__(self, model, action_anchor: str, action_scale: float):
        self.model = model
        self.action_anchor = action_anchor
        self.action_scale = action_scale
        # the rate of the goal it reads beside the goal (None: none; CVAEConfig.goal_rate_kind)
        self.goal_rate_kind = model.config.goal_rate_kind if hasattr(model, "config") else None

    def encode_prior(self, proprio, goal, mask):
        return self.model.encode_prior(proprio, goal, mask)

    def decode(self, proprio, z):
        return self.model.decode(proprio, z)


def load_bfm(path: str | Path) -> BFMLatent:
    from bfm.foundation.cvae import FoldedBFM
    from bfm.foundation.policy import ACTION_ANCHOR, BFMPolicy

    policy = BFMPolicy.load(path)
    return BFMLatent(FoldedBFM(policy.model), ACTION_ANCHOR, policy.config.env.action_scale)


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
    return LoadedPolicy(kind, model, str(path), stored_clips(path))


# The kind a file says it is (the "kind" its saver wrote) -> the studio's kind; anything else (a trainer's
# resumable state, a learner file, a teacher's critic) is not a model to drive the robot and is not listed.
STORED_KINDS = {"bfm.cvae": "bfm", "bfm.proxy": "proxy", "bfm.residual": "residual", "studio.imitation": "imitation"}


@dataclasses.dataclass(frozen=True)
class CheckpointEntry:
    id: str
    kind: str
    path: str
    source: str  # "folder" or "job:<id>"
    size_bytes: int
    modified: float
    clips: tuple[str, ...] = ()  # the clips it learned (its card's), where it names them


_HEADER_CACHE: dict[tuple[str, int, int], tuple[str | None, tuple[str, ...]]] = {}


def _stored_header(path: Path) -> tuple[str | None, tuple[str, ...]]:
    """The studio kind of a checkpoint file and the clips its card names, read from the file itself
    (cached by path, size and time); kind None for a file that is not a model the studio loads."""
    stat = Path(path).stat()
    key = (str(path), stat.st_size, stat.st_mtime_ns)
    if key not in _HEADER_CACHE:
        found, clips = None, ()
        try:  # weights_only and mmap: reads the small header dict, runs no pickled code
            data = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
        except Exception:
            data = None
        if isinstance(data, dict):
            found = data.get("kind")
            card = data.get("card")
            named = card.get("clips") if isinstance(card, dict) else None
            if isinstance(named, (list, tuple)) and all(isinstance(c, str) for c in named):
                clips = tuple(named)
        if len(_HEADER_CACHE) > 1000:
            _HEADER_CACHE.clear()
        _HEADER_CACHE[key] = (STORED_KINDS.get(found) if isinstance(found, str) else None, clips)
    return _HEADER_CACHE[key]


def stored_kind(path: Path) -> str | None:
    """The studio kind stored in a checkpoint file; None for a file that is not a model the studio loads."""
    return _stored_header(path)[0]


def stored_clips(path: Path) -> tuple[str, ...]:
    """The clips a checkpoint's card says it learned (empty when it names none)."""
    return _stored_header(path)[1]


def scan_checkpoints(root: Path | None, registered: list[dict] = ()) -> list[CheckpointEntry]:
    """Model files under ``root`` (one folder deep; None: no folder), each with the kind stored in it, then
    those that finished jobs registered. Ids are the path under ``root`` without ``.pt`` (``bfm/bfm``)."""
    found: dict[str, CheckpointEntry] = {}
    paths = sorted(root.glob("*/*.pt")) + sorted(root.glob("*.pt")) if root is not None and root.is_dir() else []
    for path in paths:
        kind = stored_kind(path)
        if kind is None:
            continue
        stat = path.stat()
        entry_id = path.relative_to(root).with_suffix("").as_posix()
        found[entry_id] = CheckpointEntry(entry_id, kind, str(path.resolve()), "folder", stat.st_size, stat.st_mtime,
                                          stored_clips(path))
    for row in registered:
        path = Path(row["path"])
        if path.is_file() and row["kind"] in LOADERS:
            stat = path.stat()
            entry = CheckpointEntry(f"job/{row['job_id']}", row["kind"], str(path.resolve()),
                                    f"job:{row['job_id']}", stat.st_size, stat.st_mtime, stored_clips(path))
            found[entry.id] = entry
    return list(found.values())


def _canonical_first(entry: CheckpointEntry) -> tuple:
    """Within a kind: the file named for its folder (``bfm/bfm.pt``, ``proxy/proxy.pt``), then by id."""
    folder, _, stem = entry.id.rpartition("/")
    return (stem != folder, entry.id)


def preferred(entries: list[CheckpointEntry], remembered: str | None = None) -> CheckpointEntry | None:
    """The checkpoint to start with: the one last loaded (``remembered``, an id or a path) while it is still
    listed, else the most capable kind present (BFM, proxy, imitation), its canonical file first. Never
    by modification time: after a clone every file has the time of the checkout."""
    if remembered:
        again = next((e for e in entries if remembered in (e.id, e.path)), None)
        if again is not None:
            return again
    for kind in PREFERENCE:
        of_kind = sorted((e for e in entries if e.kind == kind and e.source == "folder"), key=_canonical_first)
        if of_kind:
            return of_kind[0]
    return None


def residuals_for(entries: list[CheckpointEntry], clip: str) -> list[CheckpointEntry]:
    """The residual policies that learned ``clip``, newest first: the models that perform it."""
    learned = [e for e in entries if e.kind == "residual" and clip in e.clips]
    return sorted(learned, key=lambda e: e.modified, reverse=True)


def bfm_for_jobs(loaded: LoadedPolicy, entries: list[CheckpointEntry]) -> str | None:
    """The BFM a residual job builds on: the one loaded in the session, else the preferred BFM found."""
    if loaded.kind == "bfm":
        return loaded.path
    best = preferred([e for e in entries if e.kind == "bfm"])
    return best.path if best else None


LAST_LOADED = "last_checkpoint.json"


def remember(state_dir: Path, loaded: LoadedPolicy) -> None:
    """Write which model is loaded (or that none is) where the next start reads it."""
    state_dir.mkdir(parents=True, exist_ok=True)
    tmp = state_dir / f".{LAST_LOADED}.tmp"
    tmp.write_text(json.dumps({"kind": loaded.kind, "path": loaded.path}))
    tmp.replace(state_dir / LAST_LOADED)


def recalled(state_dir: Path) -> dict | None:
    """What ``remember`` wrote: {"kind", "path"} (path None: no model), or None when nothing usable."""
    try:
        data = json.loads((state_dir / LAST_LOADED).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("kind"), str) else None
