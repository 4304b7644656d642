"""Shared test set-up: one torch thread, deterministic kernels, a tiny labelled test dataset."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

# One thread per BLAS / OpenMP pool in every test process (and what it starts), set before numpy
# and torch load: the suite runs 4 xdist workers on 2 cores, where a second thread only spins
# (OpenBLAS and OpenMP busy-wait): eigh on Exodus cost 3.5x its single-thread CPU that way.
for _pool in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_pool, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402
from hypothesis.configuration import set_hypothesis_home_dir  # noqa: E402

from runs_support import triangle_gml  # noqa: E402
from fedcdl.learn.learner import ArraySplit, configure_torch  # noqa: E402

configure_torch()
# Runs in tests (and the processes they start, which inherit this) draw no PNGs: drawing costs a
# second or two of CPU per run and the records are what tests read. tests/runtime/test_report.py
# and tests/launch/test_engine.py turn it back on where the plots are the subject.
os.environ["FEDCDL_PLOTS"] = "0"


def _worker_ports() -> None:
    """Under pytest-xdist each worker draws its runs' ports from its own slice of the window
    below the ephemeral range (FEDCDL_PORTS), so two workers' runs cannot pick the same ports
    between the check and the bind."""
    worker, count = os.environ.get("PYTEST_XDIST_WORKER", ""), os.environ.get("PYTEST_XDIST_WORKER_COUNT", "")
    if not worker.startswith("gw") or not count.isdigit() or os.environ.get("FEDCDL_PORTS"):
        return
    from fedcdl.proto.zenoh_bus import ephemeral_port_floor

    lo, hi = 20000, ephemeral_port_floor()
    hi = hi if hi - lo >= 2000 * int(count) else 60000
    width = (hi - lo) // int(count)
    first = lo + int(worker[2:]) * width
    os.environ["FEDCDL_PORTS"] = f"{first}-{first + width - 1}"


_worker_ports()

# Hypothesis: no example database (it would write .hypothesis/ into whatever directory pytest
# runs from, the repository included), and modest example counts so the default suite stays
# fast; ``--hypothesis-profile=thorough`` draws 10x as many (the wire totality test: 10,000).
# Its other caches (constants, unicode data) go to the temporary directory for the same reason.
if not os.environ.get("HYPOTHESIS_STORAGE_DIRECTORY"):
    set_hypothesis_home_dir(Path(tempfile.gettempdir()) / "fedcdl-hypothesis")
settings.register_profile("default", max_examples=100, database=None)
settings.register_profile("thorough", max_examples=1000, database=None)
settings.load_profile("default")


def toy_split(n: int = 48, size: int = 32, seed: int = 0) -> ArraySplit:
    """TEST DATA ONLY (not driving data): random uint8 frames whose label is their mean brightness offset."""
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, size=(n, 1, size, size), dtype=np.uint8)
    labels = (images.reshape(n, -1).mean(axis=1) / 127.5 - 1.0).astype(np.float32)
    return ArraySplit(images, labels)


@pytest.fixture
def toy():
    return toy_split


class ToyDataset:
    """TEST DATA ONLY (not driving data): a few random frames per silo, held in memory."""

    def __init__(self, silos: int = 4, per_silo: int = 24, size: int = 32, test: int = 40, seed: int = 0) -> None:
        self.num_silos = silos
        self.image_size = size
        self._train = [toy_split(per_silo, size, seed * 1000 + i) for i in range(silos)]
        self._test = toy_split(test, size, seed * 1000 + 999)

    def train(self, i: int) -> ArraySplit:
        return self._train[i]

    def val(self, i: int) -> ArraySplit:
        return self._train[i]

    def test(self) -> ArraySplit:
        return self._test

    def union_train(self) -> ArraySplit:
        return ArraySplit(np.concatenate([s.images for s in self._train]),
                          np.concatenate([s.labels for s in self._train]))


@pytest.fixture
def toy_dataset():
    return ToyDataset


# -- small real data sets for multi-process runs (session-wide, built once) --------------------

@pytest.fixture(scope="session")
def gaia_tiny(tmp_path_factory):
    """The built-in synthetic driving scenes for Gaia's 11 silos, at 64x64, a few frames each."""
    from fedcdl.learn.data import synthesize

    path = tmp_path_factory.mktemp("data") / "tiny11"
    synthesize(path, silos=11, per_silo=24, seed=0, image_size=64, test_size=64, val_fraction=0.25)
    return path




@pytest.fixture(scope="session")
def triangle(tmp_path_factory) -> tuple[Path, Path]:
    """A 3-silo underlay (a Topology-Zoo-style GML given by path) and a matching tiny data set."""
    from fedcdl.learn.data import synthesize

    root = tmp_path_factory.mktemp("triangle")
    (root / "triangle.gml").write_text(triangle_gml(100.0, 200.0, 250.0))
    synthesize(root / "data", silos=3, per_silo=24, seed=0, image_size=64, test_size=32, val_fraction=0.25)
    return root / "triangle.gml", root / "data"




def pytest_collection_modifyitems(config, items):
    """Multi-process runs (10-40 s each) first, the many short tests after: with xdist's work
    stealing the short ones fill in around the long ones instead of one long run ending the
    suite alone on one core."""
    items.sort(key=lambda item: item.get_closest_marker("process") is None)
