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
    assert {"Proxy agent", "Specialist", "HOVER-style", "BFM (RL from scratch)", "BFM",
            "BFM, lambda = 0.5", "BFM, lambda = 2"} <= methods
    assert len(rows) == (1 + 4 + 4 + 2) * 2  # rows x sets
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
    assert {"e_lin_xy", "e_ang_z"} <= set(table4[0]) and len(table4) == 4 * 2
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
    assert sweep["alphas"] == pytest.approx(alphas.tolist())
    assert len(sweep["mpkpe"]) == 5 and all(0 <= s <= 1 for s in sweep["survival"])
    assert sweep["mpkpe"][0] != sweep["mpkpe"][-1]  # the two modes differ
    assert plot_sweep(sweep, tmp_path / "c.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="alpha"):
        composition_sweep(policy, libraries["train"], "walk", "root_only", "keypoints_only", np.array([0.5, 1.5]))


def test_the_held_out_set_is_judged_in_windows(tmp_path):
    from bfm.tables import set_library

    synthetic_clip("human", seconds=2.0).save(tmp_path / "human.npz")
    assert set_library("heldout", str(tmp_path), (1.0, 0.5)).names == ["human@0s", "human@0.5s", "human@1s"]
    assert set_library("heldout", str(tmp_path), None).names == ["human"]
