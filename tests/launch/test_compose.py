"""docker-compose topologies: the generated files, `fedcdl prepare`, and a real `--run-local`.

No Docker engine is needed: the files are checked against the compose-spec essentials and
parsed back; the committed Gaia file is pinned to the generator byte for byte, and a file
the same generator writes for a 3-site underlay is run as local processes (6 of them:
router, init, coordinator, 3 silos) and compared with the in-memory engine. The Gaia file
differs from it only in its count of silo services (11, checked above), which adds nothing
a real run could show but ~40 s of CPU.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from fedcdl.launch import compose
from fedcdl.cli.app import app
from fedcdl.launch.compose_local import RunOverrides, drop_option, option_value, plan_local, set_option
from fedcdl.runtime.settings import RunConfig

REPO = Path(__file__).resolve().parents[2]
GAIA = compose.ComposeSpec(topology="gaia", settings=(("overlay", "ring"),))
RUN_DIR = "/runs/dfl-cdl-dronet-gaia-ring-s0"


@pytest.fixture(scope="module")
def gaia_tiny(tmp_path_factory) -> Path:
    """The tiny synthetic preset for Gaia's 11 silos: 64x64 frames."""
    from fedcdl.learn.data import synthesize_preset

    return synthesize_preset(tmp_path_factory.mktemp("data") / "tiny11", "tiny", silos=11)


# ------------------------------------------------------------------------ generated files
def test_gaia_file_has_router_init_coordinator_and_one_service_per_silo():
    document = compose.compose_file(GAIA)
    services = document["services"]
    assert list(services) == ["router", "init", "coordinator"] + [f"silo-{i}" for i in range(11)]
    assert compose.validate_compose(document) == []
    assert document["volumes"] == {"runs": {}, "data": {}}

    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert router["command"][:2] == ["--listen", "tcp/0.0.0.0:7447"]
    assert "--no-multicast-scouting" in router["command"]
    assert router["healthcheck"]["test"][0] == "CMD-SHELL" and "8000" in router["healthcheck"]["test"][1]

    init = services["init"]
    assert init["build"] == "." and init["image"] == compose.FEDCDL_IMAGE and init["restart"] == "no"
    command = init["command"]
    assert command[0] == "prepare"
    assert option_value(command, "--router") == "tcp/router:7447"
    assert option_value(command, "--out") == RUN_DIR
    assert option_value(command, "--topology") == "gaia" and option_value(command, "--overlay") == "ring"
    assert option_value(command, "--mode") == "dfl" and option_value(command, "--algo") == "cdl"
    assert option_value(command, "--data") is None            # synthesized into the data volume ...
    assert init["environment"]["FEDCDL_CACHE"] == "/data"     # ... which is $FEDCDL_CACHE
    assert init["depends_on"] == {"router": {"condition": "service_healthy"}}

    coordinator = services["coordinator"]
    assert coordinator["command"] == ["coordinator", "--run-dir", RUN_DIR]
    for i in range(11):
        silo = services[f"silo-{i}"]
        assert silo["command"] == ["silo", "--run-dir", RUN_DIR, "--id", str(i)]
    for name in ["coordinator"] + [f"silo-{i}" for i in range(11)]:
        service = services[name]
        assert service["image"] == compose.FEDCDL_IMAGE and service["pull_policy"] == "never"
        assert service["depends_on"] == {"router": {"condition": "service_healthy"},
                                         "init": {"condition": "service_completed_successfully"}}
        assert service["environment"]["OMP_NUM_THREADS"] == "1"
        assert service["volumes"] == ["runs:/runs", "data:/data"]
        assert service["shm_size"] == "256m"
        test = service["healthcheck"]["test"]
        assert test[:3] == ["CMD", "test", "-f"] and test[3].startswith(RUN_DIR + "/records/")
        assert service["restart"] == "no"


def test_exodus_file_has_79_silo_services():
    document = compose.compose_file(compose.ComposeSpec(topology="exodus", settings=(("overlay", "ring"),)))
    services = document["services"]
    silos = [name for name in services if name.startswith("silo-")]
    assert silos == [f"silo-{i}" for i in range(79)]
    assert compose.validate_compose(document) == []
    run_dir = "/runs/dfl-cdl-dronet-exodus-ring-s0"
    assert services["silo-78"]["command"] == ["silo", "--run-dir", run_dir, "--id", "78"]
    assert option_value(services["init"]["command"], "--topology") == "exodus"
    assert all(services[name]["depends_on"]["router"] == {"condition": "service_healthy"} for name in silos)


