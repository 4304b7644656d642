"""The torch-free catalog the launcher checks runs against says what the registries hold."""

from __future__ import annotations

import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fedcdl.runtime.settings import ConfigError, RunConfig
from fedcdl.learn import catalog
from fedcdl.learn.method import methods, with_table

ROOT = Path(__file__).resolve().parents[2]


def test_the_catalog_names_what_the_registries_implement():
    from fedcdl.learn.compression import UPDATE_CODECS
    from fedcdl.learn.models import MODELS

    assert set(catalog.MODELS) == set(MODELS)
    assert set(catalog.UPDATE_CODECS) == set(UPDATE_CODECS)
    assert set(catalog.MODELS_WITH_FEATURES) == {name for name, cls in MODELS.items()
                                                 if hasattr(cls, "forward_with_representation")}
    for name, method in methods().items():
        assert method.objective.name == name
        assert (method.objective.server_rule is not None) <= (method.modes == ("sfl",)), name


def test_docs_methods_table_is_generated_from_the_registry():
    text = (ROOT / "docs" / "METHODS.md").read_text(encoding="utf-8")
    assert with_table(text) == text, "regenerate it: python -m fedcdl.learn.method docs/METHODS.md"
    for name in methods():
        assert f"| `{name}` |" in text


def test_a_launch_checks_its_methods_without_importing_torch(gaia_tiny):
    """`fedcdl run`'s own process: settings resolved and checked, torch never imported
    (it would cost the launcher ~2.7 s of start-up and ~190 MB; the silos import it)."""
    code = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(ROOT)!r})
        from fedcdl.launch.runner import resolve
        from fedcdl.runtime.settings import RunConfig
        resolve(RunConfig(algo="moon", mode="sfl", data={str(gaia_tiny)!r}, topology="gaia"), run_id="x")
        print("torch" in sys.modules)
    """)
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


@pytest.mark.parametrize("settings, message", [
    ({"run": {"algo": "nope"}}, "algo: 'nope' is not one of"),
    ({"run": {"model": "resnet50"}}, "model: 'resnet50' is not one of"),
    ({"run": {"algo": "moon", "model": "mobilenet_v2"}}, "algo = 'moon' needs the features before the head"),
    ({"run": {"algo": "cdl", "model": "vgg16"}, "train": {"cdl_on": "projection"}}, "[method.cdl] on = 'projection'"),
    ({"run": {"algo": "cdl", "model": "vgg16"}, "method": {"cdl": {"on": "projection"}}}, "[method.cdl] on = 'projection'"),
    ({"method": {"nope": {"x": 1}}}, "[method.nope]: no such method"),
    ({"method": {"cdl": {"x": 1}}}, "[method.cdl] x: unknown key"),
    ({"method": {"cdl": {"beta": "high"}}}, "[method.cdl] beta: expected float"),
    ({"run": {"algo": "scaffold", "mode": "dfl"}}, "'scaffold' runs in mode sfl, not dfl"),
    ({"run": {"algo": "tracking", "mode": "sfl"}}, "'tracking' runs in mode dfl, not sfl"),
    ({"run": {"algo": "scaffold", "mode": "sfl"}, "train": {"codec": "stc"}}, "would ternarise scaffold's control"),
    ({"run": {"mode": "dfl"}, "train": {"codec": "stc"}}, "use mode sfl, not dfl"),
    ({"run": {"mode": "sfl"}, "train": {"codec": "stc", "aggregator": "median"}}, "needs whole updates"),
])
def test_each_refusal_names_the_setting(settings, message):
    with pytest.raises(ConfigError, match=re.escape(message)):
        catalog.check_methods(RunConfig.from_dict(settings))


def test_what_every_method_needs_holds_for_a_run_that_has_it():
    for name, method in methods().items():
        catalog.check_methods(RunConfig(algo=name, mode=method.modes[-1], model="dronet"))
