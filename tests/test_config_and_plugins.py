"""Config validation names the field; missing plugins say what to install."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path

import pytest
from click.testing import CliRunner

from minions import plugins
from minions.backend import Backend
from minions.cli import main
from minions.config import (
    CONFIG_VERSION,
    PRESETS,
    Config,
    RunConfig,
    WorkloadConfig,
    load_config,
    load_run_config,
    plugin_options,
    run_config_record,
)
from minions.errors import ConfigError, PluginNotFoundError, WorkloadError
from minions.workload.envs import describe

MINIONS = [sys.executable, "-m", "minions.cli"]


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*MINIONS, *args], capture_output=True, text=True, cwd=cwd, timeout=120)


@pytest.mark.parametrize(("run", "workload", "field"), [
    ({"actors": "0"}, {}, "run.actors"),
    ({"actors": "four"}, {}, "run.actors"),
    ({"budget": "-1"}, {}, "run.budget"),
    ({"budget": "inf"}, {}, "run.budget"),
    ({"preset": "fastest"}, {}, "run.preset"),
    ({"actors": "40"}, {}, "run.actors"),
    ({}, {"learning_rate": "0"}, "workload.learning_rate"),
    ({}, {"gamma": "1.5"}, "workload.gamma"),
    ({}, {"hidden_sizes": "64,x"}, "workload.hidden_sizes"),
    ({}, {"normalize_advantages": "maybe"}, "workload.normalize_advantages"),
])
def test_bad_values_name_their_field(run: dict, workload: dict, field: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, run, workload)
    assert info.value.field == field
    assert field in str(info.value)


def test_toml_file_presets_and_flags_merge_in_order(tmp_path: Path) -> None:
    file = tmp_path / "run.toml"
    file.write_text('[run]\npreset = "paper"\nactors = 8\n[workload]\nepochs = 3\n'
                    '[backend.local]\nterminate_grace_s = 1.0\n')
    config = load_config(file, {"actors": "6"}, {})
    assert config.run.actors == 6                      # flag beats file
    assert config.workload.epochs == 3                 # file beats preset
    assert config.workload.learning_rate == PRESETS["paper"]["learning_rate"]  # preset
    assert config.workload.kl_coef == 0.2 and config.workload.clip_coef == 0.3
    assert config.backend_options == {"terminate_grace_s": 1.0}


def test_unknown_fields_and_tables_are_named(tmp_path: Path) -> None:
    file = tmp_path / "run.toml"
    file.write_text("[workload]\nlerning_rate = 0.1\n")
    with pytest.raises(ConfigError, match=r"workload\.lerning_rate"):
        load_config(file)
    file.write_text("[trainer]\nx = 1\n")
    with pytest.raises(ConfigError, match="trainer"):
        load_config(file)
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "missing.toml")


def test_cli_bad_flag_exits_2_naming_the_field(tmp_path: Path) -> None:
    result = cli("deploy", "--backend", "local", "--actors", "-3", cwd=tmp_path)
    assert result.returncode == 2
    assert "run.actors" in result.stderr and "Traceback" not in result.stderr


def test_unknown_env_id_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(WorkloadError, match="NoSuchEnv-v0"):
        describe("NoSuchEnv-v0")
    result = cli("deploy", "--env", "NoSuchEnv-v0", "--runs-root", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 2
    assert "unknown environment id 'NoSuchEnv-v0'" in result.stderr
    assert "Traceback" not in result.stderr


def test_missing_backend_names_the_package_to_install(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(plugins.INSTALL_HINTS, (plugins.BACKENDS, "nosuch"),
                        "pip install -e backends/nosuch")
    with pytest.raises(PluginNotFoundError, match=r"pip install -e backends/nosuch"):
        plugins.load(plugins.BACKENDS, "nosuch", Backend)
    result = cli("deploy", "--backend", "nosuch2", "--runs-root", str(tmp_path), cwd=tmp_path)
    assert result.returncode == 2
    assert "no backend named 'nosuch2' is installed (installed: " in result.stderr
    assert "'minions.backends' entry-point group" in result.stderr


def test_gc_and_doctor_use_the_config_files_backend(tmp_path: Path) -> None:
    """`minions gc --config aws.toml --all` must sweep AWS, not the local default."""
    (tmp_path / "cloud.toml").write_text('[run]\nbackend = "nosuch3"\n')
    for command in (["gc", "--all"], ["doctor"]):
        result = cli(*command, "--config", str(tmp_path / "cloud.toml"), cwd=tmp_path)
        assert result.returncode == 2, command
        assert "no backend named 'nosuch3' is installed" in result.stderr, command
    flag = cli("gc", "--all", "--config", str(tmp_path / "cloud.toml"), "--backend", "local",
               "--runs-root", str(tmp_path / "runs"), cwd=tmp_path)  # the flag wins
    assert flag.returncode == 0, flag.stderr


def test_install_hints_name_the_distributions_on_pypi() -> None:
    # a user who installed from PyPI has no checkout: the hint leads with the distribution
    root = Path(__file__).resolve().parents[1]
    for (group, name), hint in plugins.INSTALL_HINTS.items():
        project = tomllib.loads((root / "backends" / name / "pyproject.toml").read_text())
        assert group == plugins.BACKENDS
        assert hint.startswith(f"pip install {project['project']['name']} "), hint
        assert f"pip install -e backends/{name}` from a source checkout" in hint


def test_doctor_passes_locally_and_names_the_fix_when_a_check_fails(tmp_path: Path) -> None:
    ok = cli("doctor", "--backend", "local", cwd=tmp_path)
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "function runtime" in ok.stdout and "checks passed" in ok.stdout
    blocked = tmp_path / "a-file"
    blocked.write_text("")
    config = tmp_path / "run.toml"
    config.write_text(f'[run]\nruns_root = "{blocked}/runs"\n')
    bad = cli("doctor", "--backend", "local", "--config", str(config), cwd=tmp_path)
    assert bad.returncode == 1
    assert "FAIL runs folder" in bad.stdout and "fix: pass --runs-root" in bad.stdout


def test_backends_command_lists_the_local_backend(tmp_path: Path) -> None:
    result = cli("backends", cwd=tmp_path)
    assert result.returncode == 0
    assert "local" in result.stdout and "minions-local" in result.stdout
    assert "fixed" in result.stdout


@dataclass(frozen=True)
class ToyOptions:
    region: str = "home"
    subnets: tuple[str, ...] = ()
    port: int = 1
    endpoint: str | None = None
    rate: float = 1.0


def test_plugin_options_come_from_the_table_then_the_environment_then_aliases() -> None:
    env = {"TOY_REGION": "from-prefix", "REGION": "from-alias", "TOY_PORT": "7",
           "TOY_SUBNETS": "a, b,", "TOY_ENDPOINT": "", "TOY_RATE": ""}
    options = plugin_options(ToyOptions, "backend.toy", {"port": 9}, env, "TOY_",
                              {"region": ("REGION",)})
    assert options == ToyOptions(region="from-prefix", subnets=("a", "b"), port=9)
    alias_only = plugin_options(ToyOptions, "backend.toy", {}, {"REGION": "r"}, "TOY_",
                                 {"region": ("REGION",)})
    assert alias_only.region == "r"                  # an empty variable counts as unset
    with pytest.raises(ConfigError, match=r"`TOY_PORT`: 'x' is not an integer"):
        plugin_options(ToyOptions, "backend.toy", {}, {"TOY_PORT": "x"}, "TOY_")
    with pytest.raises(ConfigError, match=r"`backend\.toy\.rate`: True is not a number"):
        plugin_options(ToyOptions, "backend.toy", {"rate": True})
    with pytest.raises(ConfigError, match=r"backend\.toy\.prot.*not a known option.*port"):
        plugin_options(ToyOptions, "backend.toy", {"prot": 1})


def test_local_backend_options_are_typed_and_checked() -> None:
    from minions_local.config import LocalOptions

    options = LocalOptions.from_mapping({"terminate_grace_s": 1})
    assert options.terminate_grace_s == 1.0
    bad: list[tuple[dict[str, object], str]] = [
        ({"terminate_grace_s": "soon"}, "terminate_grace_s.*not a number"),
        ({"terminate_grace_s": -1}, "terminate_grace_s.*>= 0"),
        ({"vcpu_hour": 0.1}, r"backend\.local\.vcpu_hour.*not a known option"),  # the core's
        ({"faults": {"crash": 0.1}}, r"backend\.local\.faults.*not a known")]     # tables now
    for raw, match in bad:
        with pytest.raises(ConfigError, match=match):
            LocalOptions.from_mapping(raw)


def test_the_core_reads_prices_and_faults_out_of_a_backend_section() -> None:
    """[backend.NAME.prices] (USD per hour) and [backend.NAME.faults] are the core's:
    the backend gets the rest of its section, and the tables are checked by name."""
    from minions.backend_tables import HOUR_S, BackendSection
    from minions_local.config import ACI_LINUX_EAST_US as ACI

    section = BackendSection.split("local", {
        "terminate_grace_s": 1,
        "faults": {"crash": 0.1, "roles": ["actor"], "instances": 1},
        "prices": {"vcpu_hour": 0.036, "learner": {"gb_hour": 0.0}}})
    assert section.options == {"terminate_grace_s": 1}      # all the backend sees
    assert section.faults is not None
    assert json.loads(section.faults.for_instance("actor") or "") == {
        "crash": 0.1, "roles": ["actor"]}
    assert section.faults.for_instance("actor") is None     # instances = 1: only the first
    assert section.faults.for_instance("learner") is None   # not a role it names
    actor, learner = section.prices.apply(ACI, "actor"), section.prices.apply(ACI, "learner")
    assert actor.vcpu_second == pytest.approx(0.036 / HOUR_S)
    assert actor.gb_second == ACI.gb_second and "backend.local.prices" in actor.name
    assert learner.vcpu_second == pytest.approx(0.036 / HOUR_S) and learner.gb_second == 0.0
    assert BackendSection.split("local", {}).faults is None
    assert BackendSection.split("local", {}).prices.apply(ACI, "actor") == ACI
    refused: list[tuple[dict[str, object], str]] = [
            ({"faults": "crash"}, r"backend\.local\.faults.*must be a table"),
            ({"faults": {"crsh": 0.1}}, r"backend\.local\.faults\.crsh.*not a fault key"),
            ({"faults": {"crash": 0.1, "instances": 1.5}},
             r"backend\.local\.faults\.instances.*integer >= 0"),
            ({"prices": {"vcpu_hour": -1}}, r"backend\.local\.prices\.vcpu_hour.*price >= 0"),
            ({"prices": {"actor": {"gb_hour": -1}}},
             r"backend\.local\.prices\.actor\.gb_hour.*price >= 0"),
            ({"prices": {"vcpu_hour": "cheap"}}, r"prices\.vcpu_hour.*not a number")]
    for raw, match in refused:
        with pytest.raises(ConfigError, match=match):
            BackendSection.split("local", raw)


# ----------------------------------------------------------------------------- scheduler tables


def test_scheduler_table_file_then_alias_flags_then_scheduler_options(tmp_path: Path) -> None:
    file = tmp_path / "run.toml"
    file.write_text('[run]\nscheduler = "adapt"\n[scheduler.adapt]\nwindow = 3\n'
                    '[scheduler.increase]\nstep = 2\n')
    assert load_config(file).scheduler_options == {"window": 3}
    assert load_config(file, {"adapt_window": "4"}).scheduler_options == {"window": "4"}
    assert load_config(file, {"adapt_window": "4"}, {}, {"window": "6"}
                       ).scheduler_options == {"window": "6"}
    # an alias of another scheduler's key is not this one's option
    assert load_config(file, {"schedule_step": "9"}).scheduler_options == {"window": 3}
    inc = load_config(file, {"scheduler": "increase", "schedule_every": "5"})
    assert inc.scheduler_options == {"step": 2, "every": "5"}
    assert load_config(None, {"scheduler": "minions", "scheduler_sample": True}
                       ).scheduler_options == {"sample": True}


def test_version_2_files_say_where_the_old_run_fields_went(tmp_path: Path) -> None:
    file = tmp_path / "run.toml"
    file.write_text('[run]\nscheduler = "adapt"\nadapt_window = 3\n')
    with pytest.raises(ConfigError, match=r"`run\.adapt_window`: moved out of \[run\].*"
                                          r"`window = \.\.\.` in \[scheduler\.adapt\]"):
        load_config(file)
    file.write_text('config_version = 1\n[run]\nscheduler = "adapt"\nadapt_window = 3\n')
    assert load_config(file).scheduler_options == {"window": 3}
    file.write_text('scheduler = "adapt"\n')
    with pytest.raises(ConfigError, match=r"`scheduler`: must hold \[scheduler\.NAME\] tables"):
        load_config(file)
    file.write_text('[run]\nscheduler = "adapt"\n[scheduler]\nadapt = 5\n')
    with pytest.raises(ConfigError, match=r"`scheduler\.adapt`: must be a table"):
        load_config(file)


def _write_record(run_dir: Path, record: dict) -> Path:
    run_dir.mkdir(parents=True)
    (run_dir / "config.json").write_text(json.dumps(record, default=str))
    return run_dir


def test_config_json_carries_the_scheduler_options_for_resume(tmp_path: Path) -> None:
    config = load_config(None, {"scheduler": "increase", "actors": "1"}, {},
                         {"step": "2", "every": "3"})
    record = run_config_record(config, "r1")
    assert record["config_version"] == CONFIG_VERSION == 2
    assert record["scheduler"] == {"increase": {"step": "2", "every": "3"}}
    assert "schedule_step" not in record["run"]
    run_dir = _write_record(tmp_path / "r1", json.loads(json.dumps(record)))
    back, run_id = load_run_config(run_dir)
    assert run_id == "r1" and back.run == config.run
    assert back.scheduler_options == config.scheduler_options
    # [run] flags given with --resume, aliases included, still override
    again, _ = load_run_config(run_dir, {"schedule_every": "7"})
    assert again.scheduler_options == {"step": "2", "every": "7"}


def test_version_1_config_json_records_still_load(tmp_path: Path) -> None:
    """A record as minions wrote it before the [scheduler.NAME] tables (version 1):
    the five old [run] fields land in the recorded scheduler's table."""
    old_run = {**dataclasses.asdict(RunConfig()), "scheduler": "adapt", "schedule_step": 10,
               "schedule_every": 10, "adapt_window": 3, "scheduler_model": None,
               "scheduler_sample": False}
    record = {"config_version": 1, "minions": "0.1.0", "run_id": "old", "run": old_run,
              "workload": dataclasses.asdict(WorkloadConfig()), "backend": {}}
    run_dir = _write_record(tmp_path / "old", record)
    config, run_id = load_run_config(run_dir)
    assert run_id == "old" and config.run.scheduler == "adapt"
    assert config.scheduler_options == {"window": 3}
    from minions.scheduling import load_scheduler

    adapt = load_scheduler("adapt", config.run, 100.0, config.scheduler_options)
    assert adapt.options.window == 3
    model = tmp_path / "best.pt"
    model.write_bytes(b"")
    learned = {**old_run, "scheduler": "minions", "scheduler_model": str(model),
               "scheduler_sample": True}
    run_dir = _write_record(tmp_path / "old2", {**record, "run": learned})
    config, _ = load_run_config(run_dir)
    assert config.scheduler_options == {"model": str(model), "sample": True}
    # a version-1 record resumed with another scheduler gives that one its old fields
    config, _ = load_run_config(tmp_path / "old", {"scheduler": "decrease"})
    assert config.scheduler_options == {"step": 10, "every": 10}
    assert isinstance(config, Config)