def test_a_random_or_file_topology_gets_a_project_name_and_run_id_compose_accepts():
    from fedcdl.launch.data import topology_slug

    assert topology_slug("random:200:7") == "random-200-7" and topology_slug("/srv/nets/Campus.gml") == "campus"
    from fedcdl.launch.runner import new_run_id  # `fedcdl run`'s ids name the topology the same way
    from fedcdl.runtime.settings import RunConfig

    assert new_run_id(RunConfig(topology="/srv/nets/Campus.gml", seed=3)).startswith("dfl-cdl-dronet-campus-s3-")
    spec = compose.ComposeSpec(topology="random:3", settings=(("overlay", "ring"),))
    document = compose.compose_file(spec)
    # no top-level name: (Compose v1.29 rejects it); the header's commands pass the project as -p
    assert "name" not in document and spec.project == "fedcdl-random-3"
    assert "-p fedcdl-random-3" in compose.header(spec) and spec.run_id == "dfl-cdl-dronet-random-3-ring-s0"
    assert sorted(n for n in document["services"] if n.startswith("silo-")) == ["silo-0", "silo-1", "silo-2"]
    assert compose.validate_compose(document) == []


def test_sfl_and_a_host_data_folder():
    spec = compose.ComposeSpec(topology="gaia", settings=(("mode", "sfl"),), data="/srv/fedcdl/gaia")
    document = compose.compose_file(spec)
    init = document["services"]["init"]
    assert option_value(init["command"], "--data") == "/data" and option_value(init["command"], "--mode") == "sfl"
    assert "--image-size" not in init["command"]  # the dataset's frames have their own size
    assert init["volumes"] == ["runs:/runs", "/srv/fedcdl/gaia:/data:ro"]
    assert document["volumes"] == {"runs": {}}
    assert document["services"]["coordinator"]["command"] == ["coordinator", "--run-dir", "/runs/sfl-cdl-dronet-gaia-s0"]
    assert compose.validate_compose(document) == []
    with pytest.raises(ValueError, match="cll"):
        compose.compose_file(compose.ComposeSpec(topology="gaia", settings=(("mode", "cll"),)))


