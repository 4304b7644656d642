import pytest

from runtime.settings import ConfigError, RunConfig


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
