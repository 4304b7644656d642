"""Local training of one silo: the model(s), the objective, the optimiser, the data sampler.

A :class:`LocalLearner` knows nothing of processes or transports. It trains ``u`` local
steps per round with the objective its run names (learn/methods/) and exposes the
backbone as named numpy arrays (parameters and BN running statistics) for exchange and
aggregation.

Determinism: every learner owns its torch RNG state (dropout) and its numpy sampler, so
the same seed gives bit-identical weights whether silos share a process or not.
"""

from __future__ import annotations

import contextlib
import copy
import warnings
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch
from torch import nn

from fedcdl.runtime.settings import RunConfig, TrainConfig
from fedcdl.learn import optim, precision
from fedcdl.learn.models import Recipe, build_model
from fedcdl.learn.method import Objective, objective_class, settings_of


class SplitLike(Protocol):
    images: np.ndarray  # (n, 1, H, W) uint8
    labels: np.ndarray  # (n,) float32


@dataclass
class ArraySplit:
    """A split held in memory (tests and tools); data caches give memory-mapped ones."""

    images: np.ndarray
    labels: np.ndarray

    def __len__(self) -> int:
        return len(self.labels)


def configure_torch() -> None:
    """One intra-op thread and deterministic kernels: the same seed gives the same weights."""
    torch.set_num_threads(1)
    with contextlib.suppress(RuntimeError):
        torch.set_num_interop_threads(1)
    deterministic_kernels()
    # Frames come from read-only memory maps and weights from read-only message buffers; they
    # are only ever read or copied into the model, never written through the tensor view.
    warnings.filterwarnings("ignore", message="The given NumPy array is not writable")


def deterministic_kernels() -> None:
    """torch.use_deterministic_algorithms(True) without its import of torch._inductor (and with it
    torch._dynamo), a flag only torch.compile reads: about 2.8 s of CPU saved in each process (the
    silos' optimisers, learn/optim.py, do not import it either). ``[train] compile`` sets it
    (:func:`compile_modules`)."""
    setter = getattr(torch._C, "_set_deterministic_algorithms", None)
    if setter is None:  # a torch without the private setter: the public call, whatever it costs
        torch.use_deterministic_algorithms(True)
    else:
        setter(True, warn_only=False)


def compile_modules(*modules: nn.Module | None) -> None:
    """``[train] compile``: torch.compile each module's forward in place (its parameters, state
    dict and optimiser stay the same objects). The public deterministic switch is set first:
    it also sets inductor's flag, which :func:`deterministic_kernels` leaves alone."""
    torch.use_deterministic_algorithms(True)
    for module in modules:
        if module is not None:
            module.compile()


def model_recipe(train: TrainConfig) -> Recipe:
    """The [train] keys that say how DroNet/FADNet are built (input normalisation, init, padding)."""
    return Recipe(input_norm=train.input_norm, conv_init=train.conv_init, head_init=train.head_init,
                  conv_padding=train.conv_padding)


