"""Figures from training logs: learning curves of a run (progress.jsonl, mining.jsonl)."""

from __future__ import annotations

import json
from pathlib import Path


def read_jsonl(path: Path) -> list[dict]:
    """Rows of a log; after a resume from an earlier checkpoint, the rows it superseded are dropped."""
    if not path.exists():
        return []
    rows: list[dict] = []
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        row = json.loads(line)
        if "iteration" in row:
            while rows and rows[-1].get("iteration", -1) >= row["iteration"]:
                rows.pop()
        rows.append(row)
    return rows


def _smooth(values, k=10):
    out, acc = [], []
    for v in values:
        acc.append(v)
        acc = acc[-k:]
        finite = [a for a in acc if a == a]
        out.append(sum(finite) / len(finite) if finite else float("nan"))
    return out


def _last_finite(values: list[float], upto: int | None = None) -> float | None:
    """The last value that is not NaN (of the first ``upto + 1``), or None."""
    return next((v for v in reversed(values[: None if upto is None else upto + 1]) if v == v), None)


# "Early" in a run's summary: this share of its samples (the paper's residual claim is about early training).
EARLY_FRACTION = 0.25


def compare_runs(runs: list[Path], labels: list[str], output: Path, title: str = "") -> tuple[Path, dict]:
    """Mean keypoint deviation (mean link distance over the tracked bodies) and mean episode length over
    samples for several runs side by side, and where runs evaluated their clip (``evals.jsonl`` of residual
    runs) the share of it tracked and the MPKPE at each evaluation: the paper's residual-learning-versus-scratch
    figure. Returns the PNG and a summary (per run: samples, final, best and early values, the samples to the
    first evaluation that tracked the clip to its end)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(labels) != len(runs):
        raise ValueError(f"{len(runs)} runs but {len(labels)} labels")
    evals = {run: read_jsonl(run / "evals.jsonl") if (run / "evals.jsonl").exists() else [] for run in runs}
    panels = 4 if any(evals.values()) else 2
    fig, axes = plt.subplots(1, panels, figsize=(5 * panels, 3.6), dpi=110)
    summary = {}
    for run, label in zip(runs, labels, strict=True):
        rows = read_jsonl(run / "progress.jsonl")
        if not rows:
            raise FileNotFoundError(f"no progress.jsonl in {run}")
        steps = [r["env_steps"] / 1e6 for r in rows]
        # iterations without a finished episode are a (re)start's transient: every world fresh from the
        # reference, so their deviation is near zero; they are left out of the curve and the best value
        dev = _smooth([r.get("mean_link_distance_mm", float("nan")) if r["episode_length"] == r["episode_length"]
                       else float("nan") for r in rows])
        length = _smooth([r["episode_length"] for r in rows])
        axes[0].plot(steps, dev, label=label)
        axes[1].plot(steps, length, label=label)
        finite = [d for d in dev if d == d]
        early = min(range(len(rows)), key=lambda i: abs(rows[i]["env_steps"] - EARLY_FRACTION * rows[-1]["env_steps"]))
        tracked = [e for e in evals[run] if e["success"] >= 1.0]
        summary[label] = {"run": str(run), "env_steps": rows[-1]["env_steps"],
                          "final_deviation_mm": finite[-1] if finite else None,
                          "best_deviation_mm": min(finite) if finite else None,
                          "final_episode_length": _last_finite(length),
                          "early_env_steps": rows[early]["env_steps"], "early_deviation_mm": _last_finite(dev, early),
                          "early_episode_length": _last_finite(length, early),
                          "evaluations": len(evals[run]),
                          "first_tracked_env_steps": tracked[0]["env_steps"] if tracked else None}
        if panels == 4 and evals[run]:
            x = [e["env_steps"] / 1e6 for e in evals[run]]
            axes[2].plot(x, [e["tracked"] for e in evals[run]], marker=".", label=label)
            axes[3].plot(x, [e["mpkpe_mm"] for e in evals[run]], marker=".", label=label)
    axes[0].set_ylabel("mean keypoint deviation (mm)")
    axes[1].set_ylabel("mean episode length (control steps)")
    if panels == 4:
        axes[2].set_ylabel("share of the clip tracked (evaluation)")
        axes[3].set_ylabel("MPKPE at evaluation (mm)")
    for ax in axes:
        ax.set_xlabel("environment steps (millions)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    plt.close(fig)
    return output, summary


def mining_summary(run: Path, since: int = 0, until: int | None = None,
                   accepted: set[str] | None = None) -> dict:
    """The hard-negative-mining evaluations of a run (every training clip, randomisation on) between two
    iterations, averaged: how many, mean success rate (over the clips not filtered at the time, as the miner
    counts it) and MPKPE (all clips), each clip's share of evaluations tracked to the end, and how many of
    the ``accepted`` clips (default: the proxy's acceptance clips) each evaluation tracked, over the
    window and over its two halves (a trend within the window). Comparing two runs over the same iterations
    averages out the swing between neighbouring evaluations."""
    if accepted is None:
        from bfm.motion.library import acceptance_clips

        accepted = acceptance_clips()
    rows = [m for m in read_jsonl(run / "mining.jsonl")
            if m["iteration"] > since and (until is None or m["iteration"] <= until)]
    if not rows:
        raise ValueError(f"{run}: no mining evaluations after iteration {since}")
    clips: dict[str, list[float]] = {}
    for m in rows:
        for c in m["eval"]["clips"]:
            clips.setdefault(c["clip"], []).append(float(c["success"]))
    mpkpe = [m["eval"]["mean"]["mpkpe"] for m in rows]
    tracked = [sum(float(c["success"]) for c in m["eval"]["clips"] if c["clip"] in accepted) for m in rows]
    half = max(1, len(tracked) // 2)
    halves = [tracked[:half], tracked[half:] or tracked[:half]]
    return {
        "run": str(run), "evaluations": len(rows), "iterations": [rows[0]["iteration"], rows[-1]["iteration"]],
        "success_rate": sum(m["success_rate"] for m in rows) / len(rows),
        "mpkpe_mm": sum(mpkpe) / len(mpkpe),
        "clip_success": {name: sum(v) / len(v) for name, v in sorted(clips.items())},
        "acceptance_clips": len(accepted & set(clips)),
        "acceptance_tracked": sum(tracked) / len(tracked),
        "acceptance_tracked_halves": [sum(h) / len(h) for h in halves],
    }


ARCHIVED_PROGRESS_KEYS = ("iteration", "env_steps", "wall_time", "episode_length", "episode_return", "reward",
                          "mean_link_distance_mm", "termination_distance", "learning_rate", "curriculum_scale",
                          "action_std", "fps", "loss/dagger")


def archive_run(run: Path, archive: Path, every: int = 10) -> dict:
    """Keep a run's logs where a fresh checkout finds them: every ``every``-th progress row (the curve's
    keys only) and every mining evaluation, merged after what ``archive`` already holds from earlier
    run folders (archived rows from the run's first iteration on are replaced), so one folder carries a
    lineage's whole history after the earlier run folders are gone. ``archive`` is then a run folder
    for ``learning_curve`` and ``mining_summary``. Returns row counts."""
    rows = read_jsonl(run / "progress.jsonl")
    if not rows:
        raise FileNotFoundError(f"no progress.jsonl in {run}")
    if every < 1:
        raise ValueError(f"every must be at least 1, got {every}")
    first = rows[0]["iteration"]
    thinned = [{k: r[k] for k in ARCHIVED_PROGRESS_KEYS if k in r} for i, r in enumerate(rows)
               if i % every == 0 or i == len(rows) - 1]
    archive.mkdir(parents=True, exist_ok=True)
    counts = {}
    for name, new in (("progress.jsonl", thinned), ("mining.jsonl", read_jsonl(run / "mining.jsonl"))):
        kept = [r for r in read_jsonl(archive / name) if r["iteration"] < first]
        merged = kept + new
        (archive / name).write_text("".join(json.dumps(r) + "\n" for r in merged))
        counts[name] = len(merged)
    filtered = run / "filtered_clips.json"
    if filtered.exists():
        (archive / "filtered_clips.json").write_text(filtered.read_text())
    return counts


CURVE_CSV_COLUMNS = ("iteration", "env_steps", "wall_time_s", "episode_length", "episode_return",
                     "mean_link_distance_mm", "mining_success_rate", "mining_mpkpe_mm")
# DAgger runs add their losses and the encoder path's mining evaluation (blank in PPO rows; files written
# before these columns existed read the same)
DAGGER_CSV_COLUMNS = ("loss_dagger", "loss_dagger_prior", "loss_kl", "mask_p", "mining_posterior_success_rate",
                      "mining_posterior_mpkpe_mm")


def write_curve_csv(run: Path, output: Path, every: int = 50, until: int | None = None) -> int:
    """A run's learning curve as one compact CSV: a row per ``every`` iterations (the mining interval),
    the training columns averaged over the iterations since the row before, the mining evaluation at the
    row's iteration where there is one (blank otherwise); steps and wall time are interpolated to the
    row's iteration. ``learning_curve`` draws it again. Rows after ``until`` are left out (a snapshot's
    own lineage ends at its iteration). Returns the number of rows."""
    import csv

    import numpy as np

    logged = read_jsonl(run / "progress.jsonl")
    rows = [r for r in logged if until is None or r["iteration"] <= until]
    if not rows:
        raise FileNotFoundError(f"no progress.jsonl in {run}")
    its = [r["iteration"] for r in logged]

    def at(end, key):
        return float(np.interp(end, its, [r[key] for r in logged]))
    mining = {m["iteration"]: m for m in read_jsonl(run / "mining.jsonl")}
    bins: dict[int, list[dict]] = {}
    for r in rows:
        bins.setdefault(-(-r["iteration"] // every) * every, []).append(r)

    def mean(group, key):
        values = [g[key] for g in group if key in g and g[key] == g[key]]
        return round(sum(values) / len(values), 3) if values else ""

    output.parent.mkdir(parents=True, exist_ok=True)
    with output.open("w", newline="") as f:
        writer = csv.writer(f)
        dagger = any("loss/dagger" in r for r in rows)
        writer.writerow(CURVE_CSV_COLUMNS + (DAGGER_CSV_COLUMNS if dagger else ()))
        for end, group in sorted(bins.items()):
            m = mining.get(end, {})
            mpkpe = m.get("mpkpe_mm", m.get("eval", {}).get("mean", {}).get("mpkpe"))
            row = [end, round(at(end, "env_steps")), round(at(end, "wall_time"), 1),
                   mean(group, "episode_length"), mean(group, "episode_return"),
                   mean(group, "mean_link_distance_mm"),
                   round(m["success_rate"], 4) if "success_rate" in m else "",
                   round(mpkpe, 2) if mpkpe is not None else ""]
            if dagger:
                post = m.get("eval_posterior", {})
                row += [mean(group, "loss/dagger"), mean(group, "loss/dagger_prior"), mean(group, "loss/kl"),
                        mean(group, "mask_p"), round(post["success_rate"], 4) if post else "",
                        round(post["mean"]["mpkpe"], 2) if post else ""]
            writer.writerow(row)
    return len(bins)


def read_curve_csv(path: Path) -> tuple[list[dict], list[dict]]:
    """The progress rows and mining evaluations of a ``write_curve_csv`` file, in the logs' key names."""
    import csv

    progress, mining = [], []
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            it = int(row["iteration"])
            cells = {k: float(v) for k, v in row.items() if k != "iteration" and v not in ("", None)}
            entry = {"iteration": it, "env_steps": int(cells["env_steps"]), "wall_time": cells["wall_time_s"]}
            for log_key, column in (("episode_length", "episode_length"), ("episode_return", "episode_return"),
                                    ("mean_link_distance_mm", "mean_link_distance_mm"),
                                    ("loss/dagger", "loss_dagger"), ("loss/dagger_prior", "loss_dagger_prior"),
                                    ("loss/kl", "loss_kl"), ("mask_p", "mask_p")):
                if column in cells:  # a column a run does not log stays out, as in its progress.jsonl
                    entry[log_key] = cells[column]
            progress.append(entry)
            if "mining_mpkpe_mm" in cells:
                evaluation = {"iteration": it, "success_rate": cells["mining_success_rate"],
                              "mpkpe_mm": cells["mining_mpkpe_mm"]}
                if "mining_posterior_mpkpe_mm" in cells:
                    evaluation["eval_posterior"] = {"success_rate": cells["mining_posterior_success_rate"],
                                                    "mean": {"mpkpe": cells["mining_posterior_mpkpe_mm"]}}
                mining.append(evaluation)
    return progress, mining


