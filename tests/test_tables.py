"""The paper's tables and the composition sweep, on tiny policies and synthetic clips."""

import csv
import json

import numpy as np
import pytest
import torch
from conftest import synthetic_clip

from bfm.configs import RunConfig
from bfm.foundation.config import BFMTrainConfig
from bfm.foundation.cvae import BFMCVAE, CVAEConfig
from bfm.foundation.policy import BFMPolicy
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig, PPOConfig, ProxyTrainConfig
from bfm.proxy.trainer import ProxyTrainer
from bfm.sim.env import EnvConfig
from bfm.sim.randomization import RandomizationConfig
from bfm.tables import TableBuilder, TableModels, TablesConfig, composition_sweep, plot_sweep, write_tables

TINY = CVAEConfig(latent_dim=8, prior_hidden=(32,), encoder_hidden=(32,), decoder_hidden=(32,))
ENV = EnvConfig(num_envs=4, randomization=RandomizationConfig.off(), nthread=2)


@pytest.fixture(scope="module")
def libraries(assets):
    train = MotionLibrary([synthetic_clip("walk", seconds=1.0), synthetic_clip("stand", seconds=1.0, speed=0.0)])
    test = MotionLibrary([synthetic_clip("walk_other", seconds=1.0, speed=0.3)])
    return {"train": train, "test": test}


@pytest.fixture(scope="module")
def policy_files(libraries, tmp_path_factory):
    out = tmp_path_factory.mktemp("models")
    cfg = ProxyTrainConfig(env=ENV,
                           ppo=PPOConfig(num_steps_per_env=4, actor_hidden_dims=(16,), critic_hidden_dims=(16,)),
                           mining=MiningConfig(enabled=False), normalizer_warmup_steps=2,
                           run=RunConfig(update_threads=1))
    proxy = ProxyTrainer(cfg, out / "proxy_run", library=libraries["train"]).policy().save(out / "proxy.pt")
    torch.manual_seed(0)
    model = BFMCVAE(25 * 75, 1104, 23, TINY)
    for p in model.parameters():  # a non-trivial latent, so modulation changes the action
        torch.nn.init.normal_(p, std=0.05)
    bfm = BFMPolicy(model, BFMTrainConfig(env=ENV, cvae=TINY)).save(out / "bfm.pt")
    return proxy, bfm


def test_tables_have_every_row_and_set_and_mark_untrained_models(libraries, policy_files, tmp_path):
    proxy, bfm = policy_files
    config = TablesConfig(models=TableModels(proxy=str(proxy), bfm=str(bfm), hover=str(bfm)),
                          lambdas=(0.5, 2.0), sets=("train", "test"), max_seconds=0.4)
    builder = TableBuilder(config, libraries)
    written = write_tables(builder, tmp_path, "bfm eval tables (test)")
    assert {p.name for p in written} == {"table3.md", "table3.csv", "table4.md", "table4.csv", "tables.json"}
    rows = list(csv.DictReader(open(tmp_path / "table3.csv")))
    methods = {r["method"] for r in rows}
    assert {"Proxy agent", "Specialist", "HOVER-style", "BFM (RL from scratch)", "BFM, baselines' budget", "BFM",
            "BFM, lambda = 0.5", "BFM, lambda = 2"} <= methods
    assert len(rows) == (1 + 5 + 5 + 2) * 2  # rows x sets
    for r in rows:
        if r["model"] in ("proxy", "bfm", "hover"):
            assert r["trained"] == "True" and np.isfinite(float(r["mpkpe"])) and 0 <= float(r["success"]) <= 1
            assert float(r["success"]) <= float(r["tracked"]) <= 1  # a clip tracked to its end counts 1
        else:
            assert r["trained"] == "False" and r["mpkpe"] == ""
    md = (tmp_path / "table3.md").read_text()
    assert f"- proxy: {proxy}, weights " in md and f"- bfm: {bfm}" in md and "warning" not in md
    assert "not trained" in md and "bfm eval tables (test)" in md and "**VR teleoperation**" in md
    # modulation is a different policy: lambda = 2 does not reproduce plain tracking
    data = json.loads((tmp_path / "tables.json").read_text())["table3"]
    plain = next(e for e in data if e["method"] == "BFM" and e["mode"] == "tracking" and e["set"] == "train")
    lam2 = next(e for e in data if e["method"] == "BFM, lambda = 2" and e["set"] == "train")
    assert plain["mpjpe"] != lam2["mpjpe"]
    table4 = list(csv.DictReader(open(tmp_path / "table4.csv")))
    assert {"e_lin_xy", "e_ang_z"} <= set(table4[0]) and len(table4) == 5 * 2
    bfm_loco = next(r for r in table4 if r["model"] == "bfm")
    assert np.isfinite(float(bfm_loco["e_lin_xy"])) and 0 <= float(bfm_loco["success"]) <= 1


def test_provenance_warns_when_distilled_rows_have_different_teachers(policy_files, tmp_path):
    from bfm.tables import provenance, provenance_note

    _, bfm = policy_files
    policy = BFMPolicy.load(bfm)
    a = policy.save(tmp_path / "a.pt", card={"env_steps": 2e6, "teacher": {"path": "p1.pt", "fingerprint": "aaaa"}})
    b = policy.save(tmp_path / "b.pt", card={"env_steps": 2e6, "teacher": {"path": "p2.pt", "fingerprint": "bbbb"}})
    models = provenance(TablesConfig(models=TableModels(bfm=str(a), hover=str(b))))
    assert models["bfm"]["teacher"]["fingerprint"] == "aaaa" and models["hover"]["env_steps"] == 2e6
    note = provenance_note(models)
    assert "2.00 M samples" in note and "teacher p1.pt (aaaa)" in note and "2 different teachers" in note


