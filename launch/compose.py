"""A docker-compose topology: one service per process of a client-mode Zenoh run.

``compose_file(ComposeSpec(...))`` is the document (a plain dict, the compose-spec subset
we use) and ``to_yaml`` writes it as a normal, readable, deterministic docker-compose.yml.
The services are the processes a local launch starts, plus the two a container run needs:

    router        a Zenoh router: the official zenohd image, or ``fedcdl router`` from the
                  fedcdl image (``router_kind="fedcdl"``: no second image to pull)
    init          ``fedcdl prepare``: config.toml + secret (+ synthetic data) into the volumes
    coordinator   ``fedcdl coordinator --run-dir /runs/<run>``
    silo-<i>      ``fedcdl silo --run-dir /runs/<run> --id <i>``, i = 0 .. N-1

Every fedcdl service is a Zenoh client of the router and mounts the same two volumes:
``runs`` at /runs (the run directory, same layout as a local launch) and ``data`` at /data
(the dataset; a host folder, read-only, when ``--data`` is given). On the compose network
(``network="bridge"``) the router is ``tcp/router:7447``; with ``network="host"`` every
service shares the host's network and the router listens on ``tcp/127.0.0.1:<router_port>``
only, so nothing leaves the machine. The file has no top-level ``name:`` (Compose v1.29
rejects it): the project name comes from ``-p``, and the header's commands pass it.

The run's settings are the defaults, or a config file's, with the given ones applied, as
`fedcdl run` takes them; the ``init`` command carries every one that differs from the
defaults (flags for the common ones, ``--set KEY=VALUE`` for the rest), so the file needs
nothing from the host it was written on. PyYAML is not a dependency: :func:`to_yaml`
emits, and :func:`parse_yaml` reads back, the block-style subset below (mappings,
sequences, scalars, one-line JSON-style flow sequences).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fedcdl.runtime.settings import RunConfig
from fedcdl.launch.data import topology_slug

ROUTER_IMAGE = "eclipse/zenoh:1.6.2"   # zenohd; any 1.x router speaks to the 1.x Python clients
FEDCDL_IMAGE = "fedcdl:latest"         # built from the top-level Dockerfile by the `init` service
ROUTER_SERVICE = "router"
ROUTER_PORT = 7447
ROUTER_REST_PORT = 8000                # zenohd REST plugin: the router's healthcheck reads it
ROUTER_ENDPOINT = f"tcp/{ROUTER_SERVICE}:{ROUTER_PORT}"
ROUTER_KINDS = ("zenohd", "fedcdl")    # the official router image, or `fedcdl router` from the fedcdl image
NETWORKS = ("bridge", "host")          # the compose project's network, or the host's (loopback endpoints)
RUNS_MOUNT = "/runs"
DATA_MOUNT = "/data"
SHM_SIZE = "256m"                      # > a process's Zenoh shared-memory pool (four messages; 64 MiB if unknown)
COMPOSE_MODES = ("sfl", "dfl")         # cll is one process: nothing to compose
PROCESS_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}


# Run settings the generated file's `init` service passes to `fedcdl prepare`, as flags:
# written out whatever their value, so a reader sees the run in the file.
PREPARE_FLAGS = (("mode", "--mode"), ("algo", "--algo"), ("model", "--model"), ("topology", "--topology"),
                 ("overlay", "--overlay"), ("rounds", "--rounds"), ("local_steps", "--local-steps"),
                 ("seed", "--seed"), ("batch_size", "--batch-size"))
FLAG_OF = {"mode": "--mode", "algo": "--algo", "model": "--model", "topology": "--topology",
           "overlay": "--overlay", "rounds": "--rounds", "local_steps": "--local-steps", "seed": "--seed",
           "batch_size": "--batch-size", "deadline_s": "--deadline"}
# Settings `fedcdl prepare` derives or sets itself for a container run: never carried as --set.
NOT_CARRIED = frozenset({"run_id", "silos", "data", "topology", "bus.kind", "bus.zenoh_mode", "bus.routers",
                         "bus.base_port", "bus.key_nonce"})  # the nonce: each prepare draws its own


@dataclass(frozen=True)
class ComposeSpec:
    """What the generated file runs: the run settings given (applied to the run defaults, like
    every `fedcdl run` flag), the synthetic image size, the dataset and the images."""

    topology: str
    settings: tuple[tuple[str, Any], ...] = ()   # (setting, value) pairs, e.g. (("rounds", 20),)
    image_size: int | None = None                # synthetic frames (None: the run default, 200)
    data: str | None = None                      # host folder of a dataset cache; None: synthesize into the volume
    image: str = FEDCDL_IMAGE
    router_image: str = ROUTER_IMAGE
    config_file: str | None = None               # the run's settings start from this config.toml (host path)
    sets: tuple[str, ...] = ()                   # --set KEY=VALUE words as given (for the header only)
    router_kind: str = "zenohd"
    network: str = "bridge"
    router_port: int = ROUTER_PORT               # where the router listens (in its container, or on the host)
    rest_port: int = ROUTER_REST_PORT            # zenohd's REST port (its healthcheck)

    @property
    def base(self) -> RunConfig:
        """The settings the given ones apply to: the config file's, or the defaults."""
        return RunConfig.load(self.config_file) if self.config_file is not None else RunConfig()

    @property
    def config(self) -> RunConfig:
        """The run's settings: the file's (or the defaults) with the given ones applied (validated)."""
        where = f"{self.config_file} + flags" if self.config_file is not None else "fedcdl compose"
        return self.base.with_overrides(where=where, topology=self.topology, **dict(self.settings))

    def validate(self) -> "ComposeSpec":
        config = self.config
        if config.mode not in COMPOSE_MODES:
            raise ValueError(f"--mode {config.mode!r}: compose runs one of {list(COMPOSE_MODES)} "
                             "(cll is a single process: use `fedcdl run --mode cll`)")
        if self.image_size is not None and self.image_size < 16:
            raise ValueError("--image-size: must be >= 16")
        if self.router_kind not in ROUTER_KINDS:
            raise ValueError(f"--router-kind {self.router_kind!r}: one of {', '.join(ROUTER_KINDS)}")
        if self.network not in NETWORKS:
            raise ValueError(f"--network {self.network!r}: one of {', '.join(NETWORKS)}")
        for name, port in (("--router-port", self.router_port), ("--rest-port", self.rest_port)):
            if not 1 <= port <= 65535:
                raise ValueError(f"{name} {port}: a TCP port, 1 .. 65535")
        if self.router_kind == "zenohd" and self.rest_port == self.router_port:
            raise ValueError(f"--rest-port {self.rest_port}: the router already listens there (--router-port)")
        return self

    @property
    def project(self) -> str:
        """The compose project name (``-p``): lowercase letters, digits, '-' and '_'."""
        return f"fedcdl-{topology_slug(self.topology)}".replace("_", "-")

    @property
    def router_endpoint(self) -> str:
        """The endpoint every fedcdl service connects to."""
        host = "127.0.0.1" if self.network == "host" else ROUTER_SERVICE
        return f"tcp/{host}:{self.router_port}"

    @property
    def listen_endpoint(self) -> str:
        host = "127.0.0.1" if self.network == "host" else "0.0.0.0"
        return f"tcp/{host}:{self.router_port}"

    @property
    def run_id(self) -> str:
        """Deterministic (the committed file must not change), and names the run directory."""
        config = self.config
        parts = [config.mode, config.algo, config.model, topology_slug(self.topology)]
        if config.mode == "dfl":
            parts.append(config.overlay)
        return "-".join(parts + [f"s{config.seed}"])

    @property
    def run_dir(self) -> str:
        return f"{RUNS_MOUNT}/{self.run_id}"

    def command_line(self, out: str | None = None) -> str:
        """The `fedcdl compose` invocation that generates this file (written into its header)."""
        words = ["fedcdl", "compose", "--topology", self.topology]
        if self.config_file is not None:
            words += ["--config", self.config_file]
        sets = dict(_parse_set(word) for word in self.sets)
        for name, value in self.settings:
            if name not in sets:
                words += [FLAG_OF.get(name, "--" + name.replace("_", "-")), _number(value)]
        for word in self.sets:
            words += ["--set", _shell_word(word)]
        for name in ("image_size", "data", "image", "router_image", "router_kind", "network", "router_port",
                     "rest_port"):
            value = getattr(self, name)
            if value is not None and value != getattr(ComposeSpec(self.topology), name):
                words += [f"--{name.replace('_', '-')}", str(value)]
        if out is not None:
            words += ["--out", out]
        return " ".join(words)

    def carried_settings(self) -> list[tuple[str, Any]]:
        """Every setting of the run that differs from the defaults and no `fedcdl prepare` flag
        of the file's init command carries: (``section.key`` or run key, value), sorted."""
        flagged = {name for name, _ in PREPARE_FLAGS} | {"deadline_s"}   # field names are unique across sections
        default, config = _flat(RunConfig().to_dict()), _flat(self.config.to_dict())
        return sorted((key, value) for key, value in config.items() if value != default.get(key)
                      and key.rsplit(".", 1)[-1] not in flagged and key not in NOT_CARRIED)


