import dataclasses
import json

import pytest
import torch
from conftest import synthetic_clip

from bfm.configs import RunConfig
from bfm.evaluation import ClipResult, EvalResult, evaluate, make_eval_env
from bfm.metrics import METRIC_NAMES
from bfm.motion.library import MotionLibrary
from bfm.proxy.config import MiningConfig, PPOConfig, ProxyTrainConfig
from bfm.proxy.mining import FilteredClip, HardNegativeMiner
from bfm.proxy.policy import ProxyPolicy
from bfm.proxy.trainer import ProxyTrainer
from bfm.sim.env import EnvConfig
from bfm.sim.randomization import RandomizationConfig

TINY = ProxyTrainConfig(
    env=EnvConfig(num_envs=8, randomization=RandomizationConfig.off(), nthread=2),
    ppo=PPOConfig(num_steps_per_env=8, num_mini_batches=2, num_learning_epochs=2,
                  actor_hidden_dims=(32, 32), critic_hidden_dims=(32, 32)),
    mining=MiningConfig(interval=2, max_eval_seconds=0.5),
    normalizer_warmup_steps=4, run=RunConfig(save_interval=2, update_threads=1),
)


def parameters_of(module) -> str:
    """Fingerprint of a network's learnt parameters (not its normaliser's running statistics)."""
    from bfm.checkpoints import weights_fingerprint

    return weights_fingerprint(dict(module.named_parameters()))


@pytest.fixture(scope="module")
def tiny_lib(assets):
    return MotionLibrary([synthetic_clip("walk", seconds=3.0), synthetic_clip("stand", seconds=2.0, speed=0.0)])


def test_ppo_loss_goes_down_on_a_fixed_batch(tiny_lib, tmp_path):
    config = dataclasses.replace(TINY, ppo=dataclasses.replace(TINY.ppo, learning_rate=1e-3, schedule="fixed"))
    trainer = ProxyTrainer(config, tmp_path, library=tiny_lib)
    obs, _ = trainer._collect(trainer.vec.get_observations())
    storage = trainer.alg.storage
    snapshot = {k: getattr(storage, k).clone() for k in ("actions", "rewards", "values", "returns", "advantages",
                                                          "actions_log_prob", "dones")}
    obs_snapshot = storage.observations.clone()
    dist_snapshot = tuple(p.clone() for p in storage.distribution_params)

    def restore():
        for k, v in snapshot.items():
            setattr(storage, k, v.clone())
        storage.observations = obs_snapshot.clone()
        storage.distribution_params = tuple(p.clone() for p in dist_snapshot)
        storage.step = storage.num_transitions_per_env

    value_losses = []
    for _ in range(6):
        restore()
        losses, _ = trainer.alg.update()
        value_losses.append(losses["value"])
    assert value_losses[-1] < value_losses[0]


