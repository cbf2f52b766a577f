"""Typed configs to and from plain dicts, so a checkpoint stores the config that made it; and the run
settings every trainer shares."""

from __future__ import annotations

import contextlib
import dataclasses
import typing
from collections.abc import Iterator
from typing import Any, TypeVar

import torch

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """How long a training run goes and how it uses the machine (nested as ``run`` in each trainer's config)."""

    max_iterations: int = 100_000  # iteration count at which a run stops, over all its calls
    # Training seconds (the run's logged wall_time, evaluations left out) at which it stops, over all its calls;
    # None: no limit. Comparisons of recipes at equal training time stop on it.
    max_wall_s: float | None = None
    save_interval: int = 25  # iterations between checkpoints (latest.pt and a numbered model_*.pt)
    torch_threads: int = 1  # while collecting
    update_threads: int = 2  # during the update nothing else runs, so the matmuls get every core
    # The rollouts' network passes, between physics steps (whose threads wait then); None: update_threads.
    # Two threads take the BFM's and its teacher's passes at N=256 from 18 to 12 ms (measured, 2 cores).
    inference_threads: int | None = None
    seed: int = 0  # seeds the networks' initialisation, the trainer's own draws and the mining evaluation's worlds

    def out_of_time(self, wall_time: float) -> bool:
        return self.max_wall_s is not None and wall_time >= self.max_wall_s

    def inference(self) -> contextlib.AbstractContextManager:
        """Torch's thread count for a rollout's network pass, the collection's count again after it."""
        return torch_threads(self.update_threads if self.inference_threads is None else self.inference_threads)


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Torch's intra-op thread count set to ``count`` inside the block (switching costs well under 1 us)."""
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def to_dict(config: Any) -> dict:
    return dataclasses.asdict(config)


def from_dict(cls: type[T], data: dict) -> T:
    """Rebuild a (nested) dataclass from ``to_dict`` output; unknown keys are an error, missing ones default.

    Stored configs of an older layout load too: keys that have since moved one level down into a section
    (the run settings into ``run``) are moved there when the stored dict has no such section."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    data = _fold_moved_keys(cls, hints, fields, data)
    unknown = set(data) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown config keys {sorted(unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint) and isinstance(value, dict):
            kwargs[name] = from_dict(hint, value)
        elif isinstance(value, list) and typing.get_origin(hint) is tuple:
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)


def _fold_moved_keys(cls: type, hints: dict, fields: dict, data: dict) -> dict:
    """``data`` with its top-level keys that belong to an absent nested section moved into that section."""
    unknown = set(data) - set(fields)
    if not unknown:
        return data
    data = dict(data)
    for name in fields:
        hint = hints[name]
        if name in data or not dataclasses.is_dataclass(hint):
            continue
        moved = unknown & {f.name for f in dataclasses.fields(hint)}
        if moved:
            # Start from the field's default section, so a trainer's own defaults (e.g. two torch threads)
            # fill what the old layout did not store.
            default = fields[name].default
            section = to_dict(default) if dataclasses.is_dataclass(default) else {}
            data[name] = {**section, **{key: data.pop(key) for key in sorted(moved)}}
            unknown -= moved
    return data
