"""[train] compile: torch.compile on the models' forward, the same step within float tolerance."""

import dataclasses

import numpy as np
import pytest

from fedcdl.runtime.settings import ConfigError, RunConfig, TrainConfig


def test_compile_is_a_boolean_setting():
    assert TrainConfig().compile is False
    with pytest.raises(ConfigError, match=r"\[train\] compile"):
        RunConfig(train=TrainConfig(compile="yes")).validate()
    assert RunConfig().with_overrides(**{"train.compile": True}).train.compile is True


def test_a_compiled_model_computes_what_the_eager_one_does_and_trains():
    """The same weights give the same predictions to float tolerance (inductor changes rounding;
    its dropout draws other masks, so training runs are not step-for-step equal); the state dict
    keeps its names (no ``_orig_mod.`` prefix), and a compiled learner steps."""
    from fedcdl.learn.evaluate import predict
    from fedcdl.learn.learner import ArraySplit, LocalLearner

    rng = np.random.default_rng(0)
    split = ArraySplit(rng.integers(0, 256, (32, 1, 32, 32), dtype=np.uint8),
                       rng.normal(0, 0.2, 32).astype(np.float32))
    base = RunConfig(run_id="c", mode="cll", algo="plain", silos=1, rounds=1, train=TrainConfig(batch_size=8))
    eager, compiled = (LocalLearner(dataclasses.replace(base, train=dataclasses.replace(base.train, compile=c)).validate(),
                                    split, 32) for c in (False, True))
    eager.train_round(0, steps=2)  # weights away from the zero head
    compiled.backbone.load_state_dict(eager.backbone.state_dict())
    assert list(compiled.backbone.state_dict()) == list(eager.backbone.state_dict())
    assert predict(compiled.backbone, split.images) == pytest.approx(predict(eager.backbone, split.images), abs=1e-5)
    before = {k: v.copy() for k, v in compiled.backbone_arrays().items()}
    compiled.train_round(1, steps=2)
    after = compiled.backbone_arrays()
    assert all(np.isfinite(v).all() for v in after.values())
    assert any(not np.array_equal(before[k], after[k]) for k in before)
