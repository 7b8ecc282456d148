"""The platform-aware simulator and `minions plan`: the forecast before a run is launched."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from minions.cli import main
from minions.scheduling.forecast import Replay, leave_one_out, seed_spread
from minions.scheduling.platform import (
    ACI,
    CPU_LEARNER,
    FARGATE,
    LOCAL,
    ColdStart,
    learner_device,
    platform_for,
)
from minions.scheduling.simulator import SimEnv, SimSettings, WorkloadModel, simulate
from minions.scheduling.traces import load_traces

STEP_S, OVERHEAD_S, CORES = 1e-4, 0.05, 2
LEARN_FIXED_S, LEARN_PER_SAMPLE_S = 0.2, 2e-5
STEPS = 1000


def write_run(folder: Path, actors: int, rounds: int, cores: int | None = CORES) -> None:
    """A recorded run whose actors slow down as max(1, n / cores), as on a shared machine."""
    folder.mkdir(parents=True)
    rows, total, clock = [], 0, 0.0
    for k in range(1, rounds + 1):
        total += STEPS * actors
        actor = OVERHEAD_S + STEP_S * STEPS * max(1.0, actors / CORES)
        learner = LEARN_FIXED_S + LEARN_PER_SAMPLE_S * STEPS * actors
        launch = 0.3 * actors if k == 1 else 0.0
        round_time = launch + actor + learner + 0.01
        clock += round_time
        rows.append({
            "round": k, "actors": actors, "new_actors": actors if k == 1 else 0,
            "reward_mean": min(500.0, 10 + total / 100), "learner_loss": 1.0, "kl": 0.01,
            "learner_time": learner, "actor_time_mean": actor, "actor_time_max": actor,
            "round_time": round_time, "launch_time": launch, "env_steps": STEPS * actors,
            "total_env_steps": total, "round_cost": 0.0, "bytes_to_learner": 100 * STEPS * actors})
    (folder / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    summary = {"run_id": folder.name, "target": 1e9, "stop_reason": "round limit",
               "wall_seconds": clock + 1.5, "cost": 0.01}
    if cores is not None:
        summary["driver_cpus"] = cores
    (folder / "summary.json").write_text(json.dumps(summary))
    (folder / "config.json").write_text(json.dumps({
        "run": {"max_actors": 8, "max_rounds": rounds, "budget": 1.0, "backend": "local"},
        "workload": {"env_id": "Toy-v0", "num_envs": 1, "steps_per_env": STEPS}}))
    (folder / "ledger.jsonl").write_text(
        json.dumps({"role": "actor", "cost": 1e-4, "billed_seconds": 10}) + "\n"
        + json.dumps({"role": "learner", "cost": 3e-4, "billed_seconds": 10}) + "\n")


@pytest.fixture
def shared_traces(tmp_path: Path) -> Path:
    for n in (1, 2, 4, 8):
        write_run(tmp_path / "traces" / f"toy-a{n}-s0", n, 10)
    return tmp_path / "traces"


def test_fit_separates_env_steps_from_contention_and_the_learner_from_samples(
        shared_traces: Path) -> None:
    m = WorkloadModel.fit(load_traces(shared_traces))
    assert m.cores == CORES
    assert m.actor_call == pytest.approx((OVERHEAD_S, STEP_S), rel=1e-6)
    assert m.learner_call == pytest.approx((LEARN_FIXED_S, LEARN_PER_SAMPLE_S), rel=1e-6)
    assert m.bytes_per_step == pytest.approx(100)
    assert m.run_overhead_s == pytest.approx(1.5)
    # on the recording machine 8 one-vCPU actors on 2 cores run 4x slower ...
    local_8 = m.round_time(8, 0)[0] - m.round_time(8, 0)[1]
    assert local_8 == pytest.approx(OVERHEAD_S + STEP_S * STEPS * 4 + 0.01, rel=1e-6)
    # ... on a cloud each has its vCPU: the actor part does not grow with n
    cloud = [m.round_time(n, 0, platform=FARGATE)[0] - m.round_time(n, 0, platform=FARGATE)[1]
             for n in (1, 8)]
    assert cloud[0] == pytest.approx(cloud[1], rel=1e-6)
    assert cloud[1] < local_8
    # a slower vCPU stretches the env steps, not the call overhead
    half = m.round_time(1, 0, platform=FARGATE.with_speed(0.5))
    full = m.round_time(1, 0, platform=FARGATE)
    assert (half[0] - half[1]) - (full[0] - full[1]) == pytest.approx(STEP_S * STEPS, rel=1e-6)
    # the cloud's transfer of 8 x 1000 steps x 100 bytes over the paper's bandwidth
    extra = m.round_time(8, 0, platform=FARGATE)[1] - m.round_time(8, 0)[1]
    assert extra == pytest.approx(2 * 0.005 + 8 * STEPS * 100 / FARGATE.bandwidth_bytes_s)


def test_a_gpu_learner_speeds_up_the_update_per_sample_not_the_call(
        shared_traces: Path) -> None:
    m = WorkloadModel.fit(load_traces(shared_traces))
    cpu = m.round_time(8, 0, platform=FARGATE)[1]
    gpu = m.round_time(8, 0, platform=FARGATE, learner_speedup=3.0)[1]
    assert cpu - gpu == pytest.approx(LEARN_PER_SAMPLE_S * 8 * STEPS * (1 - 1 / 3), rel=1e-6)
    # a simulated run passes its settings' speed-up to every round
    env = SimEnv(m, SimSettings(max_actors=8, platform=FARGATE, learner_speedup=3.0))
    env.reset(seed=0)
    assert env._time(8, 0, 1.0)[1] == pytest.approx(gpu)
    # which device a run's learner is: a CNN's update gains, an MLP's is kept (both sourced)
    assert learner_device(0, image_obs=True) is CPU_LEARNER
    assert learner_device(1, image_obs=True).speedup > 1.0
    assert learner_device(1, image_obs=False).speedup == 1.0
    assert all("published" in d.source for d in (learner_device(1, True), learner_device(1, False)))
    # every simulator billed by a backend's prices (plan, scheduler train, paper.py) gets it
    from minions.config import load_config
    from minions.scheduling.plan import pricing_for

    run = load_config(None, {"backend": "azure", "learner_gpus": 1}).run
    options = {"learner_kind": "containerapps"}
    assert pricing_for(run, options, image_obs=True).settings().learner_speedup == 3.0
    assert pricing_for(run, options, image_obs=False).settings().learner_speedup == 1.0
    cpu_run = load_config(None, {"backend": "azure"}).run
    assert pricing_for(cpu_run, {}, image_obs=True).settings().learner_speedup == 1.0


def test_traces_without_a_core_count_keep_the_linear_contention(tmp_path: Path) -> None:
    for n in (1, 2, 4):
        write_run(tmp_path / f"toy-a{n}", n, 6, cores=None)
    m = WorkloadModel.fit(load_traces(tmp_path))
    assert m.cores is None and m.contention(4) == 4.0


def test_cloud_cold_starts_are_the_slowest_of_the_launched_instances() -> None:
    cold = ColdStart(30.0, 60.0, "test")
    rng = np.random.default_rng(0)
    one = [cold.slowest_of(1, rng) for _ in range(4000)]
    assert np.percentile(one, 50) == pytest.approx(30.0, rel=0.05)
    assert np.percentile(one, 90) == pytest.approx(60.0, rel=0.06)
    many = [cold.slowest_of(16, rng) for _ in range(500)]
    assert np.median(many) > np.percentile(one, 90)   # 16 at once wait for the slowest
    assert cold.slowest_of(0, rng) == 0.0


def test_platforms_of_the_backends() -> None:
    assert platform_for("local") is LOCAL and platform_for("azure") is ACI
    assert platform_for("aws") is FARGATE
    spot = platform_for("aws", "FARGATE_SPOT")
    assert spot is not None and spot.name == "fargate-spot"
    assert platform_for("nonesuch") is None
    for p in (ACI, FARGATE):
        assert p.cold_start is not None and "published" in p.cold_start.source


def test_a_billing_minimum_is_paid_by_every_instance(shared_traces: Path) -> None:
    m = WorkloadModel.fit(load_traces(shared_traces))
    plain = SimSettings(max_actors=8, max_rounds=3, budget=100.0, target=1e9,
                        actor_rate=1e-3, learner_rate=2e-3)
    env = SimEnv(m, plain)
    fast = simulate(env, Replay([4]), 0)
    assert fast.time < 10   # three short rounds: far below a minute of billing
    minimum = SimEnv(m, SimSettings(**{**plain.__dict__, "minimum_s": 60.0}))
    billed = simulate(minimum, Replay([4]), 0)
    assert billed.cost == pytest.approx(4 * 1e-3 * 60 + 2e-3 * 60, rel=1e-6)
    assert fast.cost < billed.cost


def test_leave_one_out_predicts_consistent_runs(shared_traces: Path) -> None:
    checks = leave_one_out(load_traces(shared_traces), runs=5)
    assert len(checks) == 4
    for c in checks:
        assert abs(c.time_error) < 0.1, c


def plan(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(main, ["plan", "--runs", "40", *args])
    return result.exit_code, result.output


def test_plan_forecasts_the_shipped_cartpole_run_locally() -> None:
    code, out = plan("--env", "CartPole-v1", "--backend", "local", "--max-actors", "8",
                     "--json")
    assert code == 0, out
    report = json.loads(out)
    assert report["platform"] == "local" and report["runs"] == 40
    for key in ("time_s", "cost", "rounds"):
        spread = report[key]
        assert spread["p10"] <= spread["median"] <= spread["p90"]
    assert report["time_s"]["median"] > 0 and report["cost"]["median"] > 0
    shipped = len(load_traces(env_id="CartPole-v1"))
    assert shipped >= 2 and len(report["traces"]["runs"]) == shipped
    assert len(report["checks"]) == shipped   # every shipped run predicted from the others
    assert [s["actors"] for s in report["seed_spread"]] == [1, 2, 4, 8]  # 5 seeds each


def test_plan_on_a_cloud_uses_its_cold_starts_and_billing_minimum() -> None:
    args = ["--env", "CartPole-v1", "--max-actors", "8", "--actors", "4", "--json"]
    code, out = plan(*args, "--backend", "local")
    assert code == 0, out
    local = json.loads(out)
    code, out = plan(*args, "--backend", "aws")
    assert code == 2 and "not a Fargate task size" in out   # as deploy refuses it
    code, out = plan(*args, "--backend", "aws", "--actor-memory-gb", "2")
    assert code == 0, out
    aws = json.loads(out)
    assert aws["platform"] == "fargate" and aws["prices"]["minimum_s"] == 60
    # every round 1 waits for the slowest of five Fargate starts (median 45 s each)
    assert aws["time_s"]["p10"] > local["time_s"]["median"] + 30
    # five instances, each billed at least a minute
    floor = 60 * (4 * aws["prices"]["actor_per_s"] + aws["prices"]["learner_per_s"])
    assert aws["cost"]["p10"] >= floor * (1 - 1e-9)
    code, out = plan(*args, "--backend", "azure")
    assert code == 0, out
    assert json.loads(out)["platform"] == "aci"


def test_plan_text_says_what_it_rests_on() -> None:
    code, out = plan("--env", "CartPole-v1", "--backend", "aws", "--actor-memory-gb", "2")
    assert code == 0, out
    for phrase in ("time", "cost", "reached the target", "recorded runs", "platform fargate",
                   "published", "prices", "how well the traces predict real runs",
                   "not validated against real cloud runs"):
        assert phrase in out, phrase
    # the CartPole traces are the default workload's, numpy update included
    assert "warning" not in out, out


@pytest.mark.parametrize("workload, flag, warning", [
    # the shipped MuJoCo traces were recorded with torch's update, slower than numpy's
    (("--env", "Hopper-v5", "--preset", "mujoco"), "--no-numpy-update",
     "numpy_update: True (the traces': False; their learner"),
    # and the SpaceInvaders traces with the paper's two CNNs, before the shared trunk
    (("--env", "SpaceInvadersNoFrameskip-v4", "--preset", "atari"), "--no-shared-trunk",
     "shared_trunk: True (the traces': False; their learner updated the paper's two"),
], ids=["mujoco-numpy-update", "atari-shared-trunk"])
def test_plan_warns_where_the_workload_is_newer_than_its_traces(
        workload: tuple[str, ...], flag: str, warning: str) -> None:
    code, out = plan(*workload, "--backend", "local")
    assert code == 0 and warning in out, out
    code, out = plan(*workload, "--backend", "local", flag)
    assert code == 0 and "warning" not in out, out


def test_plan_says_when_its_target_is_beyond_what_the_traces_recorded() -> None:
    code, out = plan("--env", "CartPole-v1", "--backend", "local", "--target", "700")
    assert code == 0, out
    assert "the target 700 is above every mean reward the traces recorded" in out
    assert "they ran to 475" in out and "--target 475" in out
    code, out = plan("--env", "CartPole-v1", "--backend", "local", "--target", "400")
    assert code == 0 and "is above every mean reward" not in out


def test_plan_refuses_an_env_without_traces_and_says_how_to_record_them() -> None:
    code, out = plan("--env", "Pendulum-v1", "--backend", "local")
    assert code == 2
    assert "Pendulum-v1" in out and "minions deploy" in out and "--traces" in out


def test_plan_refuses_a_workload_the_traces_did_not_record() -> None:
    code, out = plan("--env", "CartPole-v1", "--steps-per-env", "64")
    assert code == 2
    assert "steps_per_env" in out and "traces" in out


def test_plan_refuses_a_backend_without_a_platform_model() -> None:
    code, out = plan("--env", "CartPole-v1", "--backend", "nonesuch")
    assert code == 2 and "nonesuch" in out


def test_replay_plays_the_recorded_counts_then_keeps_the_last() -> None:
    from minions.scheduling.base import RoundState

    replay = Replay([1, 3, 2])
    picks = [replay.decide(RoundState(k, 0, 0, 0, 0, 0, 0, 1.0, 8)) for k in range(5)]
    assert picks == [1, 3, 2, 2, 2]


def test_scheduler_train_plays_a_cloud_platform_and_list_shows_it(tmp_path: Path) -> None:
    runner = CliRunner()
    out = tmp_path / "fargate"
    config = tmp_path / "aws.toml"
    config.write_text("config_version = 2\n[run]\nactor_memory_gb = 2\n")  # a Fargate size
    result = runner.invoke(main, [
        "scheduler", "train", "--episodes", "2", "--episodes-per-update", "1",
        "--eval-episodes", "1", "--max-rounds", "5", "--backend", "aws", "--config",
        str(config), "--out", str(out)])
    assert result.exit_code == 0, result.output
    from minions.scheduling.model import load_model

    assert load_model(out / "best.pt").history[-1]["platform"] == "fargate"
    listed = runner.invoke(main, ["scheduler", "list", "--root", str(tmp_path)])
    assert listed.exit_code == 0, listed.output
    assert "CartPole-v1-imax8.pt" in listed.output     # the shipped model
    assert "fargate" in listed.output and str(out / "best.pt") in listed.output


@pytest.mark.parametrize("backend", ["local", "azure", "aws"])
@pytest.mark.parametrize(("env_id", "target", "runs"),
                         [("Hopper-v5", 600, 9), ("HalfCheetah-v5", 800, 9),
                          ("Humanoid-v5", 400, 8)])
def test_plan_forecasts_the_shipped_mujoco_tasks_on_every_backend(
        env_id: str, target: int, runs: int, backend: str) -> None:
    code, out = plan("--env", env_id, "--preset", "mujoco", "--target", str(target),
                     "--backend", backend, "--actor-memory-gb", "2", "--max-actors", "32",
                     "--actors", "4", "--json")
    assert code == 0, out
    report = json.loads(out)
    assert report["reached"] > 0.5
    assert len(report["traces"]["runs"]) == len(load_traces(env_id=env_id)) == runs
    assert report["platform"] == {"local": "local", "azure": "aci", "aws": "fargate"}[backend]


def test_a_gpu_learner_shortens_a_cnn_plan_and_only_bills_an_mlp_one() -> None:
    def forecast(*args: str) -> dict:
        code, out = plan("--backend", "aws", "--actor-memory-gb", "2", "--max-actors", "8",
                         "--actors", "8", "--json", *args)
        assert code == 0, out
        return json.loads(out)

    atari = ("--env", "SpaceInvadersNoFrameskip-v4", "--preset", "atari")
    cpu, gpu = forecast(*atari), forecast(*atari, "--learner-gpus", "1")
    assert gpu["time_s"]["median"] < 0.8 * cpu["time_s"]["median"]   # the CNN's update: 3x
    assert gpu["prices"]["learner_per_s"] > cpu["prices"]["learner_per_s"]
    assert any("Kaixhin/Rainbow#71" in note for note in gpu["notes"])
    mlp = ("--env", "CartPole-v1")
    cpu, gpu = forecast(*mlp), forecast(*mlp, "--learner-gpus", "1")
    assert gpu["time_s"]["median"] == pytest.approx(cpu["time_s"]["median"])
    assert gpu["cost"]["median"] > cpu["cost"]["median"]


def test_the_shipped_cloud_scale_models_are_listed_with_their_platforms() -> None:
    from minions.scheduling.cli import SHIPPED_MODELS
    from minions.scheduling.model import load_model

    tasks = {"CartPole-v1": "gpu (1x)", "Hopper-v5": "gpu (1x)", "HalfCheetah-v5": "gpu (1x)",
             "Humanoid-v5": "gpu (1x)", "SpaceInvadersNoFrameskip-v4": "gpu (3x)"}
    for env_id, gpu_learner in tasks.items():
        for platform in ("aci", "fargate"):
            model = load_model(SHIPPED_MODELS / f"{env_id}-imax32-{platform}.pt")
            assert model.task == env_id and model.max_actors == 32
            assert model.history[-1]["platform"] == platform
            # the paper's GPU learner: a model of its own, which says so
            gpu = load_model(SHIPPED_MODELS / f"{env_id}-imax32-{platform}-gpu.pt")
            assert gpu.task == env_id and gpu.history[-1]["platform"] == platform
            assert gpu.history[-1]["learner"] == gpu_learner   # a CNN's update gains, an MLP's not
    listed = CliRunner().invoke(main, ["scheduler", "list"])
    assert listed.exit_code == 0, listed.output
    assert "Hopper-v5-imax32-fargate.pt" in listed.output
    assert "Hopper-v5-imax32-fargate-gpu.pt" in listed.output and "gpu (1x)" in listed.output


def test_seed_spread_is_each_run_against_its_siblings_median(tmp_path: Path) -> None:
    source = Path(__file__).resolve().parents[1] / "minions" / "scheduling" / "traces"
    for name, origin in (("a4-x", "cartpole-a4-s0"), ("a4-y", "cartpole-a4-s0"),
                         ("a2-x", "cartpole-a2-s0")):
        shutil.copytree(source / origin, tmp_path / name)
    same = seed_spread(load_traces(tmp_path))
    assert [(s.actors, s.worst_time_error, s.worst_cost_error) for s in same] == [(4, 0.0, 0.0)]
    summary = tmp_path / "a4-y" / "summary.json"  # the same run, twice as long
    data = json.loads(summary.read_text())
    summary.write_text(json.dumps({**data, "wall_seconds": 2 * data["wall_seconds"]}))
    [four] = seed_spread(load_traces(tmp_path))
    # the short run predicted from the long one is 100% off, the long from the short -50%
    assert four.worst_time_error == pytest.approx(1.0) and four.worst_cost_error == 0.0
