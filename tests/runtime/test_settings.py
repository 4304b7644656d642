import pytest

from fedcdl.runtime.settings import ConfigError, RunConfig


def test_round_trip(tmp_path):
    cfg = RunConfig(rounds=3, seed=7).validate()
    cfg.save(tmp_path / "config.toml")
    assert RunConfig.load(tmp_path / "config.toml") == cfg


@pytest.mark.parametrize("data,needle", [
    ({"train": {"lr": -1.0}}, "[train] lr"),
    ({"train": {"lrr": 1.0}}, "[train] lrr: unknown key"),
    ({"run": {"mode": "p2p"}}, "[run] mode"),
    ({"run": {"rounds": "ten"}}, "[run] rounds: expected int"),
    ({"bus": {"kind": "zenoh", "zenoh_mode": "client"}}, "[bus] routers"),
    ({"extra": {}}, "unknown section"),
    ({"train": {"optimizer": "sgd", "momentum": 1.0}}, "[train] momentum: must be a number in [0, 1)"),
    ({"train": {"momentum": 0.9}}, "[train] momentum = 0.9 applies to optimizer = \"sgd\" only"),
])
def test_bad_values_name_the_key(data, needle):
    with pytest.raises(ConfigError) as err:
        RunConfig.from_dict(data)
    assert needle in str(err.value)


def test_missing_and_malformed_files(tmp_path):
    with pytest.raises(ConfigError, match="no such config"):
        RunConfig.load(tmp_path / "nope.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[run\nmode=")
    with pytest.raises(ConfigError, match="not valid TOML"):
        RunConfig.load(bad)


@pytest.mark.parametrize("given, needle", [
    ({"deadline_s": float("inf")}, "[bus] deadline_s: must be a finite number"),
    ({"deadline_s": float("nan")}, "[bus] deadline_s: must be a finite number"),
    ({"deadline_s": 0.0}, "[bus] deadline_s: must be a finite number"),
    ({"join_deadline_s": float("inf")}, "[bus] join_deadline_s: must be a finite number"),
    ({"lease_ms": 50}, "[bus] lease_ms: must lie in [500, 600000]"),
    ({"wan_loss": 1.0, "emulate_wan": True}, "[bus] wan_loss: must lie in [0, 1)"),
    ({"wan_loss": 0.1}, "set emulate_wan"),
    ({"min_silos": 12}, "[run] min_silos: 12 is more than the run's 11 silos"),
    ({"trim_fraction": 0.5}, "[train] trim_fraction"),
])
def test_every_wait_and_knob_is_bounded(given, needle):
    with pytest.raises(ConfigError) as info:
        RunConfig().with_overrides(**given)
    assert needle in str(info.value)


def test_overrides_keep_everything_not_given_and_names_are_unique():
    import dataclasses

    from fedcdl.runtime.settings import BusConfig, TrainConfig

    names = [f.name for cls in (RunConfig, TrainConfig, BusConfig) for f in dataclasses.fields(cls)
             if f.name not in ("train", "bus")]
    assert len(names) == len(set(names)), "flat setting names must be unique across sections"
    base = RunConfig().with_overrides(lr=0.05, rounds=3, **{"bus.deadline_s": 9.0})
    changed = base.with_overrides(rounds=4)
    assert (changed.train.lr, changed.rounds, changed.bus.deadline_s) == (0.05, 4, 9.0)
    assert changed.get("lr") == 0.05 and changed.get("bus.deadline_s") == 9.0
    assert RunConfig().bus.join_deadline(11) == 82.0 and base.with_overrides(join_deadline_s=5.0).bus.join_deadline(11) == 5.0


def test_explicit_endpoints_round_trip_and_name_each_process(tmp_path):
    """[bus] endpoints (a run placed over several hosts): one per process, coordinator first."""
    endpoints = ("tcp/10.0.0.1:7000", "tcp/10.0.0.2:7001", "tcp/10.0.0.3:7002")
    cfg = RunConfig(silos=2).with_overrides(**{"bus.kind": "zenoh", "bus.endpoints": list(endpoints)})
    cfg.save(tmp_path / "config.toml")
    assert RunConfig.load(tmp_path / "config.toml") == cfg
    assert cfg.bus.coordinator_endpoint() == endpoints[0] and cfg.bus.silo_endpoint(1) == endpoints[2]
    with pytest.raises(ConfigError, match=r"\[bus\] endpoints: 2 given, the run has 3 processes"):
        RunConfig(silos=2).with_overrides(**{"bus.endpoints": list(endpoints[:2])})
    with pytest.raises(ConfigError, match=r"\[bus\] endpoints: '10.0.0.1' is not an endpoint"):
        RunConfig.from_dict({"run": {"silos": 1}, "bus": {"endpoints": ["10.0.0.1", "tcp/b:2"]}})


def test_the_process_model_is_its_own_setting_and_older_files_still_read():
    assert (RunConfig().bus.kind, RunConfig().processes) == ("zenoh", "per_silo")  # fedcdl run's default
    memory = RunConfig().with_overrides(**{"bus.kind": "memory"})  # a bus kind alone brings its process model
    assert memory.processes == "one"
    with pytest.raises(ConfigError, match=r"\[run\] processes: 'one' with bus kind 'zenoh'"):
        RunConfig().with_overrides(processes="one")
    with pytest.raises(ConfigError, match=r"\[run\] processes: 'fork' is not one of"):
        RunConfig().with_overrides(processes="fork")
    # a config.toml written before the setting: its bus kind said where the roles ran
    assert RunConfig.from_dict({"bus": {"kind": "memory"}}).processes == "one"
    assert RunConfig.from_dict({"run": {"mode": "cll"}, "bus": {"kind": "zenoh"}}).processes == "per_silo"
    assert RunConfig.from_dict(memory.to_dict()) == memory