def init_model(model: str, image_size: int, seed: int, recipe: Recipe | None = None) -> nn.Module:
    """The shared initial model: every silo and the server build the same one from ``seed``."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        return build_model(model, image_size, recipe)


def round_labels(labels: np.ndarray, step: float) -> np.ndarray:
    """Labels rounded to multiples of ``step`` (half to even, as torch.round); step 0 leaves them as they are."""
    if step <= 0:
        return labels
    return (np.round(labels.astype(np.float64) / step) * step).astype(np.float32)


def exchanged_names(module: nn.Module) -> list[str]:
    """State entries that travel: parameters and floating BN buffers (not batch counters)."""
    return [name for name, value in module.state_dict().items() if value.is_floating_point()]


def state_arrays(module: nn.Module) -> dict[str, np.ndarray]:
    """The exchanged state as C-contiguous float32 numpy arrays (copies, safe to send while
    training goes on), whatever memory format the module keeps its weights in."""
    state = module.state_dict()
    return {name: np.array(state[name].detach().cpu().numpy(), dtype=np.float32, order="C", copy=True)
            for name in exchanged_names(module)}


def load_state_arrays(module: nn.Module, arrays: Mapping[str, np.ndarray]) -> None:
    """Load exchanged arrays into ``module``; names and shapes must match exactly."""
    state = module.state_dict()
    expected = exchanged_names(module)
    if sorted(arrays) != sorted(expected):
        missing = sorted(set(expected) - set(arrays))
        extra = sorted(set(arrays) - set(expected))
        raise ValueError(f"backbone state mismatch: missing {missing[:5]}, unexpected {extra[:5]}")
    with torch.no_grad():
        for name in expected:
            target = state[name]
            value = arrays[name]
            if tuple(value.shape) != tuple(target.shape):
                raise ValueError(f"backbone state {name}: shape {tuple(value.shape)} != {tuple(target.shape)}")
            target.copy_(torch.from_numpy(np.ascontiguousarray(value, dtype=np.float32)))


_NUMPY_FLOATS = (torch.float16, torch.float32, torch.float64)


def tensor_is_finite(value: torch.Tensor) -> bool:
    """No NaN and no inf in ``value``. numpy's pass over a CPU tensor's memory, strided as it
    lies (a channels_last weight needs no copy): 0.6 ms for the Siamese pair's 92 tensors where
    ``torch.isfinite(v).all()`` takes 3 ms, once a round in every silo."""
    if value.device.type == "cpu" and value.dtype in _NUMPY_FLOATS:
        return bool(np.isfinite(value.detach().numpy()).all())
    return bool(torch.isfinite(value).all())


def tensor_specs(module: nn.Module) -> dict[str, tuple[str, tuple[int, ...]]]:
    """name -> (dtype, shape) of the exchanged state, for strict message decoding."""
    state = module.state_dict()
    return {name: ("float32", tuple(state[name].shape)) for name in exchanged_names(module)}


class BatchSampler:
    """Shuffled epochs over a split, drawn from a seeded numpy generator."""

    def __init__(self, size: int, batch_size: int, seed: tuple[int, ...]) -> None:
        if size <= 0:
            raise ValueError("cannot sample batches from an empty split")
        self.size = size
        self.batch_size = min(batch_size, size)
        self.rng = np.random.default_rng(np.random.SeedSequence(list(seed)))
        self._order = np.empty(0, dtype=np.int64)
        self._cursor = 0

    def next_indices(self) -> np.ndarray:
        if self._cursor + self.batch_size > len(self._order):
            self._order = self.rng.permutation(self.size)
            self._cursor = 0
        batch = np.sort(self._order[self._cursor : self._cursor + self.batch_size])
        self._cursor += self.batch_size
        return batch

    def state(self) -> dict:
        return {"rng": self.rng.bit_generator.state, "order": self._order.tolist(), "cursor": self._cursor}

    def load_state(self, state: dict) -> None:
        self.rng.bit_generator.state = state["rng"]
        self._order = np.asarray(state["order"], dtype=np.int64)
        self._cursor = int(state["cursor"])


class LocalLearner:
    """One silo's trainable state: backbone (+ sub-network for CDL), optimisers, sampler."""

    def __init__(self, config: RunConfig, train_split: SplitLike, image_size: int, silo_id: int = 0,
                 algo: str | None = None) -> None:
        self.config = config
        self.train_cfg: TrainConfig = config.train
        self.algo = algo or config.algo
        objective = objective_class(self.algo)
        self.silo_id = silo_id
        self.split = train_split
        self.samples = len(train_split.labels)
        self.backbone = init_model(config.model, image_size, config.seed, model_recipe(self.train_cfg))
        # precision hook (learn/precision.py): refuse what this device cannot run, lay out the model.
        self._device = precision.module_device(self.backbone)
        precision.check_precision(self.train_cfg.precision, self._device)
        self._batch_format = precision.memory_format_of(
            precision.prepare_model(self.backbone, self.train_cfg.memory_format))
        self.sub_network = copy.deepcopy(self.backbone) if objective.siamese else None
        if self.train_cfg.compile:
            compile_modules(self.backbone, self.sub_network)
        self.backbone_opt = self._optimiser(self.backbone)
        self.sub_opt = self._optimiser(self.sub_network) \
            if self.sub_network is not None and objective.trains_sub_network(settings_of(config, self.algo)) else None
        self.sampler = BatchSampler(self.samples, self.train_cfg.batch_size, (config.seed, silo_id, 17))
        gen = torch.Generator().manual_seed(int(np.random.SeedSequence([config.seed, silo_id, 29]).generate_state(1)[0]))
        self._rng_state = gen.get_state()
        self.objective: Objective = objective(self)
        self.steps_done = 0

    def _optimiser(self, module: nn.Module) -> optim.Optimizer:
        """Adam (the paper's), or SGD (``[train] optimizer = "sgd"``, ``momentum`` 0 by default:
        SCAFFOLD's and DSGT's analysed setting); learn/optim.py, torch.optim's arithmetic without
        its start-up."""
        cfg = self.train_cfg
        if cfg.optimizer == "sgd":
            return optim.SGD(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, momentum=cfg.momentum)
        return optim.Adam(module.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)

    @contextlib.contextmanager
    def _own_rng(self) -> Iterator[None]:
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self._rng_state)
            try:
                yield
            finally:
                self._rng_state = torch.get_rng_state()

    def _batch(self) -> tuple[torch.Tensor, torch.Tensor]:
        idx = self.sampler.next_indices()
        images = torch.from_numpy(np.ascontiguousarray(self.split.images[idx]))
        labels = np.asarray(self.split.labels[idx], dtype=np.float32)
        if not np.all(np.isfinite(labels)):
            raise ValueError(f"silo {self.silo_id}: non-finite steering label in batch {idx.tolist()[:8]}")
        labels = round_labels(labels, self.train_cfg.label_step)
        return precision.prepare_batch(images, self._batch_format), torch.from_numpy(labels)  # precision hook

    def forward(self, module: nn.Module, images: torch.Tensor) -> torch.Tensor:
        """Steering output in fp32 for the loss; the forward itself runs at ``[train] precision``."""
        with precision.forward_context(self.train_cfg.precision, self._device):  # precision hook
            return module(images).float()

    def forward_with_representation(self, module: nn.Module,
                                    images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(steering, the features the head reads), both fp32, one forward pass at ``[train] precision``."""
        if not hasattr(module, "forward_with_representation"):
            raise ValueError(f"model {type(module).__name__} exposes no features before its head")
        with precision.forward_context(self.train_cfg.precision, self._device):  # precision hook
            out, z = module.forward_with_representation(images)
            return out.float(), z.float()

    def train_round(self, round_k: int, steps: int | None = None) -> dict[str, float]:
        """Run ``u`` local steps of the objective; returns mean losses over the steps."""
        steps = self.train_cfg.local_steps if steps is None else steps
        self.objective.begin_round(self, round_k)
        totals: dict[str, float] = {}
        self.backbone.train()
        if self.sub_network is not None:
            self.sub_network.train()
        with self._own_rng():
            for _ in range(steps):
                images, labels = self._batch()
                for key, value in self.objective.step(self, images, labels, round_k).items():
                    totals[key] = totals.get(key, 0.0) + value
        self.objective.end_round(self, round_k)  # the pre-mix weights: before publishing and mixing
        self.steps_done += steps
        return {key: value / max(1, steps) for key, value in totals.items()}

    # -- checkpoints ---------------------------------------------------------------------
    def checkpoint_state(self) -> tuple[dict[str, torch.Tensor], dict]:
        """Everything needed to continue bit-identically: weights, Adam moments, RNG, sampler."""
        tensors: dict[str, torch.Tensor] = {"rng": self._rng_state.clone()}
        meta: dict = {"sampler": self.sampler.state(), "steps_done": self.steps_done, "algo": self.algo}
        for prefix, module in (("backbone", self.backbone), ("sub", self.sub_network)):
            if module is not None:
                tensors.update({f"{prefix}/{n}": v for n, v in module.state_dict().items()})
        for prefix, opt in (("opt_backbone", self.backbone_opt), ("opt_sub", self.sub_opt)):
            if opt is None:
                continue
            state = opt.state_dict()
            meta[f"{prefix}/param_groups"] = state["param_groups"]
            for index, slots in state["state"].items():
                for slot, value in slots.items():
                    if value is not None:  # SGD without momentum keeps momentum_buffer None
                        tensors[f"{prefix}/{index}/{slot}"] = torch.as_tensor(value)
        objective_tensors, meta["objective"] = self.objective.checkpoint_state(self)
        tensors.update({f"objective/{name}": value for name, value in objective_tensors.items()})
        return tensors, meta

    def restore_state(self, tensors: Mapping[str, torch.Tensor], meta: Mapping) -> None:
        """Inverse of :meth:`checkpoint_state`; raises ValueError on a mismatched checkpoint."""
        if meta.get("algo") != self.algo:
            raise ValueError(f"checkpoint is for objective {meta.get('algo')!r}, this run uses {self.algo!r}")
        for prefix, module in (("backbone", self.backbone), ("sub", self.sub_network)):
            if module is None:
                continue
            wanted = module.state_dict()
            loaded = {n: tensors[f"{prefix}/{n}"] for n in wanted if f"{prefix}/{n}" in tensors}
            if len(loaded) != len(wanted):
                raise ValueError(f"checkpoint lacks {len(wanted) - len(loaded)} {prefix} tensors")
            module.load_state_dict(loaded)
        for prefix, opt in (("opt_backbone", self.backbone_opt), ("opt_sub", self.sub_opt)):
            if opt is None:
                continue
            state: dict[int, dict[str, torch.Tensor]] = {}
            for name, value in tensors.items():
                if name.startswith(prefix + "/"):
                    _, index, slot = name.split("/", 2)
                    state.setdefault(int(index), {})[slot] = value
            opt.load_state_dict({"state": state, "param_groups": meta[f"{prefix}/param_groups"]})
        self.objective.restore_state(self, {name[len("objective/"):]: value for name, value in tensors.items()
                                            if name.startswith("objective/")}, meta.get("objective", {}))
        self._rng_state = tensors["rng"].clone()
        self.sampler.load_state(meta["sampler"])
        self.steps_done = int(meta["steps_done"])

    # -- exchange ------------------------------------------------------------------------
    def backbone_arrays(self) -> dict[str, np.ndarray]:
        return state_arrays(self.backbone)

    def is_finite(self) -> bool:
        """Whether every parameter and buffer of the networks is finite (no NaN, no inf)."""
        networks = [self.backbone] + ([self.sub_network] if self.sub_network is not None else [])
        with torch.no_grad():
            return all(tensor_is_finite(v) for net in networks for v in net.state_dict().values()
                       if v.is_floating_point())

    def load_backbone(self, arrays: Mapping[str, np.ndarray]) -> None:
        load_state_arrays(self.backbone, arrays)

    def parameter_count(self) -> int:
        total = sum(p.numel() for p in self.backbone.parameters())
        if self.sub_network is not None:
            total += sum(p.numel() for p in self.sub_network.parameters())
        return total


def run_parameter_count(model: nn.Module, algo: str) -> int:
    """Trainable parameters one silo holds: the backbone, twice for a Siamese pair (CDL)."""
    per_network = sum(p.numel() for p in model.parameters())
    return per_network * (2 if objective_class(algo).siamese else 1)


def exchanged_float_count(model: nn.Module, algo: str = "plain") -> int:
    """Floats that travel per message: parameters plus BN running statistics, plus the extra
    state the run's objective exchanges (SCAFFOLD's control variates, the tracker)."""
    state = model.state_dict()
    extra = objective_class(algo).extra_specs(model)
    return sum(int(state[name].numel()) for name in exchanged_names(model)) + \
        sum(int(np.prod(shape)) for _, shape in extra.values())
