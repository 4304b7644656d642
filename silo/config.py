"""The run configuration: typed, frozen, validated once at load; errors name the bad key.

A run directory's ``config.toml`` is the single source every process reads: the launcher
writes it, ``fedcdl silo`` and ``fedcdl coordinator`` load it.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomli_w

from silo.storage import atomic_write_text

MODES = ("cll", "sfl", "dfl")
ALGOS = ("plain", "fedprox", "cdl")
BUSES = ("memory", "zenoh")
ZENOH_MODES = ("peer", "client")
CODECS = ("raw", "stc")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 32
    lr: float = 1e-3
    weight_decay: float = 1e-5
    local_steps: int = 1
    regression_loss: str = "mse"
    beta: float = 0.5
    beta_schedule: str = "constant"
    beta_final: float = 0.0
    beta_rate: float = 0.97
    fedprox_mu: float = 0.01
    codec: str = "raw"
    stc_sparsity: float = 0.0025
    # How DroNet/FADNet are built (silo.models.dronet.Recipe; docs/REFERENCE.md has the evidence)
    input_norm: str = "unit"          # unit: x/255 | reference: ReLU((x/255 - 0.5)/0.5), as aioz-ai/CDL
    conv_init: str = "kaiming"        # kaiming: He-normal, zero bias | default: PyTorch's U(+-1/sqrt(fan_in))
    head_init: str = "zero"           # zero | default: nn.Linear's own
    conv_padding: str = "symmetric"   # symmetric | same: TensorFlow 'same' (odd pixel at the bottom/right)
    label_step: float = 0.0           # round training labels to multiples of this (aioz-ai/CDL: 0.01); 0: off

    def validate(self) -> None:
        _positive(self, "batch_size", "local_steps", "lr")
        _non_negative(self, "weight_decay", "fedprox_mu")
        _choice(self, "regression_loss", ("mse", "mae"))
        _choice(self, "beta_schedule", ("constant", "linear", "exp"))
        _choice(self, "codec", CODECS)
        _choice(self, "input_norm", ("unit", "reference"))
        _choice(self, "conv_init", ("kaiming", "default"))
        _choice(self, "head_init", ("zero", "default"))
        _choice(self, "conv_padding", ("symmetric", "same"))
        _non_negative(self, "label_step")
        for name in ("beta", "beta_final"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ConfigError(f"[train] {name}: must lie in [0, 1], got {getattr(self, name)!r}")
        if not 0.0 < self.beta_rate <= 1.0:
            raise ConfigError(f"[train] beta_rate: must lie in (0, 1], got {self.beta_rate!r}")
        if not 0.0 < self.stc_sparsity <= 1.0:
            raise ConfigError(f"[train] stc_sparsity: must lie in (0, 1], got {self.stc_sparsity!r}")


@dataclass(frozen=True)
class BusConfig:
    kind: str = "memory"
    zenoh_mode: str = "peer"          # peer: silos listen and connect to in-neighbours; client: via routers
    host: str = "127.0.0.1"
    base_port: int = 0                # peer mode: silo i listens on base_port + i + 1, coordinator on base_port
    routers: tuple[str, ...] = ()     # client mode: router endpoints, e.g. tcp/127.0.0.1:7447
    shared_memory: bool = True
    deadline_s: float = 120.0         # longest wait for a round's messages
    min_fraction: float = 1.0         # SFL: fraction of silos that must arrive before aggregating
    lease_ms: int = 3000
    emulate_wan: bool = False         # hold messages until their delay-model arrival time
    mac: str = "hmac-sha256"          # message MAC this process signs with: hmac-sha256 | blake3 (keyed; pip install blake3)

    def validate(self) -> None:
        _choice(self, "kind", BUSES)
        _choice(self, "zenoh_mode", ZENOH_MODES)
        _choice(self, "mac", ("hmac-sha256", "blake3"))
        if not 0 <= self.base_port <= 65000:
            raise ConfigError(f"[bus] base_port: must lie in [0, 65000], got {self.base_port!r}")
        _positive(self, "deadline_s", "lease_ms")
        if not 0.0 < self.min_fraction <= 1.0:
            raise ConfigError(f"[bus] min_fraction: must lie in (0, 1], got {self.min_fraction!r}")
        if self.kind == "zenoh" and self.zenoh_mode == "client" and not self.routers:
            raise ConfigError("[bus] routers: client mode needs at least one router endpoint")
        for endpoint in self.routers:
            if not isinstance(endpoint, str) or "/" not in endpoint:
                raise ConfigError(f"[bus] routers: {endpoint!r} is not an endpoint like tcp/HOST:PORT")

    def silo_endpoint(self, silo_id: int) -> str:
        return f"tcp/{self.host}:{self.base_port + 1 + silo_id}"

    def coordinator_endpoint(self) -> str:
        return f"tcp/{self.host}:{self.base_port}"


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
    eval_frames: int = 256            # test frames per intermediate evaluation (0: all); the last round uses all
    matcha_budget: float = 0.5
    checkpoint_every: int = 5         # silos checkpoint every K rounds (0: never); SFL server every round
    max_concurrent_compute: int = 0   # silos training at once on this machine (lock files in the run dir); 0: no cap
    train: TrainConfig = field(default_factory=TrainConfig)
    bus: BusConfig = field(default_factory=BusConfig)

    def validate(self) -> "RunConfig":
        _choice(self, "mode", MODES, section="run")
        _choice(self, "algo", ALGOS, section="run")
        _positive(self, "silos", "rounds", "eval_every", section="run")
        _non_negative(self, "seed", "checkpoint_every", "eval_frames", "max_concurrent_compute", section="run")
        if not 0.0 < self.matcha_budget <= 1.0:
            raise ConfigError(f"[run] matcha_budget: must lie in (0, 1], got {self.matcha_budget!r}")
        if not self.run_id or not all(c.isalnum() or c in "_.-" for c in self.run_id):
            raise ConfigError(f"[run] run_id: use letters, digits, '_', '.', '-', got {self.run_id!r}")
        self.train.validate()
        self.bus.validate()
        return self

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)

    # -- TOML ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        run = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("train", "bus")}
        bus = dataclasses.asdict(self.bus)
        bus["routers"] = list(self.bus.routers)
        return {"run": run, "train": dataclasses.asdict(self.train), "bus": bus}

    def save(self, path: str | os.PathLike) -> Path:
        return atomic_write_text(path, tomli_w.dumps(self.to_dict()))

    @classmethod
    def from_dict(cls, data: dict[str, Any], where: str = "config") -> "RunConfig":
        unknown = set(data) - {"run", "train", "bus"}
        if unknown:
            raise ConfigError(f"{where}: unknown section(s) {sorted(unknown)}")
        run = _build(cls, data.get("run", {}), "run", where, skip=("train", "bus"))
        train = _build(TrainConfig, data.get("train", {}), "train", where)
        bus_data = dict(data.get("bus", {}))
        if "routers" in bus_data:
            if not isinstance(bus_data["routers"], list):
                raise ConfigError(f"{where} [bus] routers: expected a list of endpoints")
            bus_data["routers"] = tuple(bus_data["routers"])
        bus = _build(BusConfig, bus_data, "bus", where)
        try:
            return dataclasses.replace(run, train=train, bus=bus).validate()
        except ConfigError as err:
            raise ConfigError(f"{where} {err}") from None

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RunConfig":
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise ConfigError(f"{path}: no such config file") from None
        except tomllib.TOMLDecodeError as err:
            raise ConfigError(f"{path}: not valid TOML: {err}") from None
        return cls.from_dict(data, where=str(path))


def _build(cls: type, values: dict[str, Any], section: str, where: str, skip: tuple[str, ...] = ()) -> Any:
    known = {f.name: f for f in fields(cls) if f.name not in skip}
    if not isinstance(values, dict):
        raise ConfigError(f"{where} [{section}]: expected a table")
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{where} [{section}] {key}: unknown key; known keys: {sorted(known)}")
        expected = type(getattr(cls(), key))
        ok = isinstance(value, expected) or (expected is float and isinstance(value, int))
        if isinstance(value, bool) and expected is not bool:
            ok = False
        if not ok:
            raise ConfigError(f"{where} [{section}] {key}: expected {expected.__name__}, got {value!r}")
    converted = {k: float(v) if type(getattr(cls(), k)) is float else v for k, v in values.items()}
    return cls(**converted)


def _section(obj: Any, section: str | None) -> str:
    if section:
        return section
    return {"TrainConfig": "train", "BusConfig": "bus"}.get(type(obj).__name__, "run")


def _choice(obj: Any, name: str, options: tuple[str, ...], section: str | None = None) -> None:
    value = getattr(obj, name)
    if value not in options:
        raise ConfigError(f"[{_section(obj, section)}] {name}: {value!r} is not one of {list(options)}")


def _positive(obj: Any, *names: str, section: str | None = None) -> None:
    for name in names:
        value = getattr(obj, name)
        if not value > 0:
            raise ConfigError(f"[{_section(obj, section)}] {name}: must be > 0, got {value!r}")


def _non_negative(obj: Any, *names: str, section: str | None = None) -> None:
    for name in names:
        value = getattr(obj, name)
        if value < 0:
            raise ConfigError(f"[{_section(obj, section)}] {name}: must be >= 0, got {value!r}")