def test_locomotion_is_judged_by_falling_not_by_distance(libraries):
    """A robot that stands still while the clip walks away fails the distance criterion, not the fall one."""
    from bfm.evaluation import evaluate, fallen, make_eval_env

    walk = MotionLibrary([synthetic_clip("walk_far", seconds=1.5, speed=1.2)])
    cfg = EnvConfig(num_envs=1, randomization=RandomizationConfig.off(), nthread=2)

    def hold_reference_start(env):  # PD on the clip's first pose: upright, left behind by the reference
        return env.library.state(torch.zeros(env.num_envs, dtype=torch.long), torch.zeros(env.num_envs)).joint_pos

    by_distance = evaluate(hold_reference_start, make_eval_env(walk, cfg, randomize=False, success_distance=0.05))
    by_fall = evaluate(hold_reference_start, make_eval_env(walk, cfg, randomize=False, success_distance=float("inf")),
                       failure=fallen)
    assert by_fall.clips[0].steps > by_distance.clips[0].steps


def test_a_missing_policy_file_is_a_clear_error(libraries, policy_files, tmp_path):
    proxy, _ = policy_files
    config = TablesConfig(models=TableModels(proxy=str(proxy), bfm=str(tmp_path / "nope.pt")), sets=("train",),
                          max_seconds=0.2)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        write_tables(TableBuilder(config, libraries), tmp_path)


def test_composition_sweep_one_point_per_alpha(libraries, policy_files, tmp_path):
    _, bfm = policy_files
    policy = BFMPolicy.load(bfm)
    alphas = np.linspace(0, 1, 5)
    sweep = composition_sweep(policy, libraries["train"], "walk", "root_only", "keypoints_only", alphas, seconds=0.4)
    assert sweep["alphas"] == pytest.approx(alphas.tolist()) and sweep["clip"] == "walk" and sweep["steps"] == 20
    assert len(sweep["mpkpe"]) == 5 and all(0 <= s <= 1 for s in sweep["tracked"])
    assert sweep["mpkpe"][0] != sweep["mpkpe"][-1]  # the two modes differ
    assert plot_sweep(sweep, tmp_path / "c.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="alpha"):
        composition_sweep(policy, libraries["train"], "walk", "root_only", "keypoints_only", np.array([0.5, 1.5]))


def test_composition_sweeps_batch_clips_of_different_lengths_as_one_sweep_each(policy_files, tmp_path):
    """Clips swept in one batch score as each swept alone; a shorter clip is judged on its own length."""
    from bfm.tables import composition_sweeps

    _, bfm = policy_files
    policy = BFMPolicy.load(bfm)
    library = MotionLibrary([synthetic_clip("walk", seconds=1.0), synthetic_clip("short", seconds=0.3, speed=0.6)])
    alphas = np.array([0.0, 0.5, 1.0])
    sweeps = composition_sweeps(policy, library, ["short", "walk"], "root_only", "keypoints_only", alphas, seconds=0.6)
    assert [e["clip"] for e in sweeps["clips"]] == ["short", "walk"] and sweeps["failure_mm"] == 500.0
    short, walk = sweeps["clips"]
    assert (short["steps"], walk["steps"]) == (15, 30) and short["seconds"] == pytest.approx(0.3)
    for entry in sweeps["clips"]:
        alone = composition_sweep(policy, library, entry["clip"], "root_only", "keypoints_only", alphas,
                                  seconds=0.6)
        assert entry["mpkpe"] == pytest.approx(alone["mpkpe"], rel=1e-4)
        assert entry["tracked"] == pytest.approx(alone["tracked"])
        assert all(0 <= t <= 1 for t in entry["tracked"]) and len(entry["mpjpe"]) == 3
    json.dumps(sweeps)  # the command writes it as it is
    assert plot_sweep(sweeps, tmp_path / "sweeps.png").stat().st_size > 1000
    with pytest.raises(KeyError):
        composition_sweeps(policy, library, ["walk", "nope"], "root_only", "keypoints_only", alphas)


def test_compose_command_writes_one_record_per_clip(policy_files, tmp_path, capsys):
    from bfm.commands.eval_cmd import eval_compose

    _, bfm = policy_files
    clips = ("walk_forward_loop_002__A022", "walk_sideway_left_loop_002__A021")
    assert eval_compose(bfm, clips=clips, steps=2, seconds=0.2, output=tmp_path) == 0
    data = json.loads((tmp_path / "composition.json").read_text())
    assert [e["clip"] for e in data["clips"]] == list(clips) and data["alphas"] == [0.0, 1.0]
    assert all(len(e["mpkpe"]) == len(e["tracked"]) == 2 for e in data["clips"])
    assert (tmp_path / "composition.png").stat().st_size > 1000
    printed = capsys.readouterr().out
    assert all(c in printed for c in clips)
    with pytest.raises(SystemExit, match="unknown clips"):
        eval_compose(bfm, clips=("nope",), output=tmp_path)
def test_the_held_out_set_is_judged_in_windows(tmp_path):
    from bfm.tables import set_library

    synthetic_clip("human", seconds=2.0).save(tmp_path / "human.npz")
    assert set_library("heldout", str(tmp_path), (1.0, 0.5)).names == ["human@0s", "human@0.5s", "human@1s"]
    assert set_library("heldout", str(tmp_path), None).names == ["human"]
