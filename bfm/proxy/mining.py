"""Hard-negative mining and motion filtering (paper III.C).

Periodically every training clip is tracked from its start; a clip the policy fails gets its sampling
weight multiplied up, a tracked one down. Once the success rate over the whole set stops improving, clips
that have failed ``filter_after_failures`` evaluations in a row, without following more of the clip over
those evaluations, are filtered: their weight goes to zero and they are recorded (name, iteration, last
metrics) - never dropped silently.
"""

from __future__ import annotations

import dataclasses
import math

import torch

from bfm.evaluation import EvalResult
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig

CARRIED_ITERATION = -1  # a FilteredClip's iteration when it was carried over from an earlier run


def _finite_or_none(value: float | None) -> float | None:
    # Checkpoints written before carried filters recorded None stored NaN there.
    return None if value is None or math.isnan(value) else value


@dataclasses.dataclass
class FilteredClip:
    clip: str
    iteration: int
    consecutive_failures: int
    last_mpkpe_mm: float | None  # None for a carried filter: this run never saw it fail (JSON null, not NaN)


class HardNegativeMiner:
    def __init__(self, config: MiningConfig, library: MotionLibrary):
        self.config = config
        self.library = library
        self.consecutive_failures = torch.zeros(library.num_clips, dtype=torch.long)
        self.history: list[dict] = []  # one entry per evaluation
        self.best_success = -1.0
        self.evals_since_best = 0
        self.filtered: list[FilteredClip] = []
        unknown = [n for n in config.carried_filters if n not in library.names]
        if unknown:
            raise KeyError(f"carried filters name unknown clips {unknown}; the library has {library.names}")
        self._carry_filters()
        self.library.set_enabled(self.enabled_clips)

    def _carry_filters(self) -> None:
        present = {f.clip for f in self.filtered}
        self.filtered.extend(FilteredClip(name, CARRIED_ITERATION, 0, None)
                             for name in self.config.carried_filters if name not in present)

    @property
    def enabled_clips(self) -> torch.Tensor:
        filtered = {f.clip for f in self.filtered}
        return torch.tensor([name not in filtered for name in self.library.names])

    def update(self, result: EvalResult, iteration: int) -> list[FilteredClip]:
        """Apply one evaluation: reweight clips; filter persistent failures on a plateau. Returns new filters."""
        by_name = {c.clip: c for c in result.clips}
        # The share of a clip's worlds tracked to the end: 0 or 1 with one world per clip (eval_repeats).
        tracked_share = torch.tensor([by_name[n].success for n in self.library.names], dtype=torch.float32)
        failed = tracked_share < 0.5
        enabled = self.enabled_clips
        self.consecutive_failures = torch.where(failed, self.consecutive_failures + 1,
                                                torch.zeros_like(self.consecutive_failures))
        c = self.config
        self.library.update_weights(1.0 - tracked_share, up=c.up, down=c.down, floor=c.min_weight,
                                    ceiling=c.max_weight)
        success = float(tracked_share[enabled].mean()) if enabled.any() else 0.0
        if success > self.best_success + c.plateau_tolerance:
            self.best_success, self.evals_since_best = success, 0
        else:
            self.evals_since_best += 1
        new: list[FilteredClip] = []
        if self.evals_since_best >= c.plateau_patience and self.best_success >= c.filter_min_success:
            for i, name in enumerate(self.library.names):
                if (enabled[i] and self.consecutive_failures[i] >= c.filter_after_failures
                        and not self._still_learning(name, by_name[name].tracked)):
                    new.append(FilteredClip(name, iteration, int(self.consecutive_failures[i]),
                                            by_name[name].metrics["mpkpe"]))
            # the worst first, and never more than a share of the set at once
            new.sort(key=lambda f: -f.last_mpkpe_mm)
            new = new[: int(c.max_filter_fraction * int(enabled.sum()))]
            self.filtered.extend(new)
        self.library.set_enabled(self.enabled_clips)
        self.history.append({
            "iteration": iteration, "success_rate": success,
            "failed": [n for n, f in zip(self.library.names, failed.tolist(), strict=True) if f],
            "weights": dict(zip(self.library.names, self.library.weights.tolist(), strict=True)),
            "mpkpe_mm": result.mean("mpkpe"),
            "tracked": {n: by_name[n].tracked for n in self.library.names},
        })
        return new

    def _still_learning(self, name: str, tracked_now: float) -> bool:
        """Whether a failing clip's tracked share rose over its last ``filter_after_failures`` evaluations
        (this one included) by more than the margin, first half against second. Evaluations from before
        the tracked share was recorded give no evidence either way, so the clip is kept until there are
        enough."""
        c = self.config
        if c.filter_progress_margin is None:
            return False
        window = c.filter_after_failures
        past = [h.get("tracked", {}).get(name) for h in self.history[-(window - 1):]] if window > 1 else []
        values = past + [tracked_now]
        if len(values) < max(window, 2) or any(v is None for v in values):
            return True
        half = len(values) // 2
        early, late = values[:half], values[half:]
        return sum(late) / len(late) - sum(early) / len(early) > c.filter_progress_margin

    def state_dict(self) -> dict:
        return {
            "weights": self.library.weights.clone(), "consecutive_failures": self.consecutive_failures.clone(),
            "history": self.history, "best_success": self.best_success, "evals_since_best": self.evals_since_best,
            "filtered": [dataclasses.asdict(f) for f in self.filtered], "clip_names": list(self.library.names),
        }

    def restore_weights(self, state: dict) -> None:
        """The clips' sampling weights and failure streaks from a stored state (``clip_names``, ``weights``,
        ``consecutive_failures``): all a policy file's card keeps of the mining."""
        stored = list(state["clip_names"])
        missing = [name for name in stored if name not in self.library.names]
        if missing:
            raise ValueError(f"the checkpoint's clips {missing} are not in the library; resume with the same split")
        # Clips the library has gained since (a standing clip) start at weight 1 with no failures.
        index = torch.tensor([self.library.clip_index(name) for name in stored], dtype=torch.long)
        weights = torch.ones_like(self.library.weights)
        weights[index] = torch.as_tensor(state["weights"]).to(weights.dtype)
        failures = torch.zeros_like(self.consecutive_failures)
        failures[index] = torch.as_tensor(state["consecutive_failures"]).to(failures.dtype)
        # clamped: a resumed run may have been given new bounds
        self.library.weights = weights.clamp(self.config.min_weight, self.config.max_weight)
        self.consecutive_failures = failures

    def load_state_dict(self, state: dict) -> None:
        self.restore_weights(state)
        self.history = list(state["history"])
        self.best_success = state["best_success"]
        self.evals_since_best = state["evals_since_best"]
        # A filter is a judgement under the schedule it was made with: after a resume with a stricter one
        # (more consecutive failures needed), clips filtered on fewer come back into the training set.
        self.filtered = [FilteredClip(**{**f, "last_mpkpe_mm": _finite_or_none(f["last_mpkpe_mm"])})
                         for f in state["filtered"]
                         if f["consecutive_failures"] >= self.config.filter_after_failures
                         or f["clip"] in self.config.carried_filters]
        self._carry_filters()
        # A clip this schedule re-admits (no longer carried, or filtered on fewer failures than it asks)
        # starts its failure streak afresh: it kept failing while filtered, since filtered clips are still
        # evaluated, and the old streak would filter it again at the first evaluation (seen at 20700).
        # It comes back at the top weight, where failing had put it: its stored weight is a disabled clip's
        # zero, and the floor that clamps to gave each jog re-admitted at iteration 22350 2% of the resets.
        still_filtered = {f.clip for f in self.filtered}
        for entry in state["filtered"]:
            if entry["clip"] not in still_filtered:
                index = self.library.clip_index(entry["clip"])
                self.consecutive_failures[index] = 0
                self.library.weights[index] = self.config.max_weight
        self.library.set_enabled(self.enabled_clips)
