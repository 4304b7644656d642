"""A federated method is one module: its local objective, its settings, what it needs, its docs row.

A method module (``learn/methods/<name>.py``, or any module another installed package names
under the ``fedcdl.methods`` entry point) defines ``METHOD = Method(...)``: the objective class
the silos train with, the modes it runs in, its ``[method.<name>]`` settings dataclass (each
field with its default, its help line, its bounds or choices, and the ``fedcdl run`` flag
that sets it), whether it needs the model's features, and the summary its row of
docs/METHODS.md shows. The runtime carries a method's table without knowing its fields; the
method's own dataclass validates it here (:func:`settings_of`). The registry is read without
importing torch (the launcher checks runs with it): a method module reaches torch through
:data:`torch`, a stand-in that imports it on first use.

Objectives see the learner at three moments: ``begin_round`` (the weights the round starts
from: SFL's global model, DFL's mixed one), ``step`` and ``end_round`` (after the local steps,
before the silo publishes and mixes: the pre-mix model). They never see a message or a
transport; extra exchanged state is declared (``extra_state``) and carried by the roles
(learn/exchange.py).
"""

from __future__ import annotations

import importlib
import logging
import pkgutil
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields
from typing import Any, ClassVar

from fedcdl.runtime.settings import ConfigError, RunConfig

log = logging.getLogger("fedcdl.learn")
ENTRY_POINTS = "fedcdl.methods"  # group another package registers its method modules under


class _Lazy:
    """A module imported on first attribute access (method modules import without torch)."""

    def __init__(self, name: str) -> None:
        self._name = name

    def __getattr__(self, attr: str) -> Any:
        return getattr(importlib.import_module(self._name), attr)


torch = _Lazy("torch")


# -- settings -------------------------------------------------------------------------------------
def option(default: Any, help: str, *, choices: tuple[str, ...] = (), low: float | None = None,
           high: float | None = None, low_open: bool = False, flag: str = "") -> Any:
    """One field of a method's settings: default, help line, the allowed values, and its flag
    (``flag="cdl-on"`` makes ``fedcdl run --cdl-on``; "" : reachable by ``--set`` only)."""
    return field(default=default, metadata={"help": help, "choices": choices, "low": low, "high": high,
                                            "low_open": low_open, "flag": flag})


@dataclass(frozen=True)
class MethodSettings:
    """A method's ``[method.<name>]`` table; subclasses declare fields with :func:`option`."""

    def check(self) -> None:
        """Rules between fields (one ConfigError naming the key); by default none."""


def build_settings(cls: type[MethodSettings], name: str, values: Mapping[str, Any], where: str = "") -> MethodSettings:
    """``cls`` from a table's values (defaults for the rest), type- and range-checked."""
    prefix = f"{where} " if where else ""
    known = {f.name: f for f in fields(cls)}
    for key, value in values.items():
        if key not in known:
            raise ConfigError(f"{prefix}[method.{name}] {key}: unknown key; known keys: {sorted(known)}")
        expected = type(known[key].default)
        ok = isinstance(value, expected) or (expected is float and isinstance(value, int))
        if not ok or (isinstance(value, bool) and expected is not bool):
            raise ConfigError(f"{prefix}[method.{name}] {key}: expected {expected.__name__}, got {value!r}")
    settings = cls(**{k: float(v) if type(known[k].default) is float else v for k, v in values.items()})
    for f in fields(cls):
        meta, value = f.metadata, getattr(settings, f.name)
        if meta.get("choices") and value not in meta["choices"]:
            raise ConfigError(f"{prefix}[method.{name}] {f.name}: {value!r} is not one of {list(meta['choices'])}")
        low, high = meta.get("low"), meta.get("high")
        if low is not None or high is not None:
            lo = -float("inf") if low is None else low
            hi = float("inf") if high is None else high
            inside = (lo < value if meta.get("low_open") else lo <= value) and value <= hi  # NaN fails
            if not inside:
                span = f"({lo}, {hi}]" if meta.get("low_open") else f"[{lo}, {hi}]"
                raise ConfigError(f"{prefix}[method.{name}] {f.name}: must lie in {span}, got {value!r}")
    try:
        settings.check()
    except ConfigError as err:
        raise ConfigError(f"{prefix}{err}") from None
    return settings


def _no_features(config: RunConfig, settings: Any) -> str:
    return ""