def learning_curve(run: Path, output: Path, title: str = "") -> Path:
    """Episode length, return and mean link distance over environment steps, with the mining evals.
    ``run`` is a run folder (progress.jsonl, mining.jsonl) or a ``write_curve_csv`` file."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if run.suffix == ".csv":  # rows already averaged over the mining interval: drawn as they are
        rows, mining = read_curve_csv(run)
        smooth = list
    else:
        rows, mining = read_jsonl(run / "progress.jsonl"), read_jsonl(run / "mining.jsonl")
        smooth = _smooth
    if not rows:
        raise FileNotFoundError(f"no progress rows in {run}")
    steps = [r["env_steps"] / 1e6 for r in rows]

    dagger_mining = any("eval_posterior" in m for m in mining)
    fig, axes = plt.subplots(1, 4 if dagger_mining else 3, figsize=(17 if dagger_mining else 13, 3.6), dpi=110)
    axes[0].plot(steps, smooth([r.get("episode_length", float("nan")) for r in rows]))
    axes[0].set_ylabel("episode length (control steps)")
    if any("episode_return" in r for r in rows):  # PPO runs
        axes[1].plot(steps, smooth([r.get("episode_return", float("nan")) for r in rows]))
        axes[1].set_ylabel("episode return")
    else:  # DAgger runs: the distillation loss
        axes[1].plot(steps, smooth([r.get("loss/dagger", float("nan")) for r in rows]), label="encoder path (z ~ q)")
        if any("loss/dagger_prior" in r for r in rows):
            axes[1].plot(steps, smooth([r.get("loss/dagger_prior", float("nan")) for r in rows]),
                         label="deployed path (prior mean)")
            axes[1].legend(fontsize=8)
        axes[1].set_yscale("log")
        axes[1].set_ylabel("DAgger loss ||a_hat - a||^2")
    if any("mean_link_distance_mm" in r for r in rows):
        axes[2].plot(steps, smooth([r.get("mean_link_distance_mm", float("nan")) for r in rows]), label="training")
    if mining:
        import numpy as np

        # interpolated: an archived log keeps only every n-th progress row
        xs = list(np.interp([m["iteration"] for m in mining], [r["iteration"] for r in rows],
                            [r["env_steps"] for r in rows], left=np.nan, right=np.nan) / 1e6)
        ys = [m.get("mpkpe_mm", m.get("eval", {}).get("mean", {}).get("mpkpe", float("nan"))) for m in mining]
        axes[2].plot(xs, ys, "o-", label="eval (all clips, DR on)" if not any("eval_posterior" in m for m in mining)
                     else "eval, deployed prior path (all clips, DR on)")
        if dagger_mining:  # DAgger runs: the encoder's path beside the deployed one, and both paths' success
            post = [m.get("eval_posterior", {}).get("mean", {}).get("mpkpe", float("nan")) for m in mining]
            axes[2].plot(xs, post, "s--", label="eval, encoder (posterior) path")
            axes[3].plot(xs, [m.get("success_rate", float("nan")) for m in mining], "o-", label="deployed prior path")
            axes[3].plot(xs, [m.get("eval_posterior", {}).get("success_rate", float("nan")) for m in mining], "s--",
                         label="encoder (posterior) path")
            axes[3].set_ylabel("share of clips tracked (DR on)")
            axes[3].set_ylim(0, 1)
            axes[3].legend(fontsize=8)
    axes[2].set_ylabel("mean link distance / MPKPE (mm)")
    axes[2].legend(fontsize=8)
    for ax in axes:
        ax.set_xlabel("environment steps (millions)")
        ax.grid(alpha=0.3)
    fig.suptitle(title or str(run))
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output)
    plt.close(fig)
    return output
