"""The run configuration: typed, frozen, validated once at load; errors name the bad key.

A run directory's ``config.toml`` is the single source every process reads: the launcher
writes it, ``fedcdl silo`` and ``fedcdl coordinator`` load it. The dataclass defaults below
are the only defaults of a run: command-line flags, experiment tables and compose files
start from them (or from a config file) and change only what they were given, through
:meth:`RunConfig.with_overrides`. Which algorithm, model and codec names exist is the
catalog's business (``learn.catalog.check_methods``), not this file's; so are a method's own
settings: ``[method.<name>]`` tables are carried here as given and validated by the method's
settings dataclass (learn/method.py).
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomli_w

from fedcdl.runtime.storage import atomic_write_text

MODES = ("cll", "sfl", "dfl")
MAX_WAIT_S = 86_400.0      # no wait of a run is unbounded: a day at the most
MIN_LEASE_MS, MAX_LEASE_MS = 500, 600_000  # Zenoh keep-alives every lease/4; below 0.5 s a busy host drops links
BUSES = ("memory", "zenoh")
# How a run's roles are laid out on the machine: every silo and the coordinator its own OS
# process (the launcher forks them), or all of them in this one process, in lockstep.
PROCESS_MODELS = ("per_silo", "one")
PROCESSES_OF_BUS = {"zenoh": "per_silo", "memory": "one"}  # what `--bus KIND` alone asks for
ZENOH_MODES = ("peer", "client")
PRECISIONS = ("fp32", "bf16")                      # learn/precision.py runs them
MEMORY_FORMATS = ("channels_last", "contiguous")
OPTIMIZERS = ("adam", "sgd")                       # learn/learner.py builds them


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-5
    local_steps: int = 1
    regression_loss: str = "mse"
    codec: str = "raw"
    stc_sparsity: float = 0.0025
    aggregator: str = "mean"          # mean | median | trimmed_mean | clip (learn/aggregate.py): DFL mixing and SFL
    trim_fraction: float = 0.2        # trimmed_mean: share of the inputs cut at each end, per coordinate
    clip_factor: float = 2.0          # clip: radius = factor x median distance of the inputs from the center
    clip_radius: float = 0.0          # clip: a fixed L2 radius instead (0: the adaptive one)
    precision: str = "fp32"           # fp32 | bf16 (autocast forward; weights, loss, Adam, wire stay fp32)
    memory_format: str = "channels_last"  # channels_last | contiguous (convolutional models and batches)
    compile: bool = False             # torch.compile the models' forward (docs/PERFORMANCE.md section 5: slower here)
    # How DroNet/FADNet are built (learn.models.dronet.Recipe; docs/REFERENCE.md has the evidence)
    input_norm: str = "unit"          # unit: x/255 | reference: ReLU((x/255 - 0.5)/0.5), as aioz-ai/CDL
    conv_init: str = "default"        # default: PyTorch's U(+-1/sqrt(fan_in)), the reference's | kaiming: He-normal, zero bias
    head_init: str = "zero"           # zero: the untrained model predicts 0 | default: nn.Linear's own, the reference's (docs/REFERENCE.md section 6)
    conv_padding: str = "symmetric"   # symmetric | same: TensorFlow 'same' (odd pixel at the bottom/right)
    label_step: float = 0.0           # round training labels to multiples of this (aioz-ai/CDL: 0.01); 0: off
    # Methods against client drift (SCAFFOLD, gradient tracking: docs/METHODS.md)
    optimizer: str = "adam"           # adam (the paper's) | sgd: SGD (SCAFFOLD's, DSGT's own)
    momentum: float = 0.0             # sgd only: heavy-ball momentum in [0, 1); 0: plain SGD, the analysed setting

    def validate(self) -> None:
        _positive(self, "batch_size", "local_steps", "lr")
        _non_negative(self, "weight_decay")
        _choice(self, "regression_loss", ("mse", "mae"))
        _choice(self, "precision", PRECISIONS)
        _choice(self, "memory_format", MEMORY_FORMATS)
        if not isinstance(self.compile, bool):
            raise ConfigError(f"[train] compile: expected true or false, got {self.compile!r}")
        _choice(self, "input_norm", ("unit", "reference"))
        _choice(self, "conv_init", ("kaiming", "default"))
        _choice(self, "head_init", ("zero", "default"))
        _choice(self, "conv_padding", ("symmetric", "same"))
        _non_negative(self, "label_step")
        _choice(self, "optimizer", OPTIMIZERS)
        if not (isinstance(self.momentum, (int, float)) and 0.0 <= self.momentum < 1.0):
            raise ConfigError(f"[train] momentum: must be a number in [0, 1), got {self.momentum!r}")
        if self.momentum and self.optimizer != "sgd":
            raise ConfigError(f"[train] momentum = {self.momentum!r} applies to optimizer = \"sgd\" only "
                              f"(this run's optimizer is {self.optimizer!r}, whose moments are fixed)")
        if not 0.0 <= self.trim_fraction < 0.5:
            raise ConfigError(f"[train] trim_fraction: must lie in [0, 0.5), got {self.trim_fraction!r}")
        _bounded(self, "clip_factor", 0.0, 1e6, low_open=True)
        _bounded(self, "clip_radius", 0.0, 1e12)
        if not 0.0 < self.stc_sparsity <= 1.0:
            raise ConfigError(f"[train] stc_sparsity: must lie in (0, 1], got {self.stc_sparsity!r}")


# The keys older files wrote under [train] for a method's settings, and where they live now. A
# new method never adds here: its settings are its [method.<name>] table from the start.
LEGACY_METHOD_KEYS = {
    "beta": ("cdl", "beta"), "beta_schedule": ("cdl", "beta_schedule"), "beta_final": ("cdl", "beta_final"),
    "beta_rate": ("cdl", "beta_rate"), "cdl_on": ("cdl", "on"), "cdl_divergence": ("cdl", "divergence"),
    "cdl_temperature": ("cdl", "temperature"), "cdl_projection_dim": ("cdl", "projection_dim"),
    "cdl_weight": ("cdl", "weight"), "cdl_lambda": ("cdl", "lam"), "cdl_sub": ("cdl", "sub"),
    "cdl_sub_init": ("cdl", "sub_init"), "cdl_target_mode": ("cdl", "target_mode"),
    "fedprox_mu": ("fedprox", "mu"), "moon_mu": ("moon", "mu"), "moon_tau": ("moon", "tau"),
}
TOML_SCALARS = (str, int, float, bool)


@dataclass(frozen=True)
class BusConfig:
    kind: str = "zenoh"
    zenoh_mode: str = "peer"          # peer: silos listen and connect to in-neighbours; client: via routers
    host: str = "127.0.0.1"
    base_port: int = 0                # peer mode: silo i listens on base_port + i + 1, coordinator on base_port
    routers: tuple[str, ...] = ()     # client mode: router endpoints, e.g. tcp/127.0.0.1:7447
    # peer mode across hosts: each process's own listen endpoint, the coordinator's first, then silo
    # 0..N-1 (the Ray launcher writes them); empty: host + base_port as above
    endpoints: tuple[str, ...] = ()
    shared_memory: bool = True
    shm_pool_mb: float = 0.0          # Zenoh shared-memory pool of each process; 0: four weight messages, >= 4 MiB
    deadline_s: float = 120.0         # longest wait for a round's messages
    join_deadline_s: float = 0.0      # start-up: a silo not up by then is absent for the run; 0: 60 s + 2 s a silo
    min_fraction: float = 1.0         # SFL: fraction of silos that must arrive before aggregating
    lease_ms: int = 3000              # a hung peer's liveliness token vanishes after about this long
    emulate_wan: bool = False         # hold messages until their delay-model arrival time
    wan_loss: float = 0.0             # with emulate_wan: fraction of weight messages lost on arrival (seeded)
    wan_extra_latency_ms: float = 0.0  # with emulate_wan: one-way latency added to every link
    mac: str = "hmac-sha256"          # message MAC this process signs with: hmac-sha256 | blake3 (keyed; pip install blake3)
    key_nonce: str = ""               # random per run (written when the run is prepared): in every key expression

    def validate(self) -> None:
        _choice(self, "kind", BUSES)
        _choice(self, "zenoh_mode", ZENOH_MODES)
        _choice(self, "mac", ("hmac-sha256", "blake3"))
        if not 0 <= self.base_port <= 65000:
            raise ConfigError(f"[bus] base_port: must lie in [0, 65000], got {self.base_port!r}")
        _bounded(self, "deadline_s", 0.0, MAX_WAIT_S, low_open=True)
        _bounded(self, "join_deadline_s", 0.0, MAX_WAIT_S)
        _bounded(self, "wan_extra_latency_ms", 0.0, 60_000.0)
        if not MIN_LEASE_MS <= self.lease_ms <= MAX_LEASE_MS:
            raise ConfigError(f"[bus] lease_ms: must lie in [{MIN_LEASE_MS}, {MAX_LEASE_MS}], got {self.lease_ms!r}")
        _bounded(self, "shm_pool_mb", 0.0, 4096.0)
        if not 0.0 <= self.wan_loss < 1.0:
            raise ConfigError(f"[bus] wan_loss: must lie in [0, 1), got {self.wan_loss!r}")
        if (self.wan_loss or self.wan_extra_latency_ms) and not self.emulate_wan:
            raise ConfigError("[bus] wan_loss / wan_extra_latency_ms: they shape the emulated WAN; set emulate_wan")
        if self.key_nonce and not (len(self.key_nonce) <= 16 and all(c in "0123456789abcdef" for c in self.key_nonce)):
            raise ConfigError(f"[bus] key_nonce: up to 16 lower-case hex digits, got {self.key_nonce!r}")
        if not 0.0 < self.min_fraction <= 1.0:
            raise ConfigError(f"[bus] min_fraction: must lie in (0, 1], got {self.min_fraction!r}")
        if self.kind == "zenoh" and self.zenoh_mode == "client" and not self.routers:
            raise ConfigError("[bus] routers: client mode needs at least one router endpoint")
        for name in ENDPOINT_LISTS:
            for endpoint in getattr(self, name):
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ConfigError(f"[bus] {name}: {endpoint!r} is not an endpoint like tcp/HOST:PORT")

    def join_deadline(self, silos: int) -> float:
        """Seconds every silo has to come up; after that the missing ones are absent."""
        return self.join_deadline_s or 60.0 + 2.0 * silos

    def silo_endpoint(self, silo_id: int) -> str:
        if self.endpoints:
            return self.endpoints[1 + silo_id]
        return f"tcp/{self.host}:{self.base_port + 1 + silo_id}"

    def coordinator_endpoint(self) -> str:
        return self.endpoints[0] if self.endpoints else f"tcp/{self.host}:{self.base_port}"


ENDPOINT_LISTS = ("routers", "endpoints")  # [bus] settings that are lists of Zenoh endpoints


@dataclass(frozen=True)
class RunConfig:
    run_id: str = "run"
    mode: str = "dfl"
    algo: str = "cdl"
    model: str = "dronet"
    topology: str = "gaia"
    overlay: str = "ring"
    silos: int = 11
    rounds: int = 10
    seed: int = 0
    data: str = ""
    eval_every: int = 1
    eval_frames: int = 256            # test frames every curve point is scored on (0: all); the last round also all
    matcha_budget: float = 0.5
    checkpoint_every: int = 5         # silos checkpoint every K rounds (0: never); SFL server every round
    min_silos: int = 0                # fewer silos up by the join deadline fail the run at once; 0: any one
    max_concurrent_compute: int = 0   # silos training at once on this machine (lock files in the run dir); 0: no cap
    shared_activations: bool = True   # with a cap, forked silos step in one shared arena a slot (runtime/arena.py)
    processes: str = "per_silo"       # per_silo: one OS process per silo and one coordinator | one: every role here
    train: TrainConfig = field(default_factory=TrainConfig)
    bus: BusConfig = field(default_factory=BusConfig)
    method: dict[str, dict[str, Any]] = field(default_factory=dict)  # [method.<name>] tables, as given

    def validate(self) -> "RunConfig":
        _choice(self, "mode", MODES, section="run")
        _positive(self, "silos", "rounds", "eval_every", section="run")
        _non_negative(self, "seed", "checkpoint_every", "eval_frames", "max_concurrent_compute", "min_silos",
                      section="run")
        if self.min_silos > self.silos:
            raise ConfigError(f"[run] min_silos: {self.min_silos} is more than the run's {self.silos} silos")
        if not 0.0 < self.matcha_budget <= 1.0:
            raise ConfigError(f"[run] matcha_budget: must lie in (0, 1], got {self.matcha_budget!r}")
        if not self.run_id or not all(c.isascii() and (c.isalnum() or c in "_.-") for c in self.run_id):
            raise ConfigError(f"[run] run_id: use letters, digits, '_', '.', '-', got {self.run_id!r}")
        if len(self.bus_run) > 64:  # the wire's limit on the name a frame carries (proto/wire.py)
            raise ConfigError(f"[run] run_id: {self.run_id!r} is {len(self.run_id)} characters; the bus carries at "
                              f"most 64{' with its key nonce' if self.bus.key_nonce else ''}: shorten it")
        _choice(self, "processes", PROCESS_MODELS, section="run")
        self.train.validate()
        self.bus.validate()
        if self.mode != "cll" and (self.bus.kind, self.processes) not in PROCESSES_OF_BUS.items():
            raise ConfigError(f"[run] processes: {self.processes!r} with bus kind {self.bus.kind!r}: the memory bus "
                              "joins roles inside one process (processes = 'one'), Zenoh links one process per "
                              "silo (processes = 'per_silo')")
        _check_method_tables(self.method, "")
        if self.bus.endpoints and len(self.bus.endpoints) != self.silos + 1:
            raise ConfigError(f"[bus] endpoints: {len(self.bus.endpoints)} given, the run has {self.silos + 1} "
                              "processes (the coordinator's first, then one a silo)")
        return self

    @property
    def bus_run(self) -> str:
        """The run's name on the bus (keys, headers): the run id and the run's random key nonce,
        so two runs given the same id never share a key expression."""
        return f"{self.run_id}.{self.bus.key_nonce}" if self.bus.key_nonce else self.run_id

    def needed_silos(self) -> int:
        """How many silos must be up by the join deadline for the run to go on (the rest are
        absent: their mass is mixed back, SFL averages without them)."""
        return self.min_silos or 1

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)

    def get(self, key: str) -> Any:
        """One setting by field name (``lr``) or ``section.field``; a method's key
        (``method.cdl.on``) as given, None where the run left it to the method's default."""
        section, name = _locate(key, "RunConfig.get")
        if section.startswith("method."):
            return self.method.get(section[len("method."):], {}).get(name)
        return getattr(self if section == "run" else getattr(self, section), name)

    def with_overrides(self, where: str = "override", **given: Any) -> "RunConfig":
        """A validated copy with only the ``given`` settings changed.

        Keys are field names (``rounds``, ``lr``, ``deadline_s``: unique across the three
        sections) or ``section.field`` (``bus.kind``); values are type-checked as a config
        file's are. This is how flags, table rows and compose services apply what they were
        given on top of a file or the defaults, and nothing else."""
        sections: dict[str, dict[str, Any]] = {"run": {}, "train": {}, "bus": {}}
        tables = {name: dict(values) for name, values in self.method.items()}
        kind = given.get("bus.kind", given.get("kind"))
        if kind in PROCESSES_OF_BUS and "processes" not in given and "run.processes" not in given:
            given = {**given, "processes": PROCESSES_OF_BUS[kind]}  # a bus kind given alone brings its process model
        for key, value in given.items():
            section, name = _locate(key, where)
            if section.startswith("method."):
                _check_method_value(section, name, value, where)
                tables.setdefault(section[len("method."):], {})[name] = value
                continue
            sections[section][name] = tuple(value) if name in ENDPOINT_LISTS else value
        for section, values in sections.items():
            target = self if section == "run" else getattr(self, section)
            for name, value in values.items():
                _check_type(type(target), section, name, value, where)
        train = dataclasses.replace(self.train, **_floats(TrainConfig, sections["train"]))
        bus = dataclasses.replace(self.bus, **_floats(BusConfig, sections["bus"]))
        changed = dataclasses.replace(self, **_floats(RunConfig, sections["run"]), train=train, bus=bus,
                                      method=tables)
        try:
            return changed.validate()
        except ConfigError as err:
            raise ConfigError(f"{where}: {err}") from None

    # -- TOML ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        run = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in _TABLES}
        bus = dataclasses.asdict(self.bus)
        for name in ENDPOINT_LISTS:
            bus[name] = list(getattr(self.bus, name))
        out: dict[str, Any] = {"run": run, "train": dataclasses.asdict(self.train), "bus": bus}
        if self.method:
            out["method"] = {name: dict(values) for name, values in sorted(self.method.items())}
        return out

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, tomli_w.dumps(self.to_dict()))

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> "RunConfig":
        unknown = set(data) - {"run", "train", "bus", "method"}
        if unknown:
            raise ConfigError(f"{where}: unknown section(s) {sorted(unknown)}")
        run_data = dict(data.get("run", {})) if isinstance(data.get("run", {}), dict) else data.get("run")
        bus_kind = data.get("bus", {}).get("kind") if isinstance(data.get("bus"), dict) else None
        if isinstance(run_data, dict) and "processes" not in run_data and bus_kind in PROCESSES_OF_BUS:
            run_data["processes"] = PROCESSES_OF_BUS[bus_kind]  # files before the setting: kind said both
        run = _build(cls, run_data, "run", where, skip=_TABLES)
        train_data, tables = _split_legacy(data.get("train", {}), data.get("method", {}), where)
        train = _build(TrainConfig, train_data, "train", where)
        bus_data = dict(data.get("bus", {}))
        for name in ENDPOINT_LISTS:
            if name in bus_data:
                if not isinstance(bus_data[name], list):
                    raise ConfigError(f"{where} [bus] {name}: expected a list of endpoints")
                bus_data[name] = tuple(bus_data[name])
        bus = _build(BusConfig, bus_data, "bus", where)
        try:
            return dataclasses.replace(run, train=train, bus=bus, method=tables).validate()
        except ConfigError as err:
            raise ConfigError(f"{where} {err}") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RunConfig":
        return cls.from_dict(read_toml(path, "config file"), where=str(path))