def test_deploy_help_lists_the_scheduler_flags() -> None:
    result = CliRunner().invoke(main, ["deploy", "--help"], terminal_width=200)
    assert result.exit_code == 0, result.output
    for flag in ("--scheduler-option KEY=VALUE", "--schedule-step", "--schedule-every",
                 "--adapt-window", "--scheduler-model", "--scheduler-sample / --no-scheduler"):
        assert flag in result.output
    assert "sets `window` of [scheduler.adapt]" in " ".join(result.output.split())


@pytest.mark.parametrize(("args", "message"), [
    (["--scheduler", "adapt", "--adapt-window", "0"], "`scheduler.adapt.window`: 0 must be > 0"),
    (["--scheduler", "increase", "--actors", "1", "--schedule-every", "0"],
     "`scheduler.increase.every`: 0 must be > 0"),
    (["--scheduler", "adapt", "--adapt-window", "3", "--scheduler-option", "window=0"],
     "`scheduler.adapt.window`: 0 must be > 0"),
    (["--scheduler", "decrease", "--actors", "1", "--scheduler-option", "stepp=1"],
     "`scheduler.decrease.stepp`: is not a known option (known: every, step)"),
    (["--scheduler", "fixed", "--scheduler-option", "step=1"],
     "scheduler 'fixed' takes no options"),
    (["--scheduler", "minions", "--max-actors", "8", "--scheduler-model", "/no/such.pt"],
     "`scheduler.minions.model`: '/no/such.pt' does not exist"),
    (["--scheduler-option", "window"], "`--scheduler-option`: 'window' is not KEY=VALUE"),
    (["--resume", "runs/x", "--scheduler-option", "window=2"], "drop --config, "
     "--scheduler-option"),
])
def test_cli_scheduler_flags_fill_the_chosen_schedulers_table(
        tmp_path: Path, args: list[str], message: str) -> None:
    result = CliRunner().invoke(main, ["deploy", "--runs-root", str(tmp_path / "runs"),
                                       "--no-progress", *args])
    assert result.exit_code == 2, result.output
    assert message in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "runs").exists()                  # refused before the run started