# -- the objective ----------------------------------------------------------------------------------
class Objective:
    """One local objective. ``siamese``: the learner also holds a sub-network."""

    name: ClassVar[str] = ""
    siamese: ClassVar[bool] = False

    def __init__(self, learner: Any) -> None:
        self.train_cfg = learner.train_cfg
        self.settings = settings_of(learner.config, self.name)

    def begin_round(self, learner: Any, round_k: int) -> None:
        """Called before a round's local steps, on the weights the round starts from."""

    def step(self, learner: Any, images: Any, labels: Any, round_k: int) -> dict[str, float]:
        """One optimisation step; returns the losses to record (at least ``loss``)."""
        raise NotImplementedError

    def end_round(self, learner: Any, round_k: int) -> None:
        """Called after a round's local steps, on the pre-mix weights (before publishing)."""

    @classmethod
    def trains_sub_network(cls, settings: Any) -> bool:
        """Whether the sub-network (if any) has an optimiser of its own."""
        return cls.siamese

    def checkpoint_state(self, learner: Any) -> tuple[dict[str, Any], dict]:
        """State beyond the learner's (tensors, JSON meta) needed to continue bit-identically."""
        return {}, {}

    def own_models(self, learner: Any) -> dict[str, Any]:
        """The models this silo ends with, scored on its own test frames (the per-silo view):
        ``model``, the backbone it would deploy, and any other the method keeps (CDL's
        ``sub_network``). A personalised method returns its personal model as ``model``."""
        return {"model": learner.backbone}

    def restore_state(self, learner: Any, tensors: Mapping[str, Any], meta: Mapping) -> None:
        """Inverse of :meth:`checkpoint_state`."""

    # -- extra exchanged state (SCAFFOLD's control variates, gradient tracking's tracker) ----------
    # An objective with ``extra_state`` sends one tensor per trainable parameter beside the backbone,
    # named ``<extra_state>/<parameter>``, in the same signed message; the roles put them in and take
    # them out (learn/exchange.py), the wire only sees more tensors of declared names and shapes.
    extra_state: ClassVar[str] = ""            # name prefix of the extra tensors; "": none
    server_rule: ClassVar[type | None] = None  # SFL: the server's half of the extra state

    @classmethod
    def extra_specs(cls, module: Any) -> dict[str, tuple[str, tuple[int, ...]]]:
        """name -> (dtype, shape) of the extra tensors in every weights (and SFL global) message."""
        if not cls.extra_state:
            return {}
        return {f"{cls.extra_state}/{name}": ("float32", tuple(p.shape)) for name, p in module.named_parameters()}

    def outgoing(self) -> dict[str, Any]:
        """The extra tensors of this round's weights message ({} without extra state)."""
        return {}

    def incoming(self, tensors: Mapping[str, Any]) -> None:
        """The extra tensors that came in: SFL, the global message's; DFL, the mixed ones."""


# -- the method -------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Method:
    """What a method is and asks of a run; a method module's ``METHOD``."""

    name: str
    objective: type[Objective]
    summary: str                                   # its docs/METHODS.md row: what it does
    reference: str = ""                            # where it comes from
    modes: tuple[str, ...] = ("cll", "sfl", "dfl")  # the run modes it makes sense in
    settings: type[MethodSettings] = MethodSettings
    needs_features: Callable[[RunConfig, Any], str] = _no_features
    """The setting that needs the model's features before the head, as the error names it; "": none."""
    server_step: Callable[[Any, set[str]], Any] | None = None
    """SFL: the server's step after aggregation (learn/server_step.py), built from (settings,
    parameter names); None: the aggregate is the next global model (FedAvg)."""

    @property
    def extra_state(self) -> str:
        return self.objective.extra_state


def _modules() -> list[tuple[str, str]]:
    """(module name, where it came from) of every method: the tree's, then the entry points'."""
    from importlib.metadata import entry_points

    from fedcdl.learn import methods

    found = [(f"fedcdl.learn.methods.{info.name}", "fedcdl") for info in pkgutil.iter_modules(methods.__path__)
             if not info.name.startswith("_")]
    for point in entry_points(group=ENTRY_POINTS):
        found.append((point.value.split(":")[0], f"entry point {point.name!r} of {point.dist.name if point.dist else '?'}"))
    return found


_REGISTRY: dict[str, Method] = {}
_OF_THE_TREE: set[str] = set()  # the names learn/methods/ defines (docs/METHODS.md lists these)


def methods() -> dict[str, Method]:
    """name -> Method, the tree's methods and those of installed plug-ins (read once)."""
    if not _REGISTRY:
        for module_name, origin in _modules():
            module = importlib.import_module(module_name)
            found = getattr(module, "METHOD", None)
            if not isinstance(found, Method):
                raise ConfigError(f"{module_name} ({origin}): defines no METHOD = Method(...)")
            if found.name in _REGISTRY:
                raise ConfigError(f"{module_name} ({origin}): method {found.name!r} is already registered")
            if found.objective.name != found.name:
                raise ConfigError(f"{module_name}: METHOD {found.name!r} names objective {found.objective.name!r}")
            _REGISTRY[found.name] = found
            if origin == "fedcdl":
                _OF_THE_TREE.add(found.name)
    return dict(_REGISTRY)


def method(name: str) -> Method:
    known = methods()
    if name not in known:
        raise ConfigError(f"[run] algo: {name!r} is not one of {sorted(known)}")
    return known[name]


def objective_class(name: str) -> type[Objective]:
    return method(name).objective


def settings_of(config: RunConfig, name: str | None = None, where: str = "") -> Any:
    """The typed, validated ``[method.<name>]`` settings of a run (default: its own method)."""
    name = name or config.algo
    return build_settings(method(name).settings, name, config.method.get(name, {}), where)


