"""Driving data for the silos: a synthetic non-IID scene generator, importers, a shared cache.

    from fedcdl.learn.data import open_dataset, DataError, synthesize, SYNTH_PRESETS
    ds = open_dataset(path)              # validates the manifest and files; raises DataError
    ds.train(i), ds.val(i), ds.test(), ds.union_train()   # -> Split(images uint8 memmap, labels float32)

Importers (`import_dataset`) read the AIOZ release layout, raw Udacity CSVs and DroNet
folders. See cache.py for the on-disk layout and scenes.py for the generator's model.
"""

from fedcdl.learn.data.cache import (NETWORK_SILOS, CacheBuilder, DataError, Dataset, Split, open_dataset,
                             silos_for_network)
from fedcdl.learn.data.synth import SYNTH_PRESETS, synthesize, synthesize_preset

__all__ = [
    "NETWORK_SILOS", "CacheBuilder", "DataError", "Dataset", "Split", "open_dataset", "silos_for_network",
    "SYNTH_PRESETS", "synthesize", "synthesize_preset", "import_dataset",
]


def __getattr__(name: str):
    if name == "import_dataset":  # lazily: keeps `import fedcdl.learn.data` light
        from fedcdl.learn.data.loaders import import_dataset
        return import_dataset
    raise AttributeError(f"module 'fedcdl.learn.data' has no attribute {name!r}")
