"""The cycle-time breakdown: each part from the records, the parts adding up to the silo's own
cycle, old records still read, and a real message's transfer measured on one clock."""

from __future__ import annotations

import time

import numpy as np
import pytest

from fedcdl.proto import keys
from fedcdl.proto.channel import Channel
from fedcdl.proto.memory_bus import MemoryHub
from fedcdl.runtime.cycle import PARTS, SUMMARY_KEYS, cycle_breakdown, per_round, row_parts
from wire_support import SECRET

RUN = "cycle"


def _row(round_k: int, end_ms: float, **times: float) -> dict:
    base = {"t_train": 0.0, "t_encode": 0.0, "t_publish": 0.0, "t_wait": 0.0, "t_mix": 0.0, "t_queue": 0.0,
            "t_transfer": 0.0}
    return {"round": round_k, "end_ns": int(end_ms * 1e6), **base, **times}


def test_the_parts_of_a_row():
    parts = row_parts(_row(0, 0, t_train=0.5, t_encode=0.01, t_publish=0.02, t_wait=0.3, t_transfer=0.1,
                           t_mix=0.05, t_queue=0.2))
    assert parts == pytest.approx({"compute": 500.0, "encode_publish": 30.0, "transfer_receive": 100.0,
                                   "waiting": 400.0, "mixing": 50.0})


def test_transfer_is_never_more_than_the_wait():
    assert row_parts(_row(0, 0, t_wait=0.1, t_transfer=0.4))["transfer_receive"] == pytest.approx(100.0)
    assert row_parts(_row(0, 0, t_wait=0.1, t_transfer=0.4))["waiting"] == pytest.approx(0.0)


def test_the_parts_add_up_to_the_silos_own_cycle():
    rows = {0: [_row(0, 1000.0, t_train=0.4), _row(1, 2000.0, t_train=0.5, t_wait=0.3, t_transfer=0.1, t_mix=0.1),
                _row(2, 3200.0, t_train=0.6, t_wait=0.4, t_transfer=0.2, t_mix=0.1)],
            1: [_row(0, 1100.0, t_train=0.3), _row(1, 2100.0, t_train=0.7, t_wait=0.2, t_transfer=0.05)]}
    summary = cycle_breakdown(rows)
    assert SUMMARY_KEYS <= set(summary) and summary["transfer_measured"] and summary["silo_rounds"] == 3
    assert summary["silo_cycle_ms"] == pytest.approx(np.mean([1000.0, 1200.0, 1000.0]))
    total = sum(summary[f"{part}_ms"] for part in PARTS)
    assert total == pytest.approx(summary["silo_cycle_ms"])
    assert summary["compute_ms"] == pytest.approx(np.mean([500.0, 600.0, 700.0]))
    assert summary["transfer_receive_ms"] == pytest.approx(np.mean([100.0, 200.0, 50.0]))
    assert summary["communication_ms"] == summary["encode_publish_ms"]
    rounds = per_round(rows)
    assert set(rounds) == {0, 1, 2} and "other" not in rounds[0]
    assert sum(rounds[2][part] for part in PARTS) == pytest.approx(rounds[2]["silo_cycle"])


def test_records_from_before_transfer_times_read_as_waiting():
    old = {0: [{"round": 0, "t_train": 0.2, "t_wait": 0.3, "end_ns": 10**9},
               {"round": 1, "t_train": 0.2, "t_wait": 0.3, "end_ns": 2 * 10**9}]}
    summary = cycle_breakdown(old)
    assert not summary["transfer_measured"] and summary["transfer_receive_ms"] == 0.0
    assert summary["waiting_ms"] == pytest.approx(300.0) and summary["other_ms"] == pytest.approx(500.0)


def test_a_one_round_run_has_parts_but_no_cycle():
    summary = cycle_breakdown({0: [_row(0, 5.0, t_train=0.1)]})
    assert summary["compute_ms"] == pytest.approx(100.0) and summary["silo_cycle_ms"] is None
    assert summary["other_ms"] is None


def test_a_gather_measures_arrival_minus_send_on_one_clock():
    """A message stamped 80 ms before it was published: its flight is at least that, and the
    part of the wait that is transfer is at most the wait."""
    hub = MemoryHub()
    sender = Channel(hub.endpoint(), SECRET, RUN, "silo-1")
    receiver = Channel(hub.endpoint(), SECRET, RUN, "silo-0")
    box = receiver.inbox(keys.weights(RUN, "silo-1"), "weights", expected_shapes={"w": ("float32", (2,))})
    sent_ns = time.time_ns() - 80_000_000
    sender.send(keys.weights(RUN, "silo-1"), "weights", 0, {"w": np.zeros(2, np.float32)}, clock_ns=sent_ns)
    gathered = receiver.gather(box, 0, {"silo-1"}, 5.0)
    assert set(gathered.messages) == {"silo-1"}
    assert 0.08 <= gathered.t_flight < 60.0
    assert 0.0 <= gathered.t_transfer <= gathered.t_wait
    nothing = receiver.gather(box, 1, {"silo-1"}, 0.05)
    assert nothing.t_transfer == 0.0 and np.isnan(nothing.t_flight)


def test_the_cycle_plot_shows_every_part(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from fedcdl.runtime.cycle import LABELS
    from fedcdl.runtime.report import plot_cycle_time

    drawn = []

    class Keep:  # pyplot, but the figure stays open for the test to read
        def subplots(self, **kwargs):
            fig, ax = plt.subplots(**kwargs)
            drawn.append(ax)
            return fig, ax

        def close(self, fig):
            pass

    rows = {0: [_row(0, 1000.0, t_train=0.4), _row(1, 2000.0, t_train=0.5, t_encode=0.01, t_publish=0.01,
                                                      t_wait=0.3, t_transfer=0.1, t_mix=0.05)]}
    path = plot_cycle_time(Keep(), tmp_path / "cycle_time.png", [(1, 1000.0)], rows, {}, "DFL plain")
    assert path.is_file() and path.stat().st_size > 1000
    labels = drawn[0].get_legend_handles_labels()[1]
    assert set(LABELS.values()) <= set(labels), labels
    plt.close("all")
