"""Options, Fargate sizes, prices and task states: the rules, without the emulator."""

from __future__ import annotations

from pathlib import Path

import pytest

from minions.backend import InstanceState, Resources
from minions.errors import ConfigError
from minions_aws import tasks
from minions_aws.config import AwsOptions
from minions_aws.fargate import VALID_SIZES, fargate_size, smallest_size_covering
from minions_aws.prices import BILLING_MINIMUM_S, fargate_sheet
from minions_aws.taskdef import TaskShape, definition, parse_family


def test_every_table_size_is_valid_and_others_name_the_valid_pairs() -> None:
    for cpu, memories in VALID_SIZES.items():
        for memory in memories:
            size = fargate_size(Resources(cpu / 1024, memory / 1024))
            assert (size.cpu_units, size.memory_mib) == (cpu, memory)
    with pytest.raises(ConfigError) as caught:
        fargate_size(Resources(1.0, 1.5), "run.actor_vcpus / run.actor_memory_gb")
    message = str(caught.value)
    assert "run.actor_vcpus / run.actor_memory_gb" in message
    assert "smallest valid size that covers it is 1 vCPU with 2 GB" in message
    assert "0.25 vCPU: 0.5, 1, 2 GB" in message and "16 vCPU: 32-120 GB in 8 GB steps" in message
    with pytest.raises(ConfigError, match="larger than any Fargate task"):
        fargate_size(Resources(32.0, 64.0))
    assert fargate_size(Resources(1.0, 1.5), round_up=True).memory_mib == 2048
    assert smallest_size_covering(3.0, 5.0) == fargate_size(Resources(4.0, 8.0))


def test_the_price_sheets_bill_per_second_with_the_one_minute_minimum() -> None:
    sheet = fargate_sheet()
    one = Resources(1.0, 2.0)
    assert sheet.minimum_s == BILLING_MINIMUM_S == 60.0 and sheet.granularity_s == 1.0
    assert sheet.cost(one, 5.0) == pytest.approx((0.04048 + 2 * 0.004445) / 60)
    assert sheet.cost(one, 90.4) == pytest.approx((0.04048 + 2 * 0.004445) / 3600 * 91)
    assert fargate_sheet("ARM64").vcpu_second < sheet.vcpu_second
    assert fargate_sheet(spot=True).vcpu_second < sheet.vcpu_second
    assert sheet.as_of and sheet.source.startswith("https://aws.amazon.com/fargate/pricing/")
    with pytest.raises(ValueError, match="x86_64 tasks only"):
        fargate_sheet("ARM64", spot=True)


def test_options_come_from_toml_then_environment_and_are_checked() -> None:
    env = {"MINIONS_AWS_SUBNETS": "subnet-a, subnet-b", "MINIONS_AWS_CLUSTER": "from-env",
           "MINIONS_AWS_ASSIGN_PUBLIC_IP": "false", "MINIONS_AWS_VCPU_QUOTA": "40",
           "AWS_REGION": "eu-west-1"}
    options = AwsOptions.from_mapping({"cluster": "from-toml"}, env)
    assert options.cluster == "from-toml" and options.region == "eu-west-1"
    assert options.subnets == ("subnet-a", "subnet-b") and options.vcpu_quota == 40
    assert options.assign_public_ip is False
    with pytest.raises(ConfigError, match=r"backend\.aws\.clustr.*not a known option"):
        AwsOptions.from_mapping({"clustr": "x"}, {})
    with pytest.raises(ConfigError, match="FARGATE_SPOT runs x86_64 tasks only"):
        AwsOptions.from_mapping({"capacity": "FARGATE_SPOT", "cpu_architecture": "ARM64"}, {})
    with pytest.raises(ConfigError, match="not an IAM role ARN"):
        AwsOptions.from_mapping({"task_role_arn": "minions-task"}, {})
    with pytest.raises(ConfigError, match=r"backend\.aws\.port.*not an integer"):
        AwsOptions.from_mapping({"port": "grpc"}, {})
    assert [n for n, _ in AwsOptions().missing_for_launch()] == [
        "image", "subnets", "security_group", "execution_role_arn"]


def test_task_families_record_role_and_size() -> None:
    options = AwsOptions(image="img", execution_role_arn="arn:aws:iam::123456789012:role/x")
    params = definition(options, TaskShape("actor", 1024, 2048, 0, "img"))
    shape = parse_family(params["family"])
    assert shape == TaskShape("actor", 1024, 2048, 0)
    container = params["containerDefinitions"][0]
    assert container["memory"] == 2048 and params["memory"] == "2048"   # moto needs both
    assert definition(options, TaskShape("actor", 1024, 2048, 0, "other"))["family"] != \
        params["family"]
    assert parse_family("webapp-7") is None


@pytest.mark.parametrize(("task", "state"), [
    ({"lastStatus": "PROVISIONING", "desiredStatus": "RUNNING"}, InstanceState.PENDING),
    ({"lastStatus": "RUNNING", "desiredStatus": "RUNNING"}, InstanceState.RUNNING),
    ({"lastStatus": "RUNNING", "desiredStatus": "STOPPED", "stopCode": "SpotInterruption"},
     InstanceState.FAILED),
    ({"lastStatus": "STOPPED", "stopCode": "TaskFailedToStart",
      "stoppedReason": "CannotPullContainerError"}, InstanceState.FAILED),
    ({"lastStatus": "STOPPED", "stoppedReason": tasks.STOPPED_BY_US}, InstanceState.STOPPED),
    ({"lastStatus": "STOPPED", "containers": [{"exitCode": 0}]}, InstanceState.STOPPED),
    ({"lastStatus": "STOPPED", "containers": [{"exitCode": 2}]}, InstanceState.FAILED),
])
def test_task_states(task: dict[str, object], state: InstanceState) -> None:
    assert tasks.state_of(task) == state


def test_spot_actors_are_billed_at_spot_rates_and_the_learner_on_demand(tmp_path: Path) -> None:
    from minions.backend import BackendContext
    from minions_aws.backend import AwsBackend

    spot = AwsBackend(BackendContext(runs_root=tmp_path, options={"capacity": "FARGATE_SPOT",
                                                                  "region": "us-east-1"}))
    assert spot.price_sheet_for("actor") == fargate_sheet(spot=True)
    assert spot.price_sheet_for("learner") == fargate_sheet(spot=False)
    on_demand = AwsBackend(BackendContext(runs_root=tmp_path, options={"region": "us-east-1"}))
    assert on_demand.price_sheet_for("actor") == fargate_sheet(spot=False)


def test_prices_are_overridden_by_the_cores_table_not_by_options(tmp_path: Path) -> None:
    from minions.backend_tables import open_backend

    opened = open_backend("aws", {"region": "us-east-1", "capacity": "FARGATE_SPOT",
                                  "prices": {"vcpu_hour": 1.0,
                                             "learner": {"gb_hour": 0.5}}}, tmp_path)
    actor, learner = opened.price_sheet("actor"), opened.price_sheet("learner")
    assert actor.vcpu_second == pytest.approx(1 / 3600)
    assert actor.gb_second == fargate_sheet(spot=True).gb_second      # Spot, not overridden
    assert learner.vcpu_second == pytest.approx(1 / 3600)
    assert learner.gb_second == pytest.approx(0.5 / 3600)
    assert opened.backend.price_sheet_for("actor") == fargate_sheet(spot=True)
    with pytest.raises(ConfigError, match=r"backend\.aws\.vcpu_hour.*not a known option"):
        AwsOptions.from_mapping({"vcpu_hour": 1.0}, {})