def _number(value: Any) -> str:
    if isinstance(value, float):
        return str(int(value)) if value.is_integer() else repr(value)
    return str(value)


def _flat(sections: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """RunConfig.to_dict() as one mapping: run keys bare, the others ``section.key``."""
    return {(key if section == "run" else f"{section}.{key}"): value
            for section, values in sections.items() for key, value in values.items()}


def toml_value(value: Any) -> str:
    """``value`` as the TOML literal `--set KEY=VALUE` reads back to the same value."""
    import tomli_w

    return tomli_w.dumps({"v": list(value) if isinstance(value, tuple) else value}).split("=", 1)[1].strip()


def _parse_set(word: str) -> tuple[str, str]:
    key, _, value = word.partition("=")
    return key.strip(), value


def _shell_word(word: str) -> str:
    import shlex

    return shlex.quote(word)


def silo_count(topology: str) -> int:
    from fedcdl.launch.data import topology_silos

    return topology_silos(topology)


def prepare_command(spec: ComposeSpec) -> list[str]:
    """The `init` service's arguments: `fedcdl prepare` for a client-mode run via the router."""
    from fedcdl.launch.runner import DEFAULT_IMAGE_SIZE

    config = spec.config
    command = ["prepare"]
    for name, flag in PREPARE_FLAGS:
        command += [flag, _number(config.get(name))]
    if spec.data is None:  # the size of the synthetic set init makes; a given dataset has its own
        command += ["--image-size", str(spec.image_size or DEFAULT_IMAGE_SIZE)]
    command += ["--deadline", _number(config.bus.deadline_s), "--router", spec.router_endpoint, "--run-id", spec.run_id, "--out", spec.run_dir, "--overwrite"]
    for key, value in spec.carried_settings():
        command += ["--set", f"{key}={toml_value(value)}"]
    if spec.data is not None:
        command[1:1] = ["--data", DATA_MOUNT]
    return command


def _volumes(spec: ComposeSpec) -> list[str]:
    data = f"{spec.data}:{DATA_MOUNT}:ro" if spec.data is not None else f"data:{DATA_MOUNT}"
    return [f"runs:{RUNS_MOUNT}", data]


def _fedcdl_service(spec: ComposeSpec, command: list[str], healthy_file: str | None,
                    after_init: bool) -> dict[str, Any]:
    """A service running the fedcdl image; ``after_init``: a Zenoh process of the run."""
    service: dict[str, Any] = {"image": spec.image, "pull_policy": "never", "command": command}
    if spec.network == "host":
        service["network_mode"] = "host"
    depends: dict[str, Any] = {ROUTER_SERVICE: {"condition": "service_healthy"}}
    if after_init:
        depends["init"] = {"condition": "service_completed_successfully"}
    service["depends_on"] = depends
    # FEDCDL_CACHE: where `fedcdl prepare` writes the built-in synthetic set (the data volume)
    service["environment"] = {**PROCESS_ENV, "FEDCDL_CACHE": DATA_MOUNT}
    service["volumes"] = _volumes(spec)
    if after_init:
        service["shm_size"] = SHM_SIZE
    if healthy_file is not None:
        # healthy once the process has loaded config, secret and data and opened its records
        service["healthcheck"] = {"test": ["CMD", "test", "-f", healthy_file],
                                  "interval": "5s", "timeout": "3s", "retries": 60, "start_period": "10s"}
    service["restart"] = "no"
    return service


def compose_file(spec: ComposeSpec) -> dict[str, Any]:
    """The compose document of ``spec``: services in start order, then the named volumes."""
    spec.validate()
    silos = silo_count(spec.topology)
    services: dict[str, Any] = {ROUTER_SERVICE: router_service(spec)}
    init = _fedcdl_service(spec, prepare_command(spec), None, after_init=False)
    init = {"build": ".", **init}
    del init["pull_policy"]  # this service builds the image the others use
    services["init"] = init
    services["coordinator"] = _fedcdl_service(
        spec, ["coordinator", "--run-dir", spec.run_dir], f"{spec.run_dir}/records/coordinator.jsonl", True)
    for i in range(silos):
        services[f"silo-{i}"] = _fedcdl_service(
            spec, ["silo", "--run-dir", spec.run_dir, "--id", str(i)],
            f"{spec.run_dir}/records/silo-{i}.jsonl", True)
    document: dict[str, Any] = {"services": services}
    document["volumes"] = {"runs": {}} if spec.data is not None else {"runs": {}, "data": {}}
    return document


def router_service(spec: ComposeSpec) -> dict[str, Any]:
    """zenohd from its image (REST plugin for the healthcheck), or `fedcdl router` from the
    fedcdl image (healthy once its port accepts); multicast scouting off either way."""
    service: dict[str, Any]
    if spec.router_kind == "fedcdl":
        probe = f"import socket; socket.create_connection(('127.0.0.1', {spec.router_port}), 2).close()"
        service = {"image": spec.image, "pull_policy": "never", "init": True,
                   "command": ["router", "--listen", spec.listen_endpoint],
                   "healthcheck": {"test": ["CMD", "python3", "-c", probe],
                                   "interval": "2s", "timeout": "3s", "retries": 30, "start_period": "2s"}}
    else:
        service = {"image": spec.router_image, "init": True,
                   "command": ["--listen", spec.listen_endpoint, "--no-multicast-scouting",
                               "--rest-http-port", str(spec.rest_port)],
                   "healthcheck": {"test": ["CMD-SHELL", f"wget -q -O /dev/null "
                                            f"http://127.0.0.1:{spec.rest_port}/@/local/router || exit 1"],
                                   "interval": "2s", "timeout": "2s", "retries": 30, "start_period": "2s"}}
    if spec.network == "host":
        service["network_mode"] = "host"
    service["restart"] = "unless-stopped"
    return service


DEFAULT_FILE = "docker-compose.yml"   # what Compose reads without -f


def header(spec: ComposeSpec, out: str | None = None) -> str:
    """The file's comment block: the file's name, the command that wrote it, what it runs and how."""
    silos, config = silo_count(spec.topology), spec.config
    name = Path(out).name if out is not None else None
    what = f"{config.mode.upper()} {config.algo} on {spec.topology} ({silos} silos"
    what += f", {config.overlay} overlay)" if config.mode == "dfl" else ", star)"
    where = ("the host's network, loopback only" if spec.network == "host" else "the project's network")
    router = "`fedcdl router`" if spec.router_kind == "fedcdl" else "a Zenoh router (zenohd)"
    compose = f"docker compose -p {spec.project}" + (f" -f {name}" if name not in (None, DEFAULT_FILE) else "")
    target = name or "FILE"
    return "\n".join([
        f"# {name}: written by `{spec.command_line(name)}`." if name is not None
        else f"# Written by `{spec.command_line()}` (to standard output).",
        "# Edit it freely (`fedcdl compose --run-local` and Compose read any valid file), or change the",
        "# command and run it again, which replaces the file and any edits.",
        f"# {what}, {config.rounds} rounds: {router}, `init` (fedcdl prepare), the coordinator",
        f"# and {silos} silo services, all Zenoh clients of {spec.router_endpoint} on {where}.",
        "#",
        f"#   {compose} build",
        f"#   {compose} up -d && {compose} wait coordinator",
        f"#   {compose} cp coordinator:{spec.run_dir} ./runs/    # the run directory",
        f"#   {compose} down -v",
        "#",
        "# Compose v1 (docker-compose 1.29): the same with `docker-compose`, then `docker wait` and",
        "# `docker cp` on the coordinator's container (`docker-compose ps -q coordinator`).",
        f"# Without Docker: fedcdl compose --run-local {target}",
    ])


def render(spec: ComposeSpec, out: str | None = None) -> str:
    """The whole file, byte for byte what `fedcdl compose [--out out]` writes."""
    return header(spec, out) + "\n" + to_yaml(compose_file(spec))


# ------------------------------------------------------------------------------------ YAML
FLOW_KEYS = frozenset({"command", "entrypoint", "test"})   # argument vectors: one line each
_PLAIN = re.compile(r"^[A-Za-z0-9_./][A-Za-z0-9_./:@=+-]*$")
_RESERVED = re.compile(r"^(?:y|n|yes|no|on|off|true|false|null|~|[-+]?(?:\.inf|\.nan))$", re.IGNORECASE)
_NUMBER = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?$|^0[xob][0-9a-fA-F_]+$")


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return json.dumps(value)
    if not isinstance(value, str):
        raise TypeError(f"cannot write {type(value).__name__} {value!r} as YAML")
    plain = _PLAIN.match(value) and not _RESERVED.match(value) and not _NUMBER.match(value) \
        and not value.endswith(":")
    return value if plain else json.dumps(value)


def _flow(items: list[Any]) -> str:
    return "[" + ", ".join(json.dumps(item) if isinstance(item, str) else _scalar(item) for item in items) + "]"


def _emit(node: Any, indent: int, lines: list[str], key: str | None = None) -> None:
    pad = " " * indent
    if isinstance(node, dict):
        for name, value in node.items():
            label = f"{pad}{_scalar(str(name))}:"
            if isinstance(value, dict) and value:
                lines.append(label)
                _emit(value, indent + 2, lines)
            elif isinstance(value, dict):
                lines.append(f"{label} {{}}")
            elif isinstance(value, list) and (name in FLOW_KEYS or not value):
                lines.append(f"{label} {_flow(value)}")
            elif isinstance(value, list):
                lines.append(label)
                _emit(value, indent + 2, lines)
            else:
                lines.append(f"{label} {_scalar(value)}")
    elif isinstance(node, list):
        for item in node:
            if isinstance(item, (dict, list)):
                raise TypeError("nested collections inside sequences are not used by compose files we write")
            lines.append(f"{pad}- {_scalar(item)}")
    else:
        raise TypeError(f"top level must be a mapping, got {type(node).__name__}")


def to_yaml(document: dict[str, Any]) -> str:
    """Block-style YAML, two-space indents, keys in insertion order; blank lines between
    top-level keys and between services (a file of 80 services stays readable)."""
    lines: list[str] = []
    for i, (name, value) in enumerate(document.items()):
        if i:
            lines.append("")
        if name == "services" and isinstance(value, dict) and value:
            lines.append("services:")
            for j, (service, body) in enumerate(value.items()):
                if j:
                    lines.append("")
                _emit({service: body}, 2, lines)
        else:
            _emit({name: value}, 0, lines)
    return "\n".join(lines) + "\n"


class YamlError(ValueError):
    """The compose file is outside the YAML subset :func:`parse_yaml` reads (line number included)."""


def _strip_comment(text: str) -> str:
    quote = None
    for i, char in enumerate(text):
        if quote:
            if char == "\\" and quote == '"':
                continue
            if char == quote:
                quote = None
        elif char in "\"'":
            quote = char
        elif char == "#" and (i == 0 or text[i - 1] in " \t"):
            return text[:i].rstrip()
    return text.rstrip()


def _split_flow(body: str, where: str) -> list[str]:
    items, depth, quote, current = [], 0, None, ""
    for char in body:
        if quote:
            current += char
            if char == quote and not current.endswith("\\" + quote):
                quote = None
            continue
        if char in "\"'":
            quote = char
        elif char in "[{":
            depth += 1
        elif char in "]}":
            depth -= 1
        elif char == "," and depth == 0:
            items.append(current.strip())
            current = ""
            continue
        current += char
    if quote or depth:
        raise YamlError(f"{where}: unbalanced flow collection")
    if current.strip():
        items.append(current.strip())
    return items


def _parse_scalar(text: str, where: str) -> Any:
    text = text.strip()
    if text.startswith("[") or text.startswith("{"):
        close = "]" if text.startswith("[") else "}"
        if not text.endswith(close):
            raise YamlError(f"{where}: flow collections must fit on one line")
        items = _split_flow(text[1:-1], where)
        if close == "]":
            return [_parse_scalar(item, where) for item in items]
        result = {}
        for item in items:
            key, sep, value = item.partition(":")
            if not sep:
                raise YamlError(f"{where}: {item!r} is not key: value")
            result[_parse_scalar(key, where)] = _parse_scalar(value, where)
        return result
    if text.startswith('"'):
        try:
            return json.loads(text)
        except json.JSONDecodeError:
            raise YamlError(f"{where}: bad double-quoted string {text}") from None
    if text.startswith("'"):
        if len(text) < 2 or not text.endswith("'"):
            raise YamlError(f"{where}: bad single-quoted string {text}")
        return text[1:-1].replace("''", "'")
    if text in ("", "~", "null", "Null", "NULL"):
        return None
    if text in ("true", "True", "TRUE"):
        return True
    if text in ("false", "False", "FALSE"):
        return False
    if re.fullmatch(r"[-+]?[0-9]+", text):
        return int(text)
    if re.fullmatch(r"[-+]?(?:[0-9]+\.[0-9]*|\.[0-9]+)(?:[eE][-+]?[0-9]+)?", text):
        return float(text)
    if text[0] in "&*!|>%@`":
        raise YamlError(f"{where}: anchors, aliases, tags and block scalars are not supported: {text}")
    return text


def _split_key(text: str, where: str) -> tuple[str, str] | None:
    """``key: value`` -> (key, value); None when ``text`` is not a mapping entry."""
    if text.startswith(('"', "'")):
        quote = text[0]
        end = text.find(quote, 1)
        while quote == '"' and end > 0 and text[end - 1] == "\\":
            end = text.find(quote, end + 1)
        if end < 0:
            raise YamlError(f"{where}: unterminated key")
        rest = text[end + 1:]
        if rest.startswith(":") and (len(rest) == 1 or rest[1] == " "):
            return str(_parse_scalar(text[:end + 1], where)), rest[1:].strip()
        return None
    match = re.match(r"^([^\s:#\[\]{},][^:#]*?)\s*:(?:\s+(.*))?$", text)
    if match is None:
        return None
    return match.group(1), (match.group(2) or "").strip()


def parse_yaml(text: str, source: str = "<compose>") -> Any:
    """Read the block-style YAML subset :func:`to_yaml` writes (plus comments and quoting variants)."""
    rows: list[tuple[int, str, int]] = []
    for number, raw in enumerate(text.splitlines(), 1):
        if "\t" in raw[: len(raw) - len(raw.lstrip())]:
            raise YamlError(f"{source}:{number}: tabs in indentation")
        content = _strip_comment(raw)
        if content.strip() in ("", "---"):
            continue
        rows.append((len(content) - len(content.lstrip(" ")), content.strip(), number))
    if not rows:
        return None
    value, end = _parse_block(rows, 0, rows[0][0], source)
    if end != len(rows):
        raise YamlError(f"{source}:{rows[end][2]}: unexpected indentation")
    return value


def _parse_block(rows: list[tuple[int, str, int]], start: int, indent: int, source: str) -> tuple[Any, int]:
    first = rows[start][1]
    if first == "-" or first.startswith("- "):
        result: list[Any] = []
        i = start
        while i < len(rows) and rows[i][0] == indent and (rows[i][1] == "-" or rows[i][1].startswith("- ")):
            item = rows[i][1][1:].strip()
            where = f"{source}:{rows[i][2]}"
            if not item:
                if i + 1 < len(rows) and rows[i + 1][0] > indent:
                    value, i = _parse_block(rows, i + 1, rows[i + 1][0], source)
                    result.append(value)
                    continue
                result.append(None)
            elif _split_key(item, where) is not None:
                # "- key: value" starts a mapping whose other keys align with "key"
                inner = indent + (len(rows[i][1]) - len(item))
                rows[i] = (inner, item, rows[i][2])
                value, i = _parse_block(rows, i, inner, source)
                result.append(value)
                continue
            else:
                result.append(_parse_scalar(item, where))
            i += 1
        return result, i
    mapping: dict[str, Any] = {}
    i = start
    while i < len(rows) and rows[i][0] == indent:
        where = f"{source}:{rows[i][2]}"
        entry = _split_key(rows[i][1], where)
        if entry is None:
            raise YamlError(f"{where}: expected 'key: value', got {rows[i][1]!r}")
        key, rest = entry
        if key in mapping:
            raise YamlError(f"{where}: duplicate key {key!r}")
        if key == "<<":
            raise YamlError(f"{where}: merge keys are not supported")
        i += 1
        if rest:
            mapping[key] = _parse_scalar(rest, where)
        elif i < len(rows) and (rows[i][0] > indent or (rows[i][0] == indent and rows[i][1].startswith("- "))):
            mapping[key], i = _parse_block(rows, i, rows[i][0], source)
        else:
            mapping[key] = None
    if i < len(rows) and rows[i][0] > indent:
        raise YamlError(f"{source}:{rows[i][2]}: unexpected indentation")
    return mapping, i


def load_compose(path: str | Path) -> dict[str, Any]:
    """A compose file as a dict: PyYAML when installed (any valid YAML), else :func:`parse_yaml`."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such compose file") from None
    try:
        import yaml  # optional
    except ImportError:
        document = parse_yaml(text, str(path))
    else:
        document = yaml.safe_load(text)
    if not isinstance(document, dict) or not isinstance(document.get("services"), dict):
        raise ValueError(f"{path}: not a compose file (no 'services' mapping)")
    return document


def validate_compose(document: dict[str, Any]) -> list[str]:
    """Compose-spec essentials `docker compose config` would reject; returns the problems found."""
    problems: list[str] = []
    allowed_top = {"name", "services", "volumes", "networks", "configs", "secrets", "version"}
    problems += [f"unknown top-level key {key!r}" for key in document if key not in allowed_top
                 and not str(key).startswith("x-")]
    project = document.get("name")
    if project is not None and not re.fullmatch(r"[a-z0-9][a-z0-9_-]*", str(project)):
        problems.append(f"project name {project!r}: lowercase letters, digits, '-' and '_' only")
    services = document.get("services") or {}
    volumes = document.get("volumes") or {}
    for name, service in services.items():
        if not re.fullmatch(r"[a-zA-Z0-9][a-zA-Z0-9_.-]*", name):
            problems.append(f"service {name!r}: invalid name")
        if not isinstance(service, dict) or not ("image" in service or "build" in service):
            problems.append(f"service {name!r}: needs image or build")
            continue
        for dep, condition in (service.get("depends_on") or {}).items():
            if dep not in services:
                problems.append(f"service {name!r}: depends on unknown service {dep!r}")
            if condition.get("condition") not in ("service_started", "service_healthy",
                                                  "service_completed_successfully"):
                problems.append(f"service {name!r}: bad depends_on condition {condition!r}")
            if condition.get("condition") == "service_healthy" and "healthcheck" not in services.get(dep, {}):
                problems.append(f"service {name!r}: waits for {dep!r} to be healthy but it has no healthcheck")
        for mount in service.get("volumes") or []:
            source, _, target = str(mount).partition(":")
            if not target.startswith("/"):
                problems.append(f"service {name!r}: volume {mount!r} has no absolute container path")
            if not source.startswith((".", "/", "~")) and source not in volumes:
                problems.append(f"service {name!r}: volume {source!r} is not declared at top level")
        health = service.get("healthcheck")
        if health is not None and (not isinstance(health.get("test"), list)
                                   or health["test"][0] not in ("CMD", "CMD-SHELL", "NONE")):
            problems.append(f"service {name!r}: healthcheck test must start with CMD or CMD-SHELL")
        if service.get("restart") not in (None, "no", "always", "on-failure", "unless-stopped"):
            problems.append(f"service {name!r}: bad restart policy {service.get('restart')!r}")
        if service.get("network_mode") == "host" and (service.get("ports") or service.get("networks")):
            problems.append(f"service {name!r}: network_mode host takes neither ports nor networks")
    # depends_on must not loop
    state: dict[str, int] = {}

    def visit(name: str) -> None:
        state[name] = 1
        for dep in (services.get(name) or {}).get("depends_on") or {}:
            if state.get(dep) == 1:
                problems.append(f"depends_on cycle through {name!r} and {dep!r}")
            elif dep in services and dep not in state:
                visit(dep)
        state[name] = 2

    for name in services:
        if name not in state:
            visit(name)
    return problems