def read_toml(path: str | os.PathLike, what: str) -> dict[str, Any]:
    """A TOML file's tables; ConfigError names the file when it is missing or malformed."""
    path = Path(path)
    try:
        return tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such {what}") from None
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file") from None


def _check_type(cls: type, section: str, key: str, value: Any, where: str) -> None:
    expected = type(getattr(cls(), key))
    ok = isinstance(value, expected) or (expected is float and isinstance(value, int))
    if isinstance(value, bool) and expected is not bool:
        ok = False
    if not ok:
        raise ConfigError(f"{where} [{section}] {key}: expected {expected.__name__}, got {value!r}")


def _floats(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """Integers given for float settings become floats (TOML and flags write 120 for 120.0)."""
    return {k: float(v) if type(getattr(cls(), k)) is float else v for k, v in values.items()}


def _build(cls: type, values: dict[str, Any], section: str, where: str, skip: tuple[str, ...] = ()) -> Any:
    known = {f.name: f for f in fields(cls) if f.name not in skip}
    if not isinstance(values, dict):
        raise ConfigError(f"{where} [{section}]: expected a table")
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{where} [{section}] {key}: unknown key; known keys: {sorted(known)}")
        _check_type(cls, section, key, value, where)
    return cls(**_floats(cls, values))


_TABLES = ("train", "bus", "method")  # RunConfig's fields that are sections, not [run] keys


def _split_legacy(train: Any, tables: Any, where: str) -> tuple[Any, dict[str, dict[str, Any]]]:
    """([train] less the keys older files wrote there for a method, the [method.*] tables with them)."""
    if not isinstance(tables, dict) or not all(isinstance(v, dict) for v in tables.values()):
        raise ConfigError(f"{where} [method]: expected tables [method.<name>]")
    tables = {name: dict(values) for name, values in tables.items()}
    if not isinstance(train, dict):
        return train, tables
    kept = {}
    for key, value in train.items():
        if key not in LEGACY_METHOD_KEYS:
            kept[key] = value
            continue
        name, new = LEGACY_METHOD_KEYS[key]
        if new in tables.get(name, {}):
            raise ConfigError(f"{where} [train] {key}: also given as [method.{name}] {new}; keep one")
        tables.setdefault(name, {})[new] = value
    _check_method_tables(tables, where)
    return kept, tables


def _check_method_value(section: str, key: str, value: Any, where: str) -> None:
    if not isinstance(value, TOML_SCALARS):
        raise ConfigError(f"{where} [{section}] {key}: expected a number, string or boolean, got {value!r}")


def _check_method_tables(tables: Any, where: str) -> None:
    """The shape only (names and scalar values): each method's dataclass checks the rest."""
    for name, values in tables.items():
        if not isinstance(name, str) or not name.isidentifier():
            raise ConfigError(f"{where} [method.{name}]: not a method name")
        for key, value in values.items():
            _check_method_value(f"method.{name}", key, value, where)


def _section_fields() -> dict[str, tuple[str, ...]]:
    return {"run": tuple(f.name for f in fields(RunConfig) if f.name not in _TABLES),
            "train": tuple(f.name for f in fields(TrainConfig)),
            "bus": tuple(f.name for f in fields(BusConfig))}


def _locate(key: str, where: str) -> tuple[str, str]:
    """(section, field) of a flat or dotted settings key."""
    sections = _section_fields()
    if key in LEGACY_METHOD_KEYS:
        name, new = LEGACY_METHOD_KEYS[key]
        return f"method.{name}", new
    if key.startswith("method.") and key.count(".") == 2:
        _, name, new = key.split(".")
        if name.isidentifier() and new.isidentifier():
            return f"method.{name}", new
    if "." in key:
        section, name = key.split(".", 1)
        if section in sections and name in sections[section]:
            return section, name
    else:
        found = [section for section, names in sections.items() if key in names]
        if len(found) == 1:
            return found[0], key
    known = sorted(f"{s}.{n}" for s, names in sections.items() for n in names)
    raise ConfigError(f"{where}: unknown setting {key!r}; known: {', '.join(known)}")


def _section(obj: Any, section: str | None) -> str:
    if section:
        return section
    return {"TrainConfig": "train", "BusConfig": "bus"}.get(type(obj).__name__, "run")


_CHOICES: dict[str, tuple[str, ...]] = {}  # "section.field" -> the names it accepts, as validate() checks them


def choices_of(key: str) -> tuple[str, ...]:
    """The names a setting accepts (``bus.kind``, ``beta_schedule``): the ones its check uses, so
    the command line's choices and the config file's can never disagree."""
    section, name = _locate(key, "choices_of")
    if not _CHOICES:
        RunConfig().validate()  # every check of a choice records its options
    try:
        return _CHOICES[f"{section}.{name}"]
    except KeyError:
        raise ConfigError(f"[{section}] {name}: not a setting with a fixed set of names") from None


def _choice(obj: Any, name: str, options: tuple[str, ...], section: str | None = None) -> None:
    _CHOICES[f"{_section(obj, section)}.{name}"] = tuple(options)
    value = getattr(obj, name)
    if value not in options:
        raise ConfigError(f"[{_section(obj, section)}] {name}: {value!r} is not one of {list(options)}")


def _positive(obj: Any, *names: str, section: str | None = None) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"[{_section(obj, section)}] {name}: must be > 0, got {value!r}")


def _bounded(obj: Any, name: str, low: float, high: float, low_open: bool = False) -> None:
    value = getattr(obj, name)
    ok = (low < value if low_open else low <= value) and value <= high  # NaN and inf fail both
    if not ok:
        where = f"({low}, {high}]" if low_open else f"[{low}, {high}]"
        raise ConfigError(f"[{_section(obj, None)}] {name}: must be a finite number in {where}, got {value!r}")


def _non_negative(obj: Any, *names: str, section: str | None = None) -> None:
    for name in names:
        value = getattr(obj, name)
        if value < 0:
            raise ConfigError(f"[{_section(obj, section)}] {name}: must be >= 0, got {value!r}")
