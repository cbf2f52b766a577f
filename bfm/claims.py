"""The paper's five claims checked against this repository's measurements: one row per claim with a verdict
(agrees / partly / no / not measured), the numbers behind it and the spread that says whether a difference is
real.

Inputs are the files the reports are made of: ``tables.json`` of ``bfm eval tables`` (one or more: randomisation
off and on), ``composition.json`` of ``bfm eval compose``, ``tsne.json`` of ``bfm tsne`` and the summary JSON of
``bfm report compare`` over the residual and scratch runs. The rules, fixed here so that a verdict is the
numbers' and not the reader's:

- Comparisons of two rows are paired over the clips (or windows) both were evaluated on: the mean of the
  per-clip differences and its standard error (SE). Rows are compared on the tracked share first (the share of
  each clip followed before the failure: falling early also lowers MPKPE, so MPKPE alone rewards it), then on
  the task's error: A is *ahead* of B when its tracked share is higher by more than one SE, or the shares are
  within one SE and its error is lower by more than one SE; *behind* is the mirror of that.
- (a) The BFM is *close to* a specialist when it is not behind it by more than a margin: tracked share lower
  by at most max(0.05, 2 SE) and error higher by at most max(10 %, 2 SE). Per task (tracking, VR,
  locomotion) and evaluation set, the claim holds when the BFM is close to the specialist and ahead of both
  the HOVER-style row and the CVAE trained by RL from scratch.
- (b) Modulation: each lambda in 0.5-1.5 should be ahead of lambda 0 and lambda 2 behind it (tracking).
- (c) Composition: on some clip neither end of the alpha sweep (root-only, keypoints-only) is tracked to the
  end and an alpha between them is.
- (d) Residual learning: ahead of scratch early, i.e. at a quarter of the budget, a lower keypoint deviation
  and longer episodes, and where both runs were evaluated, fewer samples to first track the clip.
- (e) t-SNE structure: a silhouette of the five behaviour groups on the latents of at least 0.25 and the two
  sidesteps nearer to mirror images than unreflected (mirror ratio below 1).

A claim agrees when every check behind it holds, partly when some do, no when none does.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

from bfm.proxy.snapshots import paired_difference
from bfm.reports import EARLY_FRACTION

LOWER_IS_BETTER = ("mpkpe", "mpjpe", "e_lin", "e_ang", "e_lin_xy", "e_ang_z")
# the error each task is judged on beside the tracked share (Table III rows are keyed by mode)
TASK_ERROR = {"tracking": "mpkpe", "vr": "mpkpe", "locomotion": "e_lin_xy"}
CLOSE_SHARE = 0.05  # a specialist's tracked share the BFM may lack and still be close to it
CLOSE_ERROR = 0.10  # ... and the relative error it may add
SILHOUETTE_BAR = 0.25
MIRROR_BAR = 1.0


@dataclasses.dataclass(frozen=True)
class Comparison:
    """Row A against row B on one set: paired differences (A - B) over their common clips."""

    tracked: float
    tracked_se: float
    error: float
    error_se: float
    error_b: float  # B's mean error over the common clips (the relative margins' base)
    clips: int

    def ahead(self) -> bool:
        share = _beyond(self.tracked, self.tracked_se)
        return share > 0 or (share == 0 and _beyond(-self.error, self.error_se) > 0)

    def behind(self) -> bool:
        share = _beyond(self.tracked, self.tracked_se)
        return share < 0 or (share == 0 and _beyond(-self.error, self.error_se) < 0)

    def close(self) -> bool:
        """Not behind by more than the specialist margins."""
        return (self.tracked >= -max(CLOSE_SHARE, 2 * _known(self.tracked_se))
                and self.error <= max(CLOSE_ERROR * abs(self.error_b), 2 * _known(self.error_se)))

    def text(self, error_name: str) -> str:
        return (f"tracked {self.tracked:+.2f} +- {_se(self.tracked_se)}, {error_name} {self.error:+.3g} +- "
                f"{_se(self.error_se, '.3g')} ({self.clips} clips)")


@dataclasses.dataclass(frozen=True)
class Claim:
    key: str
    statement: str
    verdict: str  # agrees, partly, no, not measured
    numbers: str
    spread: str


def _known(se: float) -> float:
    """A standard error, 0 where it is unknown (one clip in common)."""
    return se if math.isfinite(se) else 0.0


def _beyond(difference: float, se: float) -> int:
    """+1 / -1 when the difference exceeds one standard error (any nonzero one when SE is unknown), else 0."""
    bound = _known(se)
    return 1 if difference > bound else -1 if difference < -bound else 0


def _se(value: float | None, spec: str = ".2f") -> str:
    return format(value, spec) if value is not None and math.isfinite(value) else "n/a"


def _verdict(checks: list[bool]) -> str:
    if not checks:
        return "not measured"
    return "agrees" if all(checks) else "no" if not any(checks) else "partly"


def compare_entries(a: dict, b: dict, error: str) -> Comparison:
    """Paired comparison of two tables.json entries of one set (each with per-clip results under ``clips``)."""
    if "clips" not in a or "clips" not in b:
        raise ValueError("tables.json entries lack per-clip results: remake the tables with `bfm eval tables`")
    orient = 1.0 if error in LOWER_IS_BETTER else -1.0  # the error difference reads "positive: A is worse"
    ca, cb = a["clips"], b["clips"]
    common = sorted(set(ca) & set(cb))
    if not common:
        raise ValueError(f"{a['method']} and {b['method']} share no clip on set {a['set']}")
    tracked, tracked_se = paired_difference({c: ca[c]["tracked"] for c in common},
                                            {c: cb[c]["tracked"] for c in common})
    err, err_se = paired_difference({c: orient * ca[c][error] for c in common},
                                    {c: orient * cb[c][error] for c in common})
    base = sum(cb[c][error] for c in common) / len(common)
    return Comparison(tracked, tracked_se, err, err_se, base, len(common))


def _entries(tables: list[dict], table: str) -> dict[tuple, dict]:
    """(randomisation, model, mode, lambda, set) -> trained entry, over every tables.json given."""
    out = {}
    for t in tables:
        rand = "on" if t["config"]["randomize"] else "off"
        for e in t.get(table, []):
            if e["trained"]:
                out[rand, e["model"], e["mode"], float(e["lambda"]), e["set"]] = e
    return out


def claim_a(tables: list[dict]) -> Claim:
    """The BFM close to the specialists and ahead of HOVER-style and RL from scratch."""
    entries = {**_entries(tables, "table3"), **_entries(tables, "table4")}
    checks, lines, spreads = [], [], []
    cells = sorted({(k[0], k[2], k[4]) for k in entries if k[1] == "bfm" and k[3] == 0.0})
    for rand, mode, set_name in cells:
        if mode not in TASK_ERROR:
            continue
        error = TASK_ERROR[mode]
        bfm = entries[rand, "bfm", mode, 0.0, set_name]
        parts = []
        for other, want in ((f"specialist_{mode}", "close"), ("hover", "ahead"), ("scratch", "ahead")):
            key = (rand, other, mode, 0.0, set_name)
            if key not in entries:
                parts.append(f"{other} not trained")
                continue
            comparison = compare_entries(bfm, entries[key], error)
            holds = comparison.close() if want == "close" else comparison.ahead()
            checks.append(holds)
            parts.append(f"{want} to {other}: {'yes' if holds else 'no'}")
            spreads.append(f"{mode}/{set_name}/{rand} vs {other}: {comparison.text(error)}")
        lines.append(f"{mode}, {set_name}, randomisation {rand}: " + "; ".join(parts))
    return Claim("a", "BFM close to the specialists, ahead of HOVER-style and RL from scratch (tracking, VR, "
                 "locomotion)", _verdict(checks), "<br>".join(lines) or "no BFM rows", "<br>".join(spreads))


def claim_b(tables: list[dict]) -> Claim:
    """Modulation: lambda 0.5-1.5 helps tracking, lambda 2 hurts."""
    entries = _entries(tables, "table3")
    checks, lines, spreads = [], [], []
    for rand, model, mode, lam, set_name in sorted(entries):
        plain = entries.get((rand, "bfm", "tracking", 0.0, set_name))
        if model != "bfm" or mode != "tracking" or lam == 0.0 or plain is None:
            continue
        comparison = compare_entries(entries[rand, model, mode, lam, set_name], plain, "mpkpe")
        want_ahead = 0.5 <= lam <= 1.5
        holds = comparison.ahead() if want_ahead else comparison.behind() if lam >= 2.0 else None
        if holds is None:
            continue
        checks.append(holds)
        effect = "helps" if comparison.ahead() else "hurts" if comparison.behind() else "no difference"
        lines.append(f"lambda {lam:g}, {set_name}, {rand}: {effect}")
        spreads.append(f"lambda {lam:g} vs 0, {set_name}, {rand}: {comparison.text('MPKPE')}")
    return Claim("b", "lambda 0.5-1.5 helps tracking, lambda 2 hurts", _verdict(checks),
                 "<br>".join(lines) or "no lambda rows", "<br>".join(spreads))


def claim_c(composition: dict | None) -> Claim:
    """Interpolating root-only and keypoint-only latents completes a motion neither does alone."""
    statement = "a blend of root-only and keypoints-only latents completes a motion neither end does"
    if composition is None:
        return Claim("c", statement, "not measured", "", "")
    lines, checks = [], []
    for clip in composition["clips"]:
        tracked = clip["tracked"]
        ends_fail = tracked[0] < 1.0 and tracked[-1] < 1.0
        best = max(range(len(tracked)), key=lambda i: tracked[i])
        lines.append(f"{clip['clip']}: tracked {tracked[0]:.2f} at alpha 0, {tracked[-1]:.2f} at 1, best "
                     f"{tracked[best]:.2f} at {composition['alphas'][best]:.1f}")
        if ends_fail:
            checks.append(max(tracked[1:-1], default=0.0) >= 1.0)
    if not checks:
        return Claim("c", statement, "not measured", "<br>".join(lines) + "<br>no clip lost at both ends: the "
                     "sweep cannot show it on these clips", "")
    return Claim("c", statement, "agrees" if any(checks) else "no", "<br>".join(lines),
                 f"{sum(checks)} of {len(checks)} clips lost at both ends are completed between them")


def claim_d(residual: dict | None) -> Claim:
    """Residual learning on the frozen BFM ahead of PPO from scratch early on."""
    statement = "residual learning on the BFM beats PPO from scratch early"
    if not residual:
        return Claim("d", statement, "not measured", "", "")
    runs = list(residual.values())
    res = next((r for k, r in residual.items() if "residual" in k.lower()), runs[0])
    scratch = next((r for k, r in residual.items() if "scratch" in k.lower()), runs[-1])
    checks = []
    if res.get("early_deviation_mm") is not None and scratch.get("early_deviation_mm") is not None:
        checks.append(res["early_deviation_mm"] < scratch["early_deviation_mm"])
        checks.append(res["early_episode_length"] > scratch["early_episode_length"])
    first_r, first_s = res.get("first_tracked_env_steps"), scratch.get("first_tracked_env_steps")
    if first_r is not None:
        checks.append(first_s is None or first_r < first_s)

    def one(r: dict) -> str:
        first = r.get("first_tracked_env_steps")
        deviation, length = r.get("early_deviation_mm"), r.get("early_episode_length")
        return (f"at {EARLY_FRACTION:.0%} of {r['env_steps'] / 1e6:.2f} M samples deviation "
                f"{_se(deviation, '.1f')} mm, episodes {_se(length, '.0f')} steps; "
                + (f"first tracked at {first / 1e6:.2f} M" if first is not None else "never tracked"))

    return Claim("d", statement, _verdict(checks), f"residual: {one(res)}<br>scratch: {one(scratch)}",
                 "one run each (no seeds)")


def claim_e(tsne: dict | None) -> Claim:
    """The t-SNE shows directional, symmetric structure."""
    statement = "the t-SNE of latents shows directional, symmetric structure"
    if tsne is None:
        return Claim("e", statement, "not measured", "", "")
    latent = tsne["structure"]["latent"]
    sil = latent.get("silhouette")
    ratio = (latent.get("mirror") or {}).get("ratio")
    checks = [c for c in (None if sil is None else sil >= SILHOUETTE_BAR,
                          None if ratio is None else ratio < MIRROR_BAR) if c is not None]
    numbers = f"silhouette {_se(sil)} (bar {SILHOUETTE_BAR}), mirror ratio {_se(ratio)} (bar < {MIRROR_BAR:g})"
    return Claim("e", statement, _verdict(checks), numbers, "one checkpoint")


def read_optional(path: Path | None) -> dict | None:
    if path is None or not Path(path).exists():
        return None
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{path} is not JSON: {error}") from None


def check_claims(tables: list[Path], composition: Path | None = None, tsne: Path | None = None,
                 residual: Path | None = None) -> list[Claim]:
    loaded = [read_optional(p) for p in tables]
    missing = [str(p) for p, t in zip(tables, loaded, strict=True) if t is None]
    if missing:
        raise FileNotFoundError(f"no tables at {missing}: make them with `bfm eval tables`")
    return [claim_a(loaded), claim_b(loaded), claim_c(read_optional(composition)),
            claim_d(read_optional(residual)), claim_e(read_optional(tsne))]


README_START, README_END = "<!-- claims -->", "<!-- /claims -->"


def put_into_readme(readme: Path, table: str) -> None:
    """Replace what ``readme`` holds between the lines README_START and README_END with ``table``."""
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        raise ValueError(f"{readme} has no '{README_START}' ... '{README_END}' block for the claims table")
    head, rest = text.split(README_START, 1)
    readme.write_text(head + README_START + "\n" + table + README_END + rest.split(README_END, 1)[1])


def to_markdown(claims: list[Claim]) -> str:
    lines = ["| claim | verdict | numbers | spread |", "|---|---|---|---|"]
    for c in claims:
        lines.append(f"| ({c.key}) {c.statement} | {c.verdict} | {c.numbers or '-'} | {c.spread or '-'} |")
    return "\n".join(lines) + "\n"