def check_tables(config: RunConfig, where: str = "") -> None:
    """Every ``[method.<name>]`` table of the run names a method and validates."""
    known = methods()
    prefix = f"{where} " if where else ""
    for name in config.method:
        if name not in known:
            raise ConfigError(f"{prefix}[method.{name}]: no such method; known: {sorted(known)}")
        settings_of(config, name, where)


def completed(config: RunConfig) -> RunConfig:
    """The run with its own method's table written out in full (a run directory's config.toml
    then says every value the method used, defaults included)."""
    settings = settings_of(config)
    table = {f.name: getattr(settings, f.name) for f in fields(settings)}
    if not table:
        return config
    return config.replace(method={**config.method, config.algo: table})


@dataclass(frozen=True)
class Flag:
    """A ``fedcdl run`` option a method's settings field declares."""

    flag: str
    key: str            # the setting it sets: method.<name>.<field>
    kind: type
    default: Any
    help: str
    choices: tuple[str, ...]


def method_flags() -> list[Flag]:
    """Every method's flags, in registry order (names are unique across methods)."""
    flags: dict[str, Flag] = {}
    for name, found in methods().items():
        for f in fields(found.settings):
            if f.metadata.get("flag"):
                flag = f.metadata["flag"]
                if flag in flags:
                    raise ConfigError(f"method {name!r}: flag --{flag} is already {flags[flag].key}'s")
                flags[flag] = Flag(flag, f"method.{name}.{f.name}", type(f.default), f.default,
                                   f"{name}: {f.metadata['help']}", tuple(f.metadata.get("choices", ())))
    return list(flags.values())


def default_of(key: str) -> Any:
    """The default of a method's setting, ``method.<name>.<field>``."""
    _, name, field_name = key.split(".")
    return getattr(method(name).settings(), field_name)


def names_line() -> str:
    """The methods as a help text lists them: ``plain | fedprox | ... | scaffold (sfl)``."""
    parts = []
    for name, found in methods().items():
        only = "" if set(found.modes) == {"cll", "sfl", "dfl"} else f" ({' or '.join(found.modes)})"
        parts.append(name + only)
    return " | ".join(parts)


# -- docs/METHODS.md's table ----------------------------------------------------------------------------
TABLE_BEGIN = "<!-- methods table: generated by `python -m fedcdl.learn.method docs/METHODS.md`; do not edit -->"
TABLE_END = "<!-- end of the methods table -->"


def methods_table() -> str:
    """The registry as a Markdown table: one row per method, its settings with their defaults."""
    rows = ["| `--algo` | what it does | modes | exchanged beside the backbone | settings `[method.<name>]` (default) |",
            "|---|---|---|---|---|"]
    for name, found in sorted(methods().items()):
        if name not in _OF_THE_TREE:  # a plug-in documents itself
            continue
        keys = ", ".join(f"`{f.name}` ({f.default!r})" for f in fields(found.settings)) or "-"
        summary = found.summary + (f" ({found.reference})" if found.reference else "")
        rows.append(f"| `{name}` | {summary} | {', '.join(found.modes)} | {found.extra_state or '-'} | {keys} |")
    return "\n".join(rows)


def with_table(text: str) -> str:
    """``text`` (docs/METHODS.md) with its generated table replaced by today's."""
    head, begin, rest = text.partition(TABLE_BEGIN)
    _, end, tail = rest.partition(TABLE_END)
    if not begin or not end:
        raise ValueError("docs/METHODS.md: the generated table's markers are missing")
    return f"{head}{TABLE_BEGIN}\n{methods_table()}\n{TABLE_END}{tail}"


# -- what objectives share ------------------------------------------------------------------------------
def frozen_copy(module: Any) -> Any:
    """A copy of ``module`` in eval mode (no dropout, BN running statistics) with no gradients."""
    import copy

    frozen = copy.deepcopy(module)
    frozen.eval()
    frozen.requires_grad_(False)
    return frozen


def copy_weights(source: Any, target: Any) -> None:
    """Every parameter and buffer of ``source`` into ``target`` (same architecture)."""
    values = source.state_dict()
    with torch.no_grad():
        for name, value in target.state_dict().items():
            value.copy_(values[name])


class mode:  # noqa: N801 - used as a context manager, like torch.no_grad
    """``module`` in train or eval mode for the block, then back in the mode it was in."""

    def __init__(self, module: Any, train: bool) -> None:
        self.module, self.train, self.was = module, train, module.training

    def __enter__(self) -> None:
        self.module.train(self.train)

    def __exit__(self, *exc: object) -> None:
        self.module.train(self.was)


if __name__ == "__main__":
    import sys
    from pathlib import Path

    from fedcdl.learn import method as registry  # the module, not this __main__ copy of it
    from fedcdl.runtime.storage import atomic_write_text

    target = Path(sys.argv[1])
    atomic_write_text(target, registry.with_table(target.read_text(encoding="utf-8")))
