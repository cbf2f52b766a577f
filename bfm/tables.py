"""The paper's evaluation tables on our data (Tables III and IV), and the composition sweep (V.C).

Table III: VR teleoperation and motion tracking (MPJPE, MPKPE, E_lin, E_ang); Table IV: locomotion
(E_lin,xy, E_ang,z). Rows: the proxy, a specialist per task (distilled under that task's fixed mask),
a HOVER-style policy (its two-stage mask), the BFM architecture trained by RL from scratch, the BFM, and
for tracking the BFM with behaviour modulation at each lambda. Columns: the training split, the test split
and a held-out set of clips no model saw (the retargeted human captures). Every cell is the evaluation
runner of ``bfm.evaluation`` (each clip from its start to its end or to the 0.5 m failure), so every row
is measured the same way. A model that is not given (not trained yet) gets a row that says so, never a
number.
"""

from __future__ import annotations

import csv
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from bfm.evaluation import EvalResult, evaluate, fallen, make_eval_env
from bfm.metrics import METRIC_NAMES
from bfm.motion.library import MotionLibrary


@dataclasses.dataclass(frozen=True)
class TableModels:
    """Policy files per row; an empty path marks a model that is not trained yet."""

    proxy: str = "checkpoints/proxy/proxy.pt"
    bfm: str = "checkpoints/bfm/bfm.pt"
    bfm_matched: str = ""  # the BFM's recipe trained from scratch to the baselines' budget (train_baselines.sh)
    specialist_tracking: str = ""
    specialist_vr: str = ""
    specialist_locomotion: str = ""
    hover: str = ""
    scratch: str = ""  # the BFM architecture trained with PPO (bfm train bfm-scratch)


@dataclasses.dataclass(frozen=True)
class TablesConfig:
    models: TableModels = TableModels()
    lambdas: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0)
    sets: tuple[str, ...] = ("train", "test", "heldout")
    heldout_dir: str = ""  # default: the retargeted human clips in the asset cache
    # The held-out clips (2-4 minutes each) judged in windows of SECONDS starting each STRIDE s, each from its
    # reference state: the share of windows tracked to their end separates methods that all fall within
    # minutes of a whole clip. None: whole clips.
    heldout_windows: tuple[float, float] | None = (10.0, 5.0)
    randomize: bool = False  # Table II randomisation on in every evaluation
    max_seconds: float | None = None  # judge long clips on their first part only (quick tables)


@dataclasses.dataclass(frozen=True)
class Row:
    section: str
    method: str
    model: str  # a TableModels field
    mode: str
    lam: float = 0.0


TABLE3_METRICS = ("mpjpe", "mpkpe", "e_lin", "e_ang")
TABLE4_METRICS = ("e_lin_xy", "e_ang_z")
METRIC_TITLES = {"mpjpe": "MPJPE (rad)", "mpkpe": "MPKPE (mm)", "e_lin": "E_lin (m/s)", "e_ang": "E_ang (rad/s)",
                 "e_lin_xy": "E_lin,xy (m/s)", "e_ang_z": "E_ang,z (rad/s)", "success": "success",
                 "tracked": "tracked"}
SET_TITLES = {"train": "train split", "test": "test split", "heldout": "held-out (human, unseen)"}


def table3_rows(lambdas: tuple[float, ...]) -> list[Row]:
    rows = [Row("", "Proxy agent", "proxy", "tracking")]
    for section, mode in (("VR teleoperation", "vr"), ("Motion tracking", "tracking")):
        rows += [Row(section, "Specialist", f"specialist_{mode}", mode), Row(section, "HOVER-style", "hover", mode),
                 Row(section, "BFM (RL from scratch)", "scratch", mode),
                 Row(section, "BFM, baselines' budget", "bfm_matched", mode), Row(section, "BFM", "bfm", mode)]
    rows += [Row("Motion tracking", f"BFM, lambda = {lam:g}", "bfm", "tracking", lam) for lam in lambdas]
    return rows


def table4_rows() -> list[Row]:
    return [Row("Locomotion", "Specialist", "specialist_locomotion", "locomotion"),
            Row("Locomotion", "HOVER-style", "hover", "locomotion"),
            Row("Locomotion", "BFM (RL from scratch)", "scratch", "locomotion"),
            Row("Locomotion", "BFM, baselines' budget", "bfm_matched", "locomotion"),
            Row("Locomotion", "BFM", "bfm", "locomotion")]


def load_row_policy(row: Row, path: str):
    if row.model == "proxy":
        from bfm.proxy.policy import ProxyPolicy

        return ProxyPolicy.load(path)
    from bfm.foundation.policy import BFMPolicy

    return BFMPolicy.load(path).with_mode(row.mode).with_modulation(row.lam)