def test_checkpoint_saves_loads_and_resumes_to_the_same_state(tiny_lib, tmp_path):
    trainer = ProxyTrainer(TINY, tmp_path, library=tiny_lib)
    trainer.train(2, progress=False)
    path = trainer.checkpoint_dir / "latest.pt"
    assert path.exists()
    other = ProxyTrainer(TINY, tmp_path, library=MotionLibrary(tiny_lib.clips))
    assert other.resume_latest()
    assert other.iteration == trainer.iteration == 2
    for a, b in zip(trainer.alg.get_policy().state_dict().values(), other.alg.get_policy().state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    assert torch.equal(trainer.library.weights, other.library.weights)
    assert other.env.curriculum.scale == trainer.env.curriculum.scale
    assert other.alg.learning_rate == trainer.alg.learning_rate
    # The exported policy acts like the trainer's.
    policy = ProxyPolicy.load(path)
    obs = trainer.env.privileged_observation()
    torch.testing.assert_close(policy.act(obs), trainer.policy().act(obs))
    other.train(1, progress=False)
    assert other.iteration == 3
    lines = (tmp_path / "progress.jsonl").read_text().strip().splitlines()
    assert json.loads(lines[-1])["iteration"] == 3


def test_no_filtering_while_the_policy_is_still_learning(tiny_lib):
    lib = MotionLibrary(tiny_lib.clips)
    miner = HardNegativeMiner(MiningConfig(plateau_patience=2, filter_after_failures=3), lib)
    for it in range(8):  # success stays at 0.5 < filter_min_success 0.6: a plateau, but not a capable policy
        assert miner.update(_result(lib.names, [0.0, 1.0]), iteration=it) == []
    assert miner.filtered == [] and lib.weights[0] > 0


def _result(names, successes):
    return EvalResult([ClipResult(n, s, 10, {m: 1.0 for m in METRIC_NAMES})
                       for n, s in zip(names, successes, strict=True)])


def test_mining_raises_failed_and_lowers_tracked_weights(tiny_lib):
    lib = MotionLibrary(tiny_lib.clips)
    miner = HardNegativeMiner(MiningConfig(up=2.0, down=0.5), lib)
    miner.update(_result(lib.names, [0.0, 1.0]), iteration=1)
    assert lib.weights[0] == 2.0 and lib.weights[1] == 0.5
    assert miner.history[-1]["failed"] == ["walk"]


def test_with_several_worlds_per_clip_mining_moves_weights_by_the_tracked_share(tiny_lib):
    """eval_repeats > 1: a clip tracked in 3 of 4 worlds moves by up^0.25 x down^0.75 and does not count as
    failed; one tracked in 1 of 4 does; the success rate is the mean share."""
    lib = MotionLibrary(tiny_lib.clips)
    miner = HardNegativeMiner(MiningConfig(up=2.0, down=0.5, eval_repeats=4), lib)
    miner.update(_result(lib.names, [0.25, 0.75]), iteration=1)
    assert torch.allclose(lib.weights, torch.tensor([2.0 ** 0.75 * 0.5 ** 0.25, 2.0 ** 0.25 * 0.5 ** 0.75]))
    assert miner.history[-1]["failed"] == ["walk"] and miner.history[-1]["success_rate"] == pytest.approx(0.5)
    assert miner.consecutive_failures.tolist() == [1, 0]
    with pytest.raises(ValueError, match="at least 1"):
        MiningConfig(eval_repeats=0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        lib.update_weights(torch.tensor([1.5, 0.0]))


def test_the_mining_evaluation_runs_eval_repeats_worlds_per_clip(tiny_lib, tmp_path):
    config = dataclasses.replace(TINY, mining=dataclasses.replace(TINY.mining, eval_repeats=3))
    trainer = ProxyTrainer(config, tmp_path, library=tiny_lib)
    assert trainer.eval_env.num_envs == 3 * tiny_lib.num_clips
    trainer.train(2, progress=False)  # one mining evaluation, at iteration 2
    (row,) = [json.loads(line) for line in (tmp_path / "mining.jsonl").read_text().splitlines()]
    shares = [c["success"] for c in row["eval"]["clips"]]
    assert all(round(3 * s) == pytest.approx(3 * s) for s in shares)  # shares of three worlds


def test_persistent_failures_are_filtered_and_reported_on_a_plateau(tiny_lib):
    lib = MotionLibrary(tiny_lib.clips)
    miner = HardNegativeMiner(MiningConfig(plateau_patience=2, filter_after_failures=3, filter_min_success=0.5,
                                           max_filter_fraction=0.5), lib)
    new = []
    for it in range(6):
        new += miner.update(_result(lib.names, [0.0, 1.0]), iteration=it)
    assert [f.clip for f in new] == ["walk"] and [f.clip for f in miner.filtered] == ["walk"]
    assert lib.weights[0] == 0 and lib.weights[1] > 0
    assert "walk" in lib.names  # recorded, never dropped from the library
    state = miner.state_dict()
    again = HardNegativeMiner(miner.config, MotionLibrary(tiny_lib.clips))
    again.load_state_dict(state)
    assert [f.clip for f in again.filtered] == ["walk"]


def test_a_failing_clip_that_follows_more_of_itself_each_time_is_not_filtered(tiny_lib):
    config = MiningConfig(plateau_patience=2, filter_after_failures=4, filter_min_success=0.5,
                          max_filter_fraction=0.5)
    for margin, rising, filtered in ((0.05, True, []), (0.05, False, ["walk"]), (None, True, ["walk"])):
        lib = MotionLibrary(tiny_lib.clips)
        miner = HardNegativeMiner(dataclasses.replace(config, filter_progress_margin=margin), lib)
        for it in range(8):
            result = _result(lib.names, [0.0, 1.0])
            result.clips[0].tracked = 0.2 + 0.1 * it if rising else 0.3  # 'walk' fails every time
            miner.update(result, iteration=it)
        assert [f.clip for f in miner.filtered] == filtered, (margin, rising)


def test_the_longest_clip_of_a_set_can_count_as_tracked(tiny_lib):
    """150 control steps of 0.02 s add up to 2.9999979 s on the float32 clock, short of the 3 s clip that
    sets the horizon; with nothing terminating (no distance limit), every clip must still reach its end."""
    assert tiny_lib.duration.max() == pytest.approx(3.0)
    env = make_eval_env(tiny_lib, TINY.env, randomize=False, success_distance=float("inf"))
    result = evaluate(lambda e: e.action_to_target(torch.zeros(e.num_envs, 23)), env)
    env.close()
    assert [c.success for c in result.clips] == [1.0, 1.0]
    assert [c.steps for c in result.clips] == [150, 100]


def test_evaluation_reports_every_clip(tiny_lib):
    env = make_eval_env(tiny_lib, TINY.env, randomize=False)
    result = evaluate(lambda e: e.action_to_target(torch.zeros(e.num_envs, 23)), env, max_seconds=0.4)
    assert [c.clip for c in result.clips] == ["walk", "stand"]
    for c in result.clips:
        assert c.metrics["mpkpe"] > 0 and c.steps > 0
    assert "overall" in result.table()


def test_a_new_run_can_start_from_a_policy_file(tiny_lib, tmp_path):
    trainer = ProxyTrainer(TINY, tmp_path / "a", library=tiny_lib)
    trainer.train(1, progress=False)
    path = trainer.policy().save(tmp_path / "proxy.pt")
    fresh = ProxyTrainer(TINY, tmp_path / "b", library=MotionLibrary(tiny_lib.clips))
    assert "critic starts untrained" in fresh.init_actor_from(path)
    obs = trainer.env.privileged_observation()
    torch.testing.assert_close(fresh.policy().act(obs), trainer.policy().act(obs))
    fresh.train(1, progress=False)


def test_without_a_learner_file_the_critic_warms_up_with_the_actor_frozen(tiny_lib, tmp_path):
    trainer = ProxyTrainer(TINY, tmp_path / "a", library=tiny_lib)
    trainer.train(1, progress=False)
    path = trainer.policy().save(tmp_path / "proxy.pt")
    config = dataclasses.replace(TINY, critic_warmup_iterations=2, critic_warmup_learning_rate=1e-2)
    fresh = ProxyTrainer(config, tmp_path / "b", library=MotionLibrary(tiny_lib.clips))
    fresh.init_actor_from(path)
    actor_before = parameters_of(fresh.alg.get_policy())
    critic_before = parameters_of(fresh.alg.critic)
    rate = fresh.alg.learning_rate
    fresh.train(2, progress=False)
    assert parameters_of(fresh.alg.get_policy()) == actor_before  # frozen (its normaliser still counts)
    assert parameters_of(fresh.alg.critic) != critic_before
    assert fresh.alg.learning_rate == rate and fresh.alg.schedule == "adaptive"
    assert all(p.requires_grad for p in fresh.alg.get_policy().parameters())
    fresh.train(1, progress=False)  # warm-up over: the actor learns again
    assert parameters_of(fresh.alg.get_policy()) != actor_before


def test_resumed_mining_with_new_bounds_clamps_weights_and_keeps_filtered_clips_out(tiny_lib):
    lib = MotionLibrary(tiny_lib.clips + [synthetic_clip("jog", seconds=2.0, speed=2.0)])
    miner = HardNegativeMiner(MiningConfig(up=4.0, down=0.25, min_weight=0.01, max_weight=100.0), lib)
    for it in range(3):
        miner.update(_result(lib.names, [0.0, 1.0, 0.0]), iteration=it)
    miner.filtered.append(FilteredClip("jog", 3, 20, 1.0))
    state = miner.state_dict()
    resumed_lib = MotionLibrary(lib.clips)
    resumed = HardNegativeMiner(MiningConfig(min_weight=1.0, max_weight=10.0), resumed_lib)
    resumed.load_state_dict(state)
    assert resumed_lib.weights.tolist() == [10.0, 1.0, 0.0]
    # a stricter schedule (more consecutive failures to filter) brings back clips filtered on fewer
    stricter_lib = MotionLibrary(lib.clips)
    stricter = HardNegativeMiner(MiningConfig(min_weight=1.0, max_weight=10.0, filter_after_failures=40), stricter_lib)
    stricter.load_state_dict(state)
    assert stricter.filtered == [] and stricter_lib.weights.tolist() == [10.0, 1.0, 10.0]
    assert bool(stricter.enabled_clips.all())
    # the re-admitted clip's failure streak starts afresh (it failed while filtered too); the others' carry on
    assert stricter.consecutive_failures.tolist() == [3, 0, 0]


def test_a_clip_no_longer_carried_comes_back_with_a_fresh_failure_streak(tiny_lib):
    """Un-carrying a filter on resume re-admits the clip; the failures it ran up while filtered (it is still
    evaluated) must not filter it again at the next plateau check."""
    lib = MotionLibrary(tiny_lib.clips)
    config = MiningConfig(carried_filters=("stand",), plateau_patience=1, filter_after_failures=3,
                          filter_min_success=0.0, max_filter_fraction=1.0, filter_progress_margin=None)
    miner = HardNegativeMiner(config, lib)
    for it in range(5):
        miner.update(_result(lib.names, [1.0, 0.0]), iteration=it)
    assert miner.consecutive_failures.tolist() == [0, 5]
    readmitted_lib = MotionLibrary(tiny_lib.clips)
    readmitted = HardNegativeMiner(dataclasses.replace(config, carried_filters=()), readmitted_lib)
    readmitted.load_state_dict(miner.state_dict())
    assert readmitted.filtered == [] and readmitted.consecutive_failures.tolist() == [0, 0]
    assert readmitted.update(_result(lib.names, [1.0, 0.0]), iteration=5) == []
    # back at the top weight (it was failing), not at the floor its disabled weight of zero clamps to
    assert readmitted_lib.weights[readmitted_lib.clip_index("stand")] == config.max_weight


def test_resume_takes_the_mining_schedule_from_the_command_line_only_when_asked(tiny_lib, tmp_path):
    from bfm.checkpoints import resume_config

    ProxyTrainer(TINY, tmp_path, library=tiny_lib).train(2, progress=False)
    changed = dataclasses.replace(TINY, mining=dataclasses.replace(TINY.mining, max_weight=7.0),
                                  run=dataclasses.replace(TINY.run, update_threads=2, max_iterations=9))
    plain, _ = resume_config(tmp_path, ProxyTrainConfig, changed)
    assert plain.mining == TINY.mining and plain.run.update_threads == 2 and plain.run.max_iterations == 9
    retaken, _ = resume_config(tmp_path, ProxyTrainConfig, changed, retake=("mining",))
    assert retaken.mining.max_weight == 7.0 and retaken.ppo == TINY.ppo


def test_resume_takes_the_reward_from_the_command_line_only_when_asked(tiny_lib, tmp_path):
    from bfm.checkpoints import resume_config

    ProxyTrainer(TINY, tmp_path, library=tiny_lib).train(1, progress=False)
    wider = dataclasses.replace(TINY.env.reward, sigma_body_pos=0.04)
    changed = dataclasses.replace(TINY, env=dataclasses.replace(TINY.env, reward=wider, num_envs=TINY.env.num_envs + 1))
    plain, _ = resume_config(tmp_path, ProxyTrainConfig, changed)
    assert plain.env.reward == TINY.env.reward
    retaken, _ = resume_config(tmp_path, ProxyTrainConfig, changed, retake=("env.reward",))
    # only the reward section moves; the rest of the env (here num_envs) stays as stored
    assert retaken.env.reward.sigma_body_pos == 0.04 and retaken.env.num_envs == TINY.env.num_envs
    with pytest.raises(ValueError, match="no 'rewards'"):
        resume_config(tmp_path, ProxyTrainConfig, changed, retake=("env.rewards",))
    trainer = ProxyTrainer(retaken, tmp_path, library=tiny_lib)
    trainer.resume_latest()
    assert trainer.env.cfg.reward.sigma_body_pos == 0.04 and trainer.iteration == 1


def test_mining_summary_averages_the_evaluations_of_a_window(tiny_lib, tmp_path, capsys):
    from bfm.commands.report_cmd import mining
    from bfm.reports import mining_summary

    cfg = dataclasses.replace(TINY, mining=dataclasses.replace(TINY.mining, interval=1))
    ProxyTrainer(cfg, tmp_path, library=tiny_lib).train(3, progress=False)
    rows = [json.loads(line) for line in (tmp_path / "mining.jsonl").read_text().splitlines()]
    window = mining_summary(tmp_path, since=1)
    assert window["evaluations"] == 2 and window["iterations"] == [2, 3]
    assert window["success_rate"] == pytest.approx((rows[1]["success_rate"] + rows[2]["success_rate"]) / 2)
    assert set(window["clip_success"]) == set(tiny_lib.names)
    assert all(0.0 <= v <= 1.0 for v in window["clip_success"].values())
    # the acceptance count of a chosen set: the per-evaluation sum of its clips' successes, averaged
    chosen = set(tiny_lib.names[:2])
    counted = mining_summary(tmp_path, since=1, accepted=chosen)
    per_eval = [sum(c["success"] for c in r["eval"]["clips"] if c["clip"] in chosen) for r in rows[1:]]
    assert counted["acceptance_clips"] == 2
    assert counted["acceptance_tracked"] == pytest.approx(sum(per_eval) / 2)
    assert counted["acceptance_tracked_halves"] == pytest.approx(per_eval)
    with pytest.raises(ValueError, match="no mining evaluations"):
        mining_summary(tmp_path, since=3)
    assert mining([tmp_path, tmp_path], since=0) == 0
    out = capsys.readouterr().out
    assert "success rate" in out and "acceptance clips tracked" in out


def test_archive_keeps_a_runs_history_across_run_folders(tiny_lib, tmp_path):
    from bfm.reports import archive_run, learning_curve, read_curve_csv, read_jsonl, write_curve_csv

    cfg = dataclasses.replace(TINY, mining=dataclasses.replace(TINY.mining, interval=2))
    first = ProxyTrainer(cfg, tmp_path / "run1", library=tiny_lib)
    first.train(4, progress=False)
    archive = tmp_path / "archive"
    assert archive_run(tmp_path / "run1", archive, every=2) == {"progress.jsonl": 3, "mining.jsonl": 2}
    # The next run folder starts from the policy file at iteration 4 (its own logs only)...
    path = first.policy().save(tmp_path / "proxy.pt", card={"iteration": 2, "env_steps": 0})
    second = ProxyTrainer(cfg, tmp_path / "run2", library=MotionLibrary(tiny_lib.clips))
    second.init_actor_from(path)  # ...here from an older snapshot, at iteration 2: rows from 2 on are replaced
    second.train(4, progress=False)
    archive_run(tmp_path / "run2", archive, every=2)
    iterations = [r["iteration"] for r in read_jsonl(archive / "progress.jsonl")]
    assert iterations == [1, 3, 5, 6]  # 1 from the first run, then every second row, and the last
    assert [m["iteration"] for m in read_jsonl(archive / "mining.jsonl")] == [2, 4, 6]  # 4 from the second run
    assert learning_curve(archive, tmp_path / "curve.png").exists()
    # the compact CSV: one row per two iterations, each mining evaluation on its row
    assert write_curve_csv(archive, tmp_path / "curve.csv", every=2, until=4) == 2
    progress, mining = read_curve_csv(tmp_path / "curve.csv")
    assert [r["iteration"] for r in progress] == [2, 4] and [m["iteration"] for m in mining] == [2, 4]
    assert learning_curve(tmp_path / "curve.csv", tmp_path / "curve_csv.png").exists()
    with pytest.raises(FileNotFoundError):
        archive_run(tmp_path / "nothing", archive)


def test_export_proxy_writes_a_policy_file_with_its_card(tiny_lib, tmp_path):
    from bfm.commands.train_cmd import export_proxy

    trainer = ProxyTrainer(TINY, tmp_path / "run", library=tiny_lib)
    trainer.train(1, progress=False)
    for source in (tmp_path / "run", tmp_path / "run" / "checkpoints" / "latest.pt"):
        assert export_proxy(source, tmp_path / "proxy.pt") == 0
        data = torch.load(tmp_path / "proxy.pt", weights_only=False)
        assert data["card"]["iteration"] == 1 and data["card"]["filtered_clips"] == []
        assert ProxyPolicy.load(tmp_path / "proxy.pt").fingerprint == trainer.policy().fingerprint
    with pytest.raises(ValueError, match="not a proxy training checkpoint"):
        export_proxy(tmp_path / "proxy.pt", tmp_path / "again.pt")  # a policy file is no training checkpoint


def test_init_from_an_exported_policy_continues_with_its_critic_curricula_and_counters(tiny_lib, tmp_path):
    from bfm.commands.train_cmd import export_proxy

    trainer = ProxyTrainer(TINY, tmp_path / "run", library=tiny_lib)
    trainer.train(2, progress=False)
    trainer.env.curriculum.scale, trainer.env.termination.distance = 0.7, 0.35
    trainer.save()
    export_proxy(tmp_path / "run", tmp_path / "proxy.pt")
    assert (tmp_path / "proxy_learner.pt").exists()
    fresh = ProxyTrainer(TINY, tmp_path / "next", library=MotionLibrary(tiny_lib.clips))
    assert "proxy_learner.pt" in fresh.init_actor_from(tmp_path / "proxy.pt")
    assert (fresh.iteration, fresh.env_steps) == (trainer.iteration, trainer.env_steps)
    assert fresh.wall_time == pytest.approx(trainer.wall_time)
    assert (fresh.env.curriculum.scale, fresh.env.termination.distance) == (0.7, 0.35)
    assert fresh.critic_warmup_left == 0 and fresh.alg.learning_rate == trainer.alg.learning_rate
    obs = trainer.vec.get_observations()
    torch.testing.assert_close(fresh.alg.critic(obs), trainer.alg.critic(obs), atol=2e-2, rtol=2e-2)  # float16
    fresh.train(1, progress=False)
    assert fresh.iteration == trainer.iteration + 1
    # A learner file written for other actor weights is refused rather than paired silently.
    other = ProxyTrainer(TINY, tmp_path / "other", library=MotionLibrary(tiny_lib.clips))
    other.policy().save(tmp_path / "proxy.pt")
    with pytest.raises(ValueError, match="another actor"):
        again = ProxyTrainer(TINY, tmp_path / "again", library=MotionLibrary(tiny_lib.clips))
        again.init_actor_from(tmp_path / "proxy.pt")


def test_eval_reports_the_acceptance_set_of_locomotion_and_turning_clips():
    from bfm.commands.eval_cmd import _by_category, _category_line

    names = ["walk_forward_loop_002__A022", "walk_backward_loop_001__A022", "idle_turn_270_001__A048",
             "fallAndGetUp1_subject1"]
    result = _result(names, [1.0, 0.5, 1.0, 0.0])  # 0.5: tracked in one of two randomised worlds
    groups = _by_category(result)
    assert [c.clip for c in groups["locomotion+turning"].clips] == names[:3]
    assert groups["locomotion+turning"].success_rate == pytest.approx(2.5 / 3)
    assert "locomotion+turning 0.83 (2.5 of 3)" in _category_line(groups)
    assert _category_line(_by_category(_result(["synthetic"], [1.0]))) == ""  # clips outside the split file: no line


def test_carried_filters_keep_an_earlier_runs_filtered_clip_out_from_the_start(tiny_lib):
    from bfm.proxy.mining import CARRIED_ITERATION

    lib = MotionLibrary(tiny_lib.clips)
    config = MiningConfig(carried_filters=("stand",))
    miner = HardNegativeMiner(config, lib)
    assert [(f.clip, f.iteration) for f in miner.filtered] == [("stand", CARRIED_ITERATION)]
    assert lib.weights[lib.clip_index("stand")] == 0.0
    miner.update(_result(lib.names, [0.0, 0.0]), iteration=1)  # still evaluated; the rate counts 'walk' only
    assert miner.history[-1]["success_rate"] == 0.0 and miner.history[-1]["failed"] == ["walk", "stand"]
    resumed = HardNegativeMiner(config, MotionLibrary(tiny_lib.clips))
    resumed.load_state_dict(miner.state_dict())  # a carried filter survives any filter-after-failures
    assert [f.clip for f in resumed.filtered] == ["stand"]
    # The record is strict JSON (null, not NaN: this run never measured the clip), and a state written
    # when carried filters stored NaN loads the same.
    record = json.dumps([dataclasses.asdict(f) for f in resumed.filtered], allow_nan=False)
    assert json.loads(record)[0]["last_mpkpe_mm"] is None
    old_state = miner.state_dict()
    old_state["filtered"] = [{**f, "last_mpkpe_mm": float("nan")} for f in old_state["filtered"]]
    resumed.load_state_dict(old_state)
    assert resumed.filtered[0].last_mpkpe_mm is None
    with pytest.raises(KeyError, match="unknown clips"):
        HardNegativeMiner(MiningConfig(carried_filters=("nope",)), MotionLibrary(tiny_lib.clips))


def test_init_from_adds_command_line_carried_filters_to_the_policys(tiny_lib, tmp_path):
    from bfm.commands.train_cmd import train_proxy

    saved = dataclasses.replace(TINY, mining=dataclasses.replace(TINY.mining,
                                                                 carried_filters=("idle_turn_270_001__A048",)))
    trainer = ProxyTrainer(TINY, tmp_path / "a", library=tiny_lib)
    path = ProxyPolicy(trainer.policy().actor, saved, trainer.obs_dim).save(tmp_path / "proxy.pt")
    pushes = RandomizationConfig(push_phase_at_reset=True, training_push_interval_s=(2.0, 5.0),
                                 training_push_max_velocity=1.5, friction=(0.1, 0.2))
    cli = ProxyTrainConfig(mining=MiningConfig(carried_filters=("walk_forward_loop_002__A022",
                                                                "idle_turn_270_001__A048")),
                           env=dataclasses.replace(ProxyTrainConfig().env, randomization=pushes))
    assert train_proxy(cli, log_dir=tmp_path / "b", iterations=1, init_from=path, progress=False) == 0
    stored = json.loads((tmp_path / "b" / "config.json").read_text())
    randomization = stored["env"]["randomization"]  # the training-only push knobs from the command line...
    assert randomization["push_phase_at_reset"] and randomization["training_push_interval_s"] == [2.0, 5.0]
    assert randomization["training_push_max_velocity"] == 1.5
    assert randomization["friction"] == list(saved.env.randomization.friction)  # ...the ranges from the policy
    assert stored["env"]["termination_distance"] == TINY.env.termination_distance
    looser = dataclasses.replace(cli, env=dataclasses.replace(cli.env, termination_distance=0.5))
    assert train_proxy(looser, log_dir=tmp_path / "d", iterations=1, init_from=path, progress=False,
                       take=("env.termination_distance",)) == 0  # named fields from the command line
    assert json.loads((tmp_path / "d" / "config.json").read_text())["env"]["termination_distance"] == 0.5
    with pytest.raises(ValueError, match="no 'nope'"):
        train_proxy(cli, log_dir=tmp_path / "e", iterations=1, init_from=path, progress=False, take=("env.nope",))
    assert stored["mining"]["carried_filters"] == ["idle_turn_270_001__A048", "walk_forward_loop_002__A022"]
    assert stored["env"]["num_envs"] == TINY.env.num_envs  # the rest from the policy's config
    mirrored = dataclasses.replace(saved, mirror_clips=("walk_forward_loop_002__A022",))
    path = ProxyPolicy(trainer.policy().actor, mirrored, trainer.obs_dim).save(tmp_path / "mirrored.pt")
    assert train_proxy(ProxyTrainConfig(), log_dir=tmp_path / "c", iterations=1, init_from=path, progress=False) == 0
    assert json.loads((tmp_path / "c" / "config.json").read_text())["mirror_clips"] == ["walk_forward_loop_002__A022"]


def test_keep_best_holds_the_highest_scores_and_prefers_the_newer_on_ties(tmp_path):
    from bfm.checkpoints import keep_best

    kept = lambda: sorted(p.name for p in tmp_path.glob("*.pt"))  # noqa: E731
    for iteration, score in ((50, 5), (100, 3), (150, 7)):
        assert keep_best({"iteration": iteration}, tmp_path, iteration, score, keep=2) is not None
    assert kept() == ["it000050_score05.pt", "it000150_score07.pt"]  # 3 made way for 7
    assert keep_best({"iteration": 200}, tmp_path, 200, 3, keep=2) is None
    assert keep_best({"iteration": 250}, tmp_path, 250, 5, keep=2).name == "it000250_score05.pt"
    assert kept() == ["it000150_score07.pt", "it000250_score05.pt"]
    assert torch.load(tmp_path / "it000250_score05.pt")["iteration"] == 250
    roomy = tmp_path / "roomy"  # fewer kept than allowed: nothing makes way
    for iteration, score in ((50, 9), (100, 8), (150, 5)):
        keep_best({"iteration": iteration}, roomy, iteration, score, keep=4)
    assert sorted(p.name for p in roomy.glob("*.pt")) == ["it000050_score09.pt", "it000100_score08.pt",
                                                          "it000150_score05.pt"]
    shares = tmp_path / "shares"  # scores from several worlds per clip: mean clips tracked, ordered as numbers
    for iteration, score in ((50, 8.75), (100, 10), (150, 9.5)):
        keep_best({"iteration": iteration}, shares, iteration, score, keep=2)
    assert sorted(p.name for p in shares.glob("*.pt")) == ["it000100_score10.pt", "it000150_score09.50.pt"]
    assert keep_best({"iteration": 200}, shares, 200, 9.25, keep=2) is None


def test_trainer_keeps_checkpoints_scored_on_the_acceptance_clips(tiny_lib, tmp_path):
    trainer = ProxyTrainer(dataclasses.replace(TINY, keep_best=2), tmp_path, library=tiny_lib)
    trainer.train(2, progress=False)  # one mining evaluation, at iteration 2
    (first,) = (tmp_path / "checkpoints" / "best").glob("*.pt")
    assert first.name == "it000002_score00.pt"  # the synthetic clips are not acceptance clips
    result = EvalResult([ClipResult("walk_forward_loop_002__A022", 1.0, 10, {}),
                         ClipResult("idle_turn_270_001__A048", 0.0, 3, {}), ClipResult("walk", 1.0, 10, {})])
    assert trainer.keep_if_best(result).name == "it000002_score01.pt"
    again = ProxyTrainer(TINY, tmp_path / "other", library=tiny_lib)
    again.load(first)  # a kept checkpoint is a full training checkpoint
    assert again.iteration == 2


def _clip_folder_and_proxy(tmp_path, name: str, seconds: float):
    """A folder holding one synthetic clip, and a tiny untrained proxy policy file beside it."""
    clips = tmp_path / "clips"
    clips.mkdir()
    synthetic_clip(name, seconds=seconds).save(clips / f"{name}.npz")
    trainer = ProxyTrainer(TINY, tmp_path / "run", library=MotionLibrary([synthetic_clip(name, seconds=seconds)]))
    return clips, ProxyPolicy(trainer.policy().actor, TINY, trainer.obs_dim).save(tmp_path / "proxy.pt")


def test_eval_proxy_cli_writes_reproducible_tables_on_one_torch_thread(tmp_path):
    from bfm.commands.eval_cmd import eval_proxy

    clips, path = _clip_folder_and_proxy(tmp_path, "walk", 1.0)
    threads = torch.get_num_threads()
    try:
        for name in ("a", "b"):
            assert eval_proxy(path, randomize="on", repeats=2, seed=5, motion_dir=clips,
                              output=tmp_path / f"{name}.json") == 0
        # Evaluation batches are tiny: a second torch thread only fights the physics pool for the cores.
        assert torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(threads)
    first = json.loads((tmp_path / "a.json").read_text())
    assert first == json.loads((tmp_path / "b.json").read_text())  # the seed fixes the randomised worlds
    assert [c["clip"] for c in first["on"]["clips"]] == ["walk"]
    with pytest.raises(FileNotFoundError):
        eval_proxy(tmp_path / "missing.pt", motion_dir=clips)


def test_score_snapshots_scores_the_acceptance_clips_per_seed_and_resumes_from_its_files(tmp_path, capsys):
    from bfm.commands.eval_cmd import eval_snapshots
    from bfm.motion.library import acceptance_clips
    from bfm.proxy import snapshots

    clips = tmp_path / "clips"
    clips.mkdir()
    walk = synthetic_clip("walk_forward_loop_002__A022", seconds=1.0)  # an acceptance clip's name
    walk.save(clips / f"{walk.name}.npz")
    synthetic_clip("not_in_the_split_file", seconds=1.0).save(clips / "not_in_the_split_file.npz")
    trainer = ProxyTrainer(TINY, tmp_path / "run", library=MotionLibrary([walk]))
    trainer.train(1, progress=False)
    checkpoint = tmp_path / "run" / "checkpoints" / "latest.pt"
    library = MotionLibrary.from_split("train", clips)
    accepted = acceptance_clips() & set(library.names)

    def score(*checkpoints, repeats=2):
        return snapshots.score_snapshots(list(checkpoints), library, accepted, (3, 5), repeats, tmp_path / "scores")

    threads = torch.get_num_threads()
    try:
        table = score(checkpoint)
        assert eval_snapshots([checkpoint], seeds=(3,), repeats=2, motion_dir=clips,
                              output_dir=tmp_path / "scores") == 0
    finally:
        torch.set_num_threads(threads)
    row = table["run_latest"]
    assert list(row["seeds"]) == [3, 5] and list(row["worlds_lost"]) == [walk.name]  # only acceptance clips
    for seed, value in row["seeds"].items():
        saved = json.loads((tmp_path / "scores" / f"run_latest_s{seed}.json").read_text())["on"]["clips"]
        assert value == sum(c["success"] for c in saved if c["clip"] == walk.name)
    assert row["mean"] == pytest.approx(sum(row["seeds"].values()) / 2)
    assert "run_latest:" in capsys.readouterr().out
    # A second scoring reads the files instead of evaluating: an edited file shows through.
    path = tmp_path / "scores" / "run_latest_s3.json"
    saved = json.loads(path.read_text())
    for c in saved["on"]["clips"]:
        c["success"] = 0.5 if c["clip"] == walk.name else c["success"]
    path.write_text(json.dumps(saved))
    assert score(checkpoint)["run_latest"]["seeds"][3] == 0.5
    # A second checkpoint is compared with the first on the same seeds.
    twin = tmp_path / "twin.pt"
    twin.write_bytes(checkpoint.read_bytes())
    both = score(checkpoint, twin)
    assert both["twin"]["against_first"]["difference"] == pytest.approx(
        sum(both["twin"]["seeds"][s] - both["run_latest"]["seeds"][s] for s in (3, 5)) / 2)
    assert "against run_latest, seed by seed" in capsys.readouterr().out
    assert snapshots.paired_difference({1: 11.0, 2: 12.0, 3: 12.5}, {1: 10.5, 2: 11.5, 3: 11.5, 4: 9.0}) == (
        pytest.approx(2.0 / 3), pytest.approx(1.0 / 6))  # differences 0.5, 0.5, 1.0
    with pytest.raises(ValueError, match="no seed"):
        snapshots.paired_difference({1: 1.0}, {2: 1.0})
    with pytest.raises(ValueError, match="worlds per clip"):  # files of another --repeats are not mixed in
        score(checkpoint, repeats=3)
    with pytest.raises(FileNotFoundError):
        eval_snapshots([tmp_path / "missing.pt"], motion_dir=clips)
    other = tmp_path / "other"
    other.mkdir()
    synthetic_clip("not_in_the_split_file", seconds=1.0).save(other / "x.npz")
    with pytest.raises(ValueError, match="acceptance"):
        eval_snapshots([checkpoint], seeds=(3,), motion_dir=other)


def test_eval_in_windows_judges_each_part_of_long_clips_from_its_reference_state(tmp_path):
    from bfm.commands.eval_cmd import eval_proxy

    clips, path = _clip_folder_and_proxy(tmp_path, "long", 2.0)
    assert eval_proxy(path, randomize="off", motion_dir=clips, windows=(1.0, 0.5), output=tmp_path / "w.json") == 0
    result = json.loads((tmp_path / "w.json").read_text())["off"]
    assert [c["clip"] for c in result["clips"]] == ["long@0s", "long@0.5s", "long@1s"]
    assert result["windows"] == {"seconds": 1.0, "stride": 0.5}


def test_a_run_stops_on_its_training_time_and_keeps_a_checkpoint_there(tiny_lib, tmp_path):
    config = dataclasses.replace(TINY, run=dataclasses.replace(TINY.run, max_wall_s=1e-6, save_interval=100))
    trainer = ProxyTrainer(config, tmp_path, library=tiny_lib)
    trainer.train(5, progress=False)
    assert trainer.iteration == 1 and trainer.wall_time >= 1e-6
    saved = torch.load(trainer.checkpoint_dir / "latest.pt", weights_only=False)
    assert saved["iteration"] == 1
    trainer.train(5, progress=False)  # out of time: nothing more
    assert trainer.iteration == 1
