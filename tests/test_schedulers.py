"""The baseline schedules, each checked against its formula; scheduler options."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

from minions.config import RunConfig, load_config, opt, positive
from minions.errors import ConfigError, PluginNotFoundError
from minions.scheduling import RoundState, Scheduler, load_scheduler
from minions.scheduling.base import scheduler_options


def state(k: int, reward: float = 0.0, max_actors: int = 32) -> RoundState:
    return RoundState(k, 0.0, reward, 0.0, 0.0, 0.0, 0.0, 1.0, max_actors)


def run(**overrides: str) -> RunConfig:
    return load_config(None, {"max_actors": "32", **overrides}).run


def test_fixed_and_max() -> None:
    fixed = load_scheduler("fixed", run(actors="6"))
    assert [fixed.decide(state(k)) for k in range(5)] == [6] * 5
    assert load_scheduler("max", run()).decide(state(3)) == 32


def test_increase_and_decrease_step_every_n_rounds_within_bounds() -> None:
    options = {"step": "10", "every": "10"}
    inc = load_scheduler("increase", run(actors="2"), options=options)
    dec = load_scheduler("decrease", run(actors="30"), options=options)
    # round k sees the state of round k-1
    assert [inc.decide(state(k - 1)) for k in (1, 10, 11, 21, 31, 41)] == [2, 2, 12, 22, 32, 32]
    assert [dec.decide(state(k - 1)) for k in (1, 10, 11, 21, 31)] == [30, 30, 20, 10, 1]
    every_3 = load_scheduler("increase", run(actors="1"), options={"step": 2, "every": 3})
    assert [every_3.decide(state(k - 1)) for k in (1, 3, 4, 7)] == [1, 1, 3, 5]


def test_adapt_follows_the_reward_ratio_over_the_last_n_rounds() -> None:
    adapt = load_scheduler("adapt", run(), target=100.0, options={"window": 5})
    assert adapt.decide(state(0)) == 1                     # nothing measured yet
    decisions = [adapt.decide(state(k, reward=r)) for k, r in
                 enumerate([10, 20, 30, 40, 50, 100, 100], start=1)]
    # mean of the last <= 5 rewards / J * I_max, clipped to [1, 32]
    expected = [round(m / 100 * 32) for m in (10, 15, 20, 25, 30, 48, 64)]
    assert decisions == [min(32, max(1, e)) for e in expected]
    assert adapt.decide(state(8, reward=-50)) >= 1
    short = load_scheduler("adapt", run(), target=100.0, options={"window": 1})
    assert [short.decide(state(k, reward=r)) for k, r in ((1, 50), (2, 25))] == [16, 8]


def test_i_max_comes_from_the_round_state_after_a_quota_cut() -> None:
    """The trainer cuts I_max to the backend's quota (RoundState.max_actors = 5 here,
    the config says 32): no scheduler may go above the cut."""
    config = run(actors="8")
    cut = [state(k, reward=r, max_actors=5) for k, r in enumerate([0, 500, 500, 80, 500])]
    for name, target in [("max", None), ("adapt", 100.0), ("adapt", None), ("fixed", None),
                         ("increase", None)]:
        scheduler = load_scheduler(name, config, target)
        decisions = [scheduler.decide(s) for s in cut]
        assert all(1 <= d <= 5 for d in decisions), (name, decisions)
        assert max(decisions) == 5, (name, decisions)   # and reaches the cut I_max
        assert 1 <= scheduler.forecast(cut[-1]) <= 5
    # the same schedulers see the uncut I_max when the state carries it
    assert load_scheduler("max", config).decide(state(1)) == 32
    adapt = load_scheduler("adapt", config, 100.0)
    assert [adapt.decide(state(k, 500.0)) for k in (1, 2)] == [32, 32]


def test_unknown_scheduler_is_a_clear_error() -> None:
    with pytest.raises(PluginNotFoundError, match="no scheduler named 'oracle'"):
        load_scheduler("oracle", run())


def test_unknown_and_bad_options_are_refused_naming_the_key() -> None:
    with pytest.raises(ConfigError, match=r"`scheduler\.adapt\.windw`.*not a known option"
                                          r".*known: window"):
        load_scheduler("adapt", run(), 100.0, {"windw": 3})
    with pytest.raises(ConfigError, match=r"`scheduler\.increase\.step`: 0 must be > 0"):
        load_scheduler("increase", run(actors="1"), options={"step": "0"})
    with pytest.raises(ConfigError, match=r"`scheduler\.decrease\.every`: 'often' is not an "
                                          r"integer"):
        load_scheduler("decrease", run(actors="1"), options={"every": "often"})


@pytest.mark.parametrize("name", ["fixed", "max"])
def test_a_table_for_a_scheduler_without_options_is_refused(name: str) -> None:
    with pytest.raises(ConfigError, match=rf"`scheduler\.{name}`: sets step, but scheduler "
                                          rf"'{name}' takes no options.*remove the "
                                          rf"\[scheduler\.{name}\] table"):
        load_scheduler(name, run(), options={"step": 1})
    assert load_scheduler(name, run(), options={}).options is None


# ----------------------------------------------------------------------------- a plugin


@dataclass(frozen=True)
class RampOptions:
    start: int = opt(2, "actors of round 1", positive)
    per_round: float = opt(1.0, "actors added per round")


class RampScheduler(Scheduler):
    """A third-party scheduler with options of its own, registered by `ramp_plugin`."""

    name = "ramp"
    Options = RampOptions
    options: RampOptions

    def decide(self, state: RoundState) -> int:
        return self.clip(self.options.start + round(self.options.per_round * state.round),
                         state)


@pytest.fixture
def ramp_plugin(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Install `ramp` in the minions.schedulers group the way a distribution does: a
    dist-info folder with entry_points.txt on sys.path."""
    dist = tmp_path / "site" / "minions_ramp-0.1.dist-info"
    dist.mkdir(parents=True)
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: minions-ramp\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(
        f"[minions.schedulers]\nramp = {__name__}:RampScheduler\n")
    monkeypatch.syspath_prepend(str(tmp_path / "site"))