def set_library(name: str, heldout_dir: str, heldout_windows: tuple[float, float] | None = None) -> MotionLibrary:
    if name in ("train", "test"):
        return MotionLibrary.from_split(name)
    if name == "heldout":
        if heldout_dir:
            library = MotionLibrary.from_split("all", heldout_dir)
        else:
            from bfm.retarget.human_set import human_clip_paths

            library = MotionLibrary.from_files(human_clip_paths())
        return library.windowed(*heldout_windows) if heldout_windows else library
    raise ValueError(f"unknown evaluation set '{name}': use train, test or heldout")


class TableBuilder:
    """Evaluates each (model, mode, lambda, set) once and lays the results out as the paper's tables."""

    def __init__(self, config: TablesConfig, libraries: dict[str, MotionLibrary] | None = None):
        self.config = config
        self.libraries = libraries if libraries is not None else {
            s: set_library(s, config.heldout_dir, config.heldout_windows) for s in config.sets}
        self.results: dict[tuple, EvalResult | None] = {}
        self._policies: dict[tuple, object] = {}

    def path_of(self, row: Row) -> str:
        return getattr(self.config.models, row.model)

    def cell(self, row: Row, set_name: str) -> EvalResult | None:
        key = (row.model, row.mode, row.lam, set_name)
        if key not in self.results:
            path = self.path_of(row)
            if not path:
                self.results[key] = None
            else:
                pkey = (row.model, row.mode, row.lam)
                if pkey not in self._policies:
                    if not Path(path).exists():
                        raise FileNotFoundError(f"{row.method} ({row.model}): no policy file at {path}")
                    self._policies[pkey] = load_row_policy(row, path)
                policy = self._policies[pkey]
                library = self.libraries[set_name]
                # locomotion follows a velocity, not the clip's positions: it fails by falling (Table IV)
                locomotion = row.mode == "locomotion"
                env = make_eval_env(library, policy.config.env, randomize=self.config.randomize,
                                    **({"success_distance": float("inf")} if locomotion else {}))
                self.results[key] = evaluate(policy, env, max_seconds=self.config.max_seconds,
                                             failure=fallen if locomotion else None)
                env.close()
        return self.results[key]

    def table(self, rows: list[Row], metrics: tuple[str, ...]) -> list[dict]:
        out = []
        for row in rows:
            for set_name in self.config.sets:
                result = self.cell(row, set_name)
                entry = {"section": row.section, "method": row.method, "model": row.model, "mode": row.mode,
                         "lambda": row.lam, "set": set_name, "trained": result is not None}
                if result is not None:
                    entry["success"] = result.success_rate
                    entry["tracked"] = result.tracked_share
                    entry.update({m: result.mean(m) for m in metrics})
                    # per clip (or window), for comparisons paired over clips (bfm.claims)
                    entry["clips"] = {c.clip: {"success": c.success, "tracked": c.tracked,
                                               **{m: c.metrics[m] for m in metrics}} for c in result.clips}
                out.append(entry)
        return out


def provenance(config: TablesConfig) -> dict[str, dict]:
    """Per model file: what its card says (iterations, samples, the teacher it was distilled from), plus
    the proxy's own weights fingerprint, so a table shows whether its rows share a teacher and a budget."""
    from bfm.checkpoints import load_checkpoint
    from bfm.foundation.policy import CHECKPOINT_KIND
    from bfm.proxy.policy import ProxyPolicy

    out = {}
    for field in dataclasses.fields(config.models):
        path = getattr(config.models, field.name)
        if not path or not Path(path).exists():
            continue
        if field.name == "proxy":
            out[field.name] = {"path": path, "fingerprint": ProxyPolicy.load(path).fingerprint}
        else:
            card = load_checkpoint(path, (CHECKPOINT_KIND, CHECKPOINT_KIND + ".train"), "BFM").get("card", {})
            out[field.name] = {"path": path, **{k: card[k] for k in ("iteration", "env_steps", "teacher") if k in card}}
    return out


def provenance_note(models: dict[str, dict]) -> str:
    """One markdown line per model, and a warning when distilled rows name different teachers."""
    lines = []
    for name, info in models.items():
        teacher = info.get("teacher")
        teacher_text = (f"teacher {teacher['path']} ({teacher['fingerprint']})" if isinstance(teacher, dict)
                        else f"teacher {teacher}" if teacher else "")
        parts = [info["path"]] + ([f"weights {info['fingerprint']}"] if "fingerprint" in info else []) + (
            [f"{info['env_steps'] / 1e6:.2f} M samples"] if "env_steps" in info else []) + (
            [teacher_text] if teacher_text else [])
        lines.append(f"- {name}: " + ", ".join(parts))
    teachers = {info["teacher"]["fingerprint"] for info in models.values() if isinstance(info.get("teacher"), dict)}
    if len(teachers) > 1:
        lines.append(f"- **warning**: the distilled rows come from {len(teachers)} different teachers")
    return "\nModels:\n" + "\n".join(lines) + "\n" if lines else ""


