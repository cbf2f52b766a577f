"""`bfm report ...` and `bfm tsne`: figures and summaries from run logs and policy files."""

from __future__ import annotations

import json
from pathlib import Path

from tyro.conf import Positional


def curve(run: Positional[Path], output: Path = Path("reports/curve.png"), title: str = "") -> int:
    """Plot a training run's learning curve (episode length, return, link distance, mining evals).

    Args:
        run: A run folder with progress.jsonl, or a curve CSV (``bfm.reports.write_curve_csv``).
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


def archive(run: Positional[Path], output: Path = Path("runs/archive"), every: int = 10) -> int:
    """Copy a run's logs, thinned, into a committed folder that keeps its history across runs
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


def tsne(checkpoint: Path = Path("checkpoints/bfm/bfm.pt"), output: Path = Path("reports/tsne"),
         seconds: float = 4.0, perplexity: float = 30.0) -> int:
    """t-SNE of BFM latents for standing, walking forward/backward and sidesteps; writes PNG and JSON.

    Beside the picture, on the latents and on the 2-D points: the silhouette score of the five groups, how
    near the left and right sidesteps are to mirror images about the forward-backward axis through
    standing, and more (defined in ``bfm.tsne``); printed, in the JSON under ``structure`` and on the PNG.

    Args:
        checkpoint: A BFM policy file.
        output: Folder for tsne.png and tsne.json.
        seconds: Seconds of tracking per behaviour.
        perplexity: t-SNE perplexity.
    """
    from bfm import tsne as tsne_lib
    from bfm.foundation.policy import BFMPolicy

    policy = BFMPolicy.load(checkpoint)
    latents, labels = tsne_lib.collect_latents(policy, seconds=seconds)
    points = tsne_lib.project(latents, perplexity=perplexity)
    numbers = tsne_lib.structure(latents, points, labels)
    png, js = tsne_lib.save(points, labels, output, numbers=numbers)
    print(f"{len(labels)} latents ({', '.join(f'{g} {n}' for g, n in numbers['counts'].items())})")
    for line in tsne_lib.summary_lines(numbers):
        print("  " + line)
    print(f"wrote {png}, {js}")
    return 0


def claims(tables: tuple[Path, ...] = (Path("reports/tables/tables.json"),),
           composition: Path | None = Path("reports/composition/composition.json"),
           tsne: Path | None = Path("reports/tsne/tsne.json"),
           residual: Path | None = Path("reports/residual/residual_vs_scratch.json"),
           output: Path = Path("reports/claims.md"), readme: Path | None = None) -> int:
    """The paper's five claims checked against the reports' files: per claim agrees / partly / no / not
    measured, the numbers and the spread (paired standard errors over clips); the rules are in ``bfm.claims``.

    Args:
        tables: tables.json files of `bfm eval tables` (e.g. randomisation off and on).
        composition: composition.json of `bfm eval compose` (missing: claim (c) not measured).
        tsne: tsne.json of `bfm tsne` (missing: claim (e) not measured).
        residual: The summary JSON of `bfm report compare` over the residual and scratch runs.
        output: The markdown table to write.
        readme: Also put the table into this markdown file, between the lines `<!-- claims -->` and
            `<!-- /claims -->` (which it must hold).
    """
    from bfm.claims import check_claims, put_into_readme, to_markdown

    table = to_markdown(check_claims(list(tables), composition, tsne, residual))
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text(table)
    if readme is not None:
        try:
            put_into_readme(readme, table)
        except ValueError as error:
            raise SystemExit(str(error)) from None
    print(table, end="")
    print(f"wrote {output}" + (f" and the table in {readme}" if readme else ""))
    return 0


COMMANDS = {"claims": claims, "curve": curve, "compare": compare, "mining": mining, "archive": archive}
