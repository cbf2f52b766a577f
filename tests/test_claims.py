"""The claims table: verdicts from synthetic report files, by the rules of bfm.claims."""

import json

import pytest

from bfm.claims import check_claims, claim_a, claim_b, claim_c, claim_d, claim_e, compare_entries, to_markdown
from bfm.commands.report_cmd import claims as claims_command

CLIPS = [f"clip{i}" for i in range(6)]


def entry(model, mode, mpkpe, tracked=1.0, lam=0.0, set_name="train", spread=1.0, metric="mpkpe"):
    """A tables.json entry whose clips scatter around the given means (paired rows share the scatter)."""
    clips = {c: {"success": float(tracked >= 1.0), "tracked": tracked, metric: mpkpe + spread * (i - 2.5)}
             for i, c in enumerate(CLIPS)}
    return {"section": "", "method": model, "model": model, "mode": mode, "lambda": lam, "set": set_name,
            "trained": True, "success": float(tracked >= 1.0), "tracked": tracked, metric: mpkpe, "clips": clips}


def tables(rows3, rows4=(), randomize=False):
    return {"config": {"randomize": randomize}, "table3": list(rows3), "table4": list(rows4)}


def test_paired_comparison_reads_tracked_share_before_error():
    better = entry("a", "tracking", 60.0)
    worse = entry("b", "tracking", 70.0)
    c = compare_entries(better, worse, "mpkpe")
    assert c.error == pytest.approx(-10.0) and c.error_se == pytest.approx(0.0) and c.clips == 6
    assert c.ahead() and not c.behind()
    # a row that falls early has a lower MPKPE but is behind: the tracked share comes first
    falls = entry("c", "tracking", 40.0, tracked=0.5)
    assert compare_entries(falls, worse, "mpkpe").behind()
    assert compare_entries(worse, falls, "mpkpe").ahead()


def test_per_clip_results_are_required():
    bare = entry("a", "tracking", 60.0)
    del bare["clips"]
    with pytest.raises(ValueError, match="per-clip"):
        compare_entries(bare, entry("b", "tracking", 60.0), "mpkpe")


def test_claim_a_holds_only_where_the_bfm_is_close_to_the_specialist_and_ahead_of_the_others():
    rows = [entry("bfm", "tracking", 62.0), entry("specialist_tracking", "tracking", 60.0),
            entry("hover", "tracking", 75.0), entry("scratch", "tracking", 60.0, tracked=0.3)]
    claim = claim_a([tables(rows)])
    assert claim.verdict == "agrees" and "close to specialist_tracking: yes" in claim.numbers
    # 20 % worse than the specialist: not close; still ahead of the other two
    rows[0] = entry("bfm", "tracking", 72.0)
    assert claim_a([tables(rows)]).verdict == "partly"
    rows[0] = entry("bfm", "tracking", 90.0, tracked=0.2)
    assert claim_a([tables(rows)]).verdict == "no"
    # locomotion from Table IV, on its own error
    loco = [entry("bfm", "locomotion", 0.2, metric="e_lin_xy"),
            entry("specialist_locomotion", "locomotion", 0.21, metric="e_lin_xy")]
    claim = claim_a([tables([], loco)])
    assert claim.verdict == "agrees" and "hover not trained" in claim.numbers


def test_claim_b_wants_mid_lambdas_ahead_and_lambda_two_behind():
    rows = [entry("bfm", "tracking", 60.0), entry("bfm", "tracking", 55.0, lam=0.5),
            entry("bfm", "tracking", 54.0, lam=1.0), entry("bfm", "tracking", 56.0, lam=1.5),
            entry("bfm", "tracking", 70.0, lam=2.0)]
    assert claim_b([tables(rows)]).verdict == "agrees"
    rows[-1] = entry("bfm", "tracking", 50.0, lam=2.0)
    claim = claim_b([tables(rows)])
    assert claim.verdict == "partly" and "lambda 2, train, off: helps" in claim.numbers


def test_claim_c_needs_a_clip_lost_at_both_ends():
    sweep = {"alphas": [0.0, 0.5, 1.0], "clips": [{"clip": "a", "tracked": [1.0, 1.0, 1.0]}]}
    assert claim_c(sweep).verdict == "not measured"
    sweep["clips"].append({"clip": "b", "tracked": [0.4, 1.0, 0.6]})
    assert claim_c(sweep).verdict == "agrees"
    sweep["clips"][1]["tracked"] = [0.4, 0.7, 0.6]
    assert claim_c(sweep).verdict == "no"
    assert claim_c(None).verdict == "not measured"


def test_claim_d_compares_early_values_and_samples_to_first_track():
    residual = {"early_deviation_mm": 80.0, "early_episode_length": 300.0, "env_steps": 4e6,
                "first_tracked_env_steps": 1e6}
    scratch = {"early_deviation_mm": 200.0, "early_episode_length": 60.0, "env_steps": 4e6,
               "first_tracked_env_steps": None}
    summary = {"residual on the frozen BFM": residual, "PPO from scratch": scratch}
    claim = claim_d(summary)
    assert claim.verdict == "agrees" and "never tracked" in claim.numbers
    scratch["first_tracked_env_steps"] = 0.5e6
    assert claim_d(summary).verdict == "partly"
    assert claim_d(None).verdict == "not measured"


def test_claim_e_reads_silhouette_and_mirror_ratio():
    numbers = {"structure": {"latent": {"silhouette": 0.4, "mirror": {"ratio": 0.8}}}}
    assert claim_e(numbers).verdict == "agrees"
    numbers["structure"]["latent"]["mirror"]["ratio"] = 1.7
    assert claim_e(numbers).verdict == "partly"
    numbers["structure"]["latent"]["silhouette"] = 0.1
    assert claim_e(numbers).verdict == "no"


def test_the_command_writes_the_table_and_its_readme_block(tmp_path, capsys):
    path = tmp_path / "tables.json"
    path.write_text(json.dumps(tables([entry("bfm", "tracking", 60.0), entry("bfm", "tracking", 50.0, lam=1.0)])))
    readme = tmp_path / "README.md"
    readme.write_text("# Reports\n<!-- claims -->\nold\n<!-- /claims -->\nafter\n")
    out = tmp_path / "claims.md"
    assert claims_command(tables=(path,), composition=None, tsne=tmp_path / "none.json", residual=None,
                          output=out, readme=readme) == 0
    text = out.read_text()
    assert text.count("\n| (") == 5 and "| (b) lambda 0.5-1.5 helps tracking, lambda 2 hurts | agrees |" in text
    assert "| (e) the t-SNE of latents shows directional, symmetric structure | not measured |" in text
    new = readme.read_text()
    assert "old" not in new and text in new and new.endswith("<!-- /claims -->\nafter\n")
    assert "wrote" in capsys.readouterr().out
    with pytest.raises(FileNotFoundError, match="bfm eval tables"):
        check_claims([tmp_path / "missing.json"])
    readme.write_text("no block")
    with pytest.raises(SystemExit, match="claims"):
        claims_command(tables=(path,), composition=None, tsne=None, residual=None, output=out, readme=readme)
    assert to_markdown([]).startswith("| claim | verdict |")