def _fmt(metric: str, value: float) -> str:
    if metric == "mpkpe":
        return f"{value:.1f}"
    return f"{value:.2f}" if metric in ("success", "tracked") else f"{value:.3f}"


def to_markdown(entries: list[dict], metrics: tuple[str, ...], sets: tuple[str, ...], title: str) -> str:
    cols = ("success", "tracked") + metrics
    head = "| method | " + " | ".join(f"{SET_TITLES.get(s, s)}: {METRIC_TITLES[m]}" for s in sets for m in cols) + " |"
    lines = [f"### {title}", "", head, "|" + "---|" * (1 + len(sets) * len(cols))]
    section = None
    by_row: dict[tuple, dict[str, dict]] = {}
    for e in entries:
        by_row.setdefault((e["section"], e["method"]), {})[e["set"]] = e
    for (sec, method), cells in by_row.items():
        if sec != section and sec:
            lines.append(f"| **{sec}** |" + " |" * (len(sets) * len(cols)))
        section = sec
        values = []
        for s in sets:
            e = cells[s]
            values += [_fmt(m, e[m]) if e["trained"] else "not trained" for m in cols]
        lines.append(f"| {method} | " + " | ".join(values) + " |")
    return "\n".join(lines) + "\n"


def write_tables(builder: TableBuilder, output: Path, command: str = "") -> list[Path]:
    output.mkdir(parents=True, exist_ok=True)
    cfg = builder.config
    written = []
    models = provenance(cfg)
    everything = {"models": models}
    for name, rows, metrics, title in (
        ("table3", table3_rows(cfg.lambdas), TABLE3_METRICS, "Table III: VR teleoperation and motion tracking"),
        ("table4", table4_rows(), TABLE4_METRICS, "Table IV: locomotion (velocity tracking)"),
    ):
        entries = builder.table(rows, metrics)
        everything[name] = entries
        md = to_markdown(entries, metrics, cfg.sets, title)
        note = (f"\nMade by `{command}`. " if command else "\n") + (
            "Each clip from its start to its end or to the 0.5 m mean-link-distance failure (locomotion: until "
            "the root falls below 0.6 of the reference root's height, since a velocity command does not ask for "
            "the clip's positions); randomisation "
            + ("on" if cfg.randomize else "off")
            + (f"; clips judged on their first {cfg.max_seconds:g} s" if cfg.max_seconds else "") + ".\n")
        (output / f"{name}.md").write_text(md + note + provenance_note(models))
        with open(output / f"{name}.csv", "w", newline="") as f:
            fields = ["section", "method", "model", "mode", "lambda", "set", "trained", "success", "tracked", *metrics]
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            for e in entries:
                writer.writerow({k: e.get(k, "") for k in fields})
        written += [output / f"{name}.md", output / f"{name}.csv"]
    (output / "tables.json").write_text(json.dumps({"config": dataclasses.asdict(cfg), **everything}, indent=2))
    written.append(output / "tables.json")
    return written


# --- composition sweep ------------------------------------------------------------------------------
# A world's score ends at its first frame past this mean link distance, as in the evaluation runner.
COMPOSE_FAILURE_MM = 500.0