def test_a_third_party_scheduler_gets_its_own_table(ramp_plugin: None, tmp_path: Path) -> None:
    from minions.trainer import Trainer

    file = tmp_path / "run.toml"
    file.write_text('[run]\nscheduler = "ramp"\nmax_actors = 6\n'
                    '[scheduler.ramp]\nstart = 3\n'
                    '[scheduler.adapt]\nwindow = 2\n')          # another scheduler's: unused
    config = load_config(file, {"runs_root": str(tmp_path / "runs")}, {},
                         {"per_round": "0.5"})              # --scheduler-option per_round=0.5
    assert config.scheduler_options == {"start": 3, "per_round": "0.5"}
    scheduler = Trainer(config).scheduler                # the trainer's own construction
    assert isinstance(scheduler, RampScheduler)
    assert scheduler.options == RampOptions(start=3, per_round=0.5)
    assert [scheduler.decide(state(k, max_actors=6)) for k in (0, 2, 4, 9)] == [3, 4, 5, 6]
    assert load_scheduler("ramp", config.run).options == RampOptions()    # no table: defaults
    with pytest.raises(ConfigError, match=r"scheduler\.ramp\.strt.*known: per_round, start"):
        load_scheduler("ramp", config.run, options={"strt": 1})
    with pytest.raises(ConfigError, match=r"scheduler\.ramp\.start`: 0 must be > 0"):
        load_scheduler("ramp", config.run, options={"start": 0})


def test_options_that_are_not_a_dataclass_are_a_plugin_error() -> None:
    class Broken(RampScheduler):
        Options = dict  # type: ignore[assignment]

    with pytest.raises(PluginNotFoundError, match="not a dataclass"):
        scheduler_options(Broken, "broken", {})