def test_committed_file_is_what_the_generator_writes(tmp_path):
    committed = (REPO / "docker-compose.yml").read_bytes()
    assert committed == compose.render(GAIA, "docker-compose.yml").encode()
    assert committed.startswith(b"# docker-compose.yml: written by `fedcdl compose --topology gaia --overlay ring "
                                b"--out docker-compose.yml`")
    out = tmp_path / "docker-compose.yml"
    result = CliRunner().invoke(app, ["compose", "--topology", "gaia", "--overlay", "ring", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.read_bytes() == committed


@pytest.mark.parametrize("spec", [GAIA, compose.ComposeSpec(topology="exodus", settings=(("overlay", "mst"),), data="/d"),
                                  compose.ComposeSpec(topology="gaia", settings=(("mode", "sfl"), ("rounds", 3), ("deadline_s", 2.5)))])
def test_yaml_reads_back_as_the_document(spec):
    text = compose.render(spec)
    assert compose.parse_yaml(text) == compose.compose_file(spec)
    import yaml  # a test dependency (pyproject's `test` extra): Docker Compose's own reading

    assert yaml.safe_load(text) == compose.compose_file(spec)


def test_the_header_names_the_file_written_and_its_project(tmp_path):
    out = tmp_path / "exodus.yml"
    result = CliRunner().invoke(app, ["compose", "--topology", "exodus", "--overlay", "mst", "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    first = text.splitlines()[0]
    assert first == "# exodus.yml: written by `fedcdl compose --topology exodus --overlay mst --out exodus.yml`."
    assert "docker compose -p fedcdl-exodus -f exodus.yml up -d" in text
    assert "fedcdl compose --run-local exodus.yml" in text and "docker-compose.yml" not in text
    assert "-p fedcdl-exodus" in result.output
    printed = CliRunner().invoke(app, ["compose", "--topology", "random:3"])
    assert printed.exit_code == 0 and printed.output.startswith(
        "# Written by `fedcdl compose --topology random:3` (to standard output).\n")


def test_host_network_file_keeps_every_endpoint_on_loopback():
    spec = compose.ComposeSpec(topology="random:3", settings=(("overlay", "ring"),), network="host",
                               router_kind="fedcdl", router_port=17447)
    document = compose.compose_file(spec)
    services = document["services"]
    assert compose.validate_compose(document) == []
    assert all(service["network_mode"] == "host" for service in services.values())
    router = services["router"]
    # the project's own router: the fedcdl image, listening on loopback only
    assert router["image"] == compose.FEDCDL_IMAGE and router["pull_policy"] == "never"
    assert router["command"] == ["router", "--listen", "tcp/127.0.0.1:17447"]
    assert router["healthcheck"]["test"][:2] == ["CMD", "python3"] and "17447" in router["healthcheck"]["test"][3]
    assert option_value(services["init"]["command"], "--router") == "tcp/127.0.0.1:17447"
    text = compose.render(spec)
    assert "0.0.0.0" not in text and "tcp/router:" not in text
    zenohd = compose.compose_file(compose.ComposeSpec(topology="random:3", network="host", router_port=17447,
                                                      rest_port=17448))["services"]["router"]
    assert zenohd["command"] == ["--listen", "tcp/127.0.0.1:17447", "--no-multicast-scouting",
                                 "--rest-http-port", "17448"]
    for bad in (dict(network="overlay"), dict(router_kind="mosquitto"), dict(router_port=0),
                dict(router_port=8000, rest_port=8000)):
        with pytest.raises(ValueError):
            compose.compose_file(compose.ComposeSpec(topology="random:3", **bad))


def test_config_and_set_reach_the_run_the_file_prepares(triangle, tmp_path):
    """`compose --config FILE --set K=V` as `run` takes them: the init command carries every
    setting that is not a default, so `fedcdl prepare` in the container writes the same run."""
    base = RunConfig().with_overrides(topology="random:3", rounds=4, lr=0.003, weight_decay=0.0,
                                      **{"bus.lease_ms": 1500, "bus.mac": "blake3"})
    config_file = base.save(tmp_path / "mine.toml")
    out = tmp_path / "mine.yml"
    result = CliRunner().invoke(app, ["compose", "--config", str(config_file), "--set", "train.lr=0.002",
                                      "--set", "eval_frames=64", "--batch-size", "8", "--out", str(out)])
    assert result.exit_code == 0, result.output
    text = out.read_text()
    assert text.splitlines()[0] == (f"# mine.yml: written by `fedcdl compose --topology random:3 --config "
                                    f"{config_file} --batch-size 8 --set train.lr=0.002 --set eval_frames=64 "
                                    f"--out mine.yml`.")
    init = compose.parse_yaml(text)["services"]["init"]["command"]
    assert option_value(init, "--topology") == "random:3" and option_value(init, "--rounds") == "4"
    sets = [word for flag, word in zip(init, init[1:]) if flag == "--set"]
    assert sets == ["bus.lease_ms=1500", "bus.mac=\"blake3\"", "eval_frames=64", "train.lr=0.002",
                    "train.weight_decay=0.0"]
    # the container's `fedcdl prepare`, run here on the file's own arguments
    run_dir = tmp_path / "prepared"
    prepare = drop_option(set_option(init, "--out", str(run_dir)), "--image-size")
    result = CliRunner().invoke(app, prepare + ["--data", str(triangle[1])])
    assert result.exit_code == 0, result.output
    prepared = RunConfig.load(run_dir / "config.toml")
    wanted = base.with_overrides(lr=0.002, eval_frames=64, batch_size=8)
    assert (prepared.rounds, prepared.train.lr, prepared.train.weight_decay, prepared.eval_frames) == (4, 0.002, 0.0, 64)
    assert (prepared.bus.lease_ms, prepared.bus.mac, prepared.train.batch_size) == (1500, "blake3", 8)
    same = {k: v for k, v in compose._flat(prepared.to_dict()).items() if k not in compose.NOT_CARRIED}
    assert same == {k: v for k, v in compose._flat(wanted.to_dict()).items() if k not in compose.NOT_CARRIED}
    # bad input: one line, exit 2, nothing written
    for args in (["--config", str(tmp_path / "none.toml")], ["--topology", "gaia", "--set", "nokey"],
                 ["--topology", "gaia", "--set", "train.nosuch=1"]):
        bad = tmp_path / "bad.yml"
        result = CliRunner().invoke(app, ["compose", *args, "--out", str(bad)])
        assert result.exit_code == 2 and not bad.exists(), (args, result.output)


def test_yaml_scalars_that_need_quotes_are_quoted():
    document = {"a": {"restart": "no", "n": "1", "on": "on", "f": "1.5", "s": "x: y", "h": "a #b",
                      "empty": "", "t": True, "i": 3, "e": [], "m": {}, "list": ["runs:/runs", "-x"]}}
    text = compose.to_yaml(document)
    assert 'restart: "no"' in text and '"n": "1"' in text and '"on": "on"' in text and '- "-x"' in text
    assert compose.parse_yaml(text) == document


def test_parser_reads_hand_edited_files():
    text = """# a comment
services:
  router:   # the router
    image: 'eclipse/zenoh:1.6.2'
    command: [--listen, "tcp/0.0.0.0:7447"]
    environment:
      - RUST_LOG=info
    ports:
    - "7447:7447"
volumes:
  runs:
"""
    document = compose.parse_yaml(text)
    assert document == {"services": {"router": {"image": "eclipse/zenoh:1.6.2",
                                                "command": ["--listen", "tcp/0.0.0.0:7447"],
                                                "environment": ["RUST_LOG=info"], "ports": ["7447:7447"]}},
                        "volumes": {"runs": None}}
    with pytest.raises(compose.YamlError, match=":3"):
        compose.parse_yaml("a:\n  b: 1\n    c: 2\n")


def test_validate_finds_what_docker_compose_would_reject():
    document = compose.compose_file(GAIA)
    del document["services"]["router"]["healthcheck"]
    document["services"]["silo-0"]["volumes"].append("scratch:/scratch")
    document["services"]["init"]["depends_on"]["silo-1"] = {"condition": "service_started"}
    problems = " | ".join(compose.validate_compose(document))
    assert "no healthcheck" in problems and "'scratch' is not declared" in problems and "cycle" in problems


def test_set_option_replaces_or_appends():
    assert set_option(["prepare", "--rounds", "10"], "--rounds", "2") == ["prepare", "--rounds", "2"]
    assert set_option(["prepare", "--rounds=10"], "--rounds", "2") == ["prepare", "--rounds=2"]
    assert set_option(["prepare"], "--data", "/x") == ["prepare", "--data", "/x"]
    assert drop_option(["prepare", "--image-size", "200", "--x", "--image-size=64"], "--image-size") == ["prepare", "--x"]


# ------------------------------------------------------------------------ prepare, planning
def test_prepare_writes_a_client_mode_run_directory(gaia_tiny, tmp_path):
    out = tmp_path / "run"
    args = ["prepare", "--topology", "gaia", "--rounds", "2", "--data", str(gaia_tiny), "--router",
            "tcp/router:7447", "--router", "tcp/otherhost:7447", "--run-id", "compose-test", "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    config = RunConfig.load(out / "config.toml")
    assert (config.run_id, config.silos, config.rounds) == ("compose-test", 11, 2)
    assert (config.bus.kind, config.bus.zenoh_mode) == ("zenoh", "client")
    assert config.bus.routers == ("tcp/router:7447", "tcp/otherhost:7447") and config.bus.base_port == 0
    assert config.data == str(gaia_tiny.resolve())
    assert stat.S_IMODE(os.stat(out / "secret").st_mode) == 0o600
    secret = (out / "secret").read_text()
    again = CliRunner().invoke(app, args)
    assert again.exit_code != 0 and "--overwrite" in again.output
    (out / "summary.json").write_text("{}")
    assert CliRunner().invoke(app, args + ["--overwrite"]).exit_code == 0
    assert not (out / "summary.json").exists() and (out / "secret").read_text() != secret
    assert CliRunner().invoke(app, ["prepare", "--mode", "cll", "--out", str(tmp_path / "x"),
                                    "--router", "tcp/r:7447"]).exit_code != 0


def test_run_local_plan_rewrites_container_paths_and_the_router(tmp_path):
    document = compose.compose_file(GAIA)
    plan = {s.name: s for s in plan_local(document, REPO, tmp_path, RunOverrides(rounds=2, data="/local/tiny"))}
    router = plan["router"]
    assert router.argv[-3:] == ["router", "--listen", f"tcp/127.0.0.1:{router.router_port}"]
    init = plan["init"].argv
    assert init[:3] == [sys.executable, "-m", "fedcdl"] and init[3] == "prepare"
    assert option_value(init, "--router") == f"tcp/127.0.0.1:{router.router_port}"
    assert option_value(init, "--out") == str(tmp_path / "runs" / "dfl-cdl-dronet-gaia-ring-s0")
    assert option_value(init, "--rounds") == "2" and option_value(init, "--data") == "/local/tiny"
    assert "--image-size" not in init  # the file's synthetic-set size does not apply to the given data
    assert plan["init"].env["FEDCDL_CACHE"] == str(tmp_path / "data")
    silo = plan["silo-3"]
    assert silo.argv[3:] == ["silo", "--run-dir", str(tmp_path / "runs" / "dfl-cdl-dronet-gaia-ring-s0"), "--id", "3"]
    assert silo.health == ["test", "-f", str(tmp_path / "runs" / "dfl-cdl-dronet-gaia-ring-s0" / "records" / "silo-3.jsonl")]
    assert silo.depends == {"router": "service_healthy", "init": "service_completed_successfully"}


def test_run_local_plan_of_a_host_network_file_moves_the_router_to_a_free_port(tmp_path):
    spec = compose.ComposeSpec(topology="random:3", network="host", router_kind="fedcdl", router_port=7447)
    plan = {s.name: s for s in plan_local(compose.compose_file(spec), REPO, tmp_path)}
    router = plan["router"]
    assert router.router_port is not None and router.router_port != 7447
    assert router.argv[-3:] == ["router", "--listen", f"tcp/127.0.0.1:{router.router_port}"]
    assert option_value(plan["init"].argv, "--router") == f"tcp/127.0.0.1:{router.router_port}"


# ------------------------------------------------------------------------ a real run-local
def _stop(proc: subprocess.Popen) -> None:
    """End the run-local process we started (it ends its own children, by PID)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.process
def test_run_local_of_a_generated_file_matches_the_in_memory_run(triangle, tmp_path):
    from fedcdl.launch.runner import execute, resolve
    from fedcdl.runtime.rundir import RunDir

    _, data = triangle
    # the file the container test runs: host network, the project's own router, on loopback
    spec = compose.ComposeSpec(topology="random:3", settings=(("overlay", "ring"),), network="host",
                               router_kind="fedcdl")
    path = tmp_path / "docker-compose.yml"
    path.write_text(compose.render(spec))
    started = time.monotonic()
    workdir = tmp_path / "local"
    command = [sys.executable, "-m", "fedcdl", "compose", "--run-local", str(path),
               "--rounds", "2", "--batch-size", "8", "--data", str(data), "--deadline", "30",
               "--workdir", str(workdir), "--timeout", "150"]
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        output, _ = proc.communicate(timeout=180)
    except subprocess.TimeoutExpired:
        _stop(proc)
        output = proc.communicate()[0]
        pytest.fail(f"run-local did not finish:\n{output}")
    finally:
        _stop(proc)
    run_dir = workdir / "runs" / "dfl-cdl-dronet-random-3-ring-s0"
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted((run_dir / "logs").glob("*.log"))) \
        if (run_dir / "logs").is_dir() else ""
    assert proc.returncode == 0, output + logs
    assert str(run_dir) in output
    local = json.loads((run_dir / "summary.json").read_text())
    # the layout of a local launch: config, secret, records, backbones, logs, pids
    assert (run_dir / "config.toml").exists() and (run_dir / "pids.json").exists()
    assert sorted(p.name for p in (run_dir / "backbones").glob("silo-*.safetensors")) == \
        [f"silo-{i}.safetensors" for i in range(3)]
    config = RunConfig.load(run_dir / "config.toml")
    assert config.bus.zenoh_mode == "client" and config.rounds == 2 and config.topology == "random:3"
    # every process the run started is gone
    pids = json.loads((run_dir / "pids.json").read_text())
    assert {"router", "coordinator", "silo-0", "silo-1", "silo-2"} <= set(pids)
    for name, pid in pids.items():
        if name != "launcher":
            assert not Path(f"/proc/{pid}").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text(), name

    settings = resolve(RunConfig().with_overrides(topology="random:3", overlay="ring", rounds=2, seed=0, data=str(data),
                                                  batch_size=8, **{"bus.kind": "memory"}))
    assert execute(settings, RunDir(tmp_path / "memory"))[0] == 0
    memory = json.loads((tmp_path / "memory" / "summary.json").read_text())
    assert len(local["backbone_hashes"]) == 3
    assert local["backbone_hashes"] == memory["backbone_hashes"]
    assert local["rmse"] == memory["rmse"]
    print(f"run-local + memory run: {time.monotonic() - started:.1f} s")