@torch.no_grad()
def composition_sweeps(policy, library: MotionLibrary, clips: list[str] | tuple[str, ...], mode_a: str, mode_b: str,
                       alphas: np.ndarray, seconds: float | None = None) -> dict:
    """Track each clip from its start with z = (1 - alpha) mu(s, g m_A) + alpha mu(s, g m_B), one world per
    (clip, alpha), all in one batch. Per clip and alpha: ``tracked``, the share of the clip's steps followed
    before the first frame past 0.5 m mean link distance (1 when tracked to its end), and the paper's errors
    averaged over those steps (randomisation off, no resets)."""
    from bfm.foundation.latent import LatentRule
    from bfm.foundation.modes import mode_mask
    from bfm.rollout import run_rollout
    from bfm.sim.env import TrackingEnv
    from bfm.sim.randomization import RandomizationConfig

    alphas = np.asarray(alphas, dtype=np.float32)
    if alphas.ndim != 1 or len(alphas) == 0 or (alphas < 0).any() or (alphas > 1).any():
        raise ValueError("alphas must be a non-empty list of numbers in [0, 1]")
    clips = list(dict.fromkeys(clips))
    if not clips:
        raise ValueError("name at least one clip")
    chosen = MotionLibrary([library.clips[library.clip_index(name)] for name in clips])
    n_alpha, n = len(alphas), len(clips) * len(alphas)
    cfg = dataclasses.replace(policy.config.env, num_envs=n, randomization=RandomizationConfig.off(),
                              termination_distance=1.0e9,
                              termination_curriculum=dataclasses.replace(policy.config.env.termination_curriculum,
                                                                         enabled=False))
    env = TrackingEnv(cfg, chosen)
    clip_of_world = torch.arange(len(clips)).repeat_interleave(n_alpha)
    env.reset_to(torch.arange(n), clip_of_world, torch.zeros(n))
    durations = [float(d) if seconds is None else min(seconds, float(d)) for d in chosen.duration]
    clip_steps = torch.tensor([max(1, int(d / env.dt)) for d in durations])  # (clips,)
    rule = LatentRule(torch.as_tensor(mode_mask(mode_a)), torch.as_tensor(mode_mask(mode_b)),
                      torch.as_tensor(alphas).repeat(len(clips)))
    record = run_rollout(policy.model, env, rule, int(clip_steps.max()))
    env.close()
    steps = clip_steps[clip_of_world]  # (N,)
    in_clip = torch.arange(len(record.terminated)).unsqueeze(1) < steps  # (T, N): worlds of shorter clips stop
    failed = (record.errors["mpkpe"] > COMPOSE_FAILURE_MM) & in_clip
    alive = ((torch.cumsum(failed.int(), 0) - failed.int()) == 0) & in_clip
    weights = alive.float()
    per_clip = []
    for c, name in enumerate(clips):
        worlds = slice(c * n_alpha, (c + 1) * n_alpha)
        w = weights[:, worlds]
        entry = {"clip": name, "seconds": durations[c], "steps": int(clip_steps[c])}
        for metric in METRIC_NAMES:
            entry[metric] = ((record.errors[metric][:, worlds] * w).sum(0) / w.sum(0).clamp_min(1)).tolist()
        entry["tracked"] = (w.sum(0) / clip_steps[c]).clamp(max=1.0).tolist()
        per_clip.append(entry)
    return {"mode_a": mode_a, "mode_b": mode_b, "alphas": alphas.tolist(), "failure_mm": COMPOSE_FAILURE_MM,
            "clips": per_clip}


def composition_sweep(policy, library: MotionLibrary, clip: str, mode_a: str, mode_b: str,
                      alphas: np.ndarray, seconds: float | None = None) -> dict:
    """``composition_sweeps`` on one clip, as one flat record (clip, modes, alphas, errors, tracked)."""
    sweeps = composition_sweeps(policy, library, [clip], mode_a, mode_b, alphas, seconds)
    return {"mode_a": mode_a, "mode_b": mode_b, "alphas": sweeps["alphas"], "failure_mm": sweeps["failure_mm"],
            **sweeps["clips"][0]}


def plot_sweep(sweep: dict, path: Path) -> Path:
    """Tracking error (MPKPE) and share of the clip tracked against alpha, one line per clip, side by side;
    ``sweep`` from ``composition_sweeps`` or ``composition_sweep``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    clips = sweep["clips"] if "clips" in sweep else [sweep]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8 + 0.25 * ((len(clips) + 1) // 2)))
    for entry in clips:
        label = f"{entry['clip']} ({entry['seconds']:.1f} s)"
        ax[0].plot(sweep["alphas"], entry["mpkpe"], "o-", ms=4, label=label)
        ax[1].plot(sweep["alphas"], entry["tracked"], "o-", ms=4, label=label)
    ax[0].set_xlabel(f"alpha (0: {sweep['mode_a']}, 1: {sweep['mode_b']})")
    ax[0].set_ylabel("MPKPE (mm) over the steps tracked")
    ax[1].set_xlabel(f"alpha (0: {sweep['mode_a']}, 1: {sweep['mode_b']})")
    ax[1].set_ylabel(f"share of the clip tracked (< {sweep['failure_mm'] / 1000:g} m)")
    ax[1].set_ylim(0, 1.05)
    handles, labels = ax[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8, loc="lower center", ncol=min(len(clips), 2), frameon=False)
    fig.suptitle("Composition sweep: z = (1 - alpha) mu(s, g m_A) + alpha mu(s, g m_B), each clip from its start")
    fig.tight_layout(rect=(0, 0.06 * ((len(clips) + 1) // 2), 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
