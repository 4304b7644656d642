"""Where a silo's round goes: the parts of its cycle, from its records (docs/CYCLE_TIME.md).

Each silo's row of round k (records/silo-<i>.jsonl) holds, in seconds on the silo's own
clock, what the round spent: ``t_train`` (its u local steps), ``t_encode`` + ``t_publish``
(serialising, signing and handing its weights to the bus), ``t_wait`` (gathering the round's
messages), ``t_transfer`` (the part of that wait while the message it waited for longest was in
flight: from the sender's send stamp to its verified arrival), ``t_mix`` (mixing, or loading
the global model in SFL) and ``t_queue`` (waiting for a compute slot). ``end_ns`` is the wall
clock when the row was written, so consecutive rows of one silo give its own cycle; what the
parts do not cover (records, metrics, checkpoints) is ``other``.

Rows written before ``t_transfer`` existed have none: their transfer is counted in waiting,
and the summary says so (``transfer_measured``).
"""

from __future__ import annotations

from typing import Any

import numpy as np

# part -> what it is; the order they happen in a round, the order of the plot's stack
PARTS: dict[str, str] = {
    "compute": "the silo's u local steps (t_train)",
    "encode_publish": "serialising, signing and publishing its weights (t_encode + t_publish)",
    "transfer_receive": "the awaited message in flight: the sender's send stamp to its verified arrival here, "
                        "at most the wait (t_transfer)",
    "waiting": "the rest of the wait: for peers (or the server) to finish their round, and for a compute slot "
               "(t_wait - t_transfer + t_queue)",
    "mixing": "mixing the received backbones (DFL) or loading the global model (SFL) (t_mix)",
    "other": "what none of the above covers: records, metrics, checkpoints (silo cycle - the parts)",
}
SUMMARY_KEYS = frozenset({f"{part}_ms" for part in PARTS} | {"silo_cycle_ms", "communication_ms", "flight_ms"})
"""The keys of a summary's ``cycle_time_breakdown_ms`` that hold ms (``communication_ms``: older summaries' name)."""
LABELS = {"compute": "compute", "encode_publish": "encode + publish", "transfer_receive": "transfer + receive",
          "waiting": "waiting", "mixing": "mixing", "other": "other"}


def row_parts(row: dict[str, Any]) -> dict[str, float]:
    """One silo-round's parts in ms (all but ``other``, which needs the previous row)."""
    def s(key: str) -> float:
        value = row.get(key, 0.0)
        return float(value) if isinstance(value, (int, float)) and np.isfinite(value) else 0.0

    transfer = min(max(s("t_transfer"), 0.0), s("t_wait"))
    return {"compute": 1e3 * s("t_train"), "encode_publish": 1e3 * (s("t_encode") + s("t_publish")),
            "transfer_receive": 1e3 * transfer, "waiting": 1e3 * (s("t_wait") - transfer + s("t_queue")),
            "mixing": 1e3 * s("t_mix")}


def silo_cycles(rows: list[dict[str, Any]]) -> list[tuple[dict[str, Any], float | None]]:
    """Each row of one silo with its cycle in ms: its ``end_ns`` minus the row of the round
    before's (the silo's own clock); None for its first row or after a skipped round."""
    out = []
    previous: dict[str, Any] | None = None
    for row in sorted(rows, key=lambda r: int(r.get("round", -1))):
        cycle = None
        if previous is not None and int(row.get("round", -1)) == int(previous.get("round", -1)) + 1 \
                and row.get("end_ns") and previous.get("end_ns"):
            cycle = (int(row["end_ns"]) - int(previous["end_ns"])) / 1e6
        out.append((row, cycle))
        previous = row
    return out


def per_round(silo_rows: dict[int, list[dict[str, Any]]]) -> dict[int, dict[str, float]]:
    """Round -> each part's mean over the silos that recorded it (ms), ``other`` and
    ``silo_cycle`` over those whose cycle is known."""
    parts: dict[int, list[dict[str, float]]] = {}
    for rows in silo_rows.values():
        for row, cycle in silo_cycles(rows):
            values = row_parts(row)
            if cycle is not None:
                values["silo_cycle"] = cycle
                values["other"] = cycle - sum(values[p] for p in PARTS if p != "other")
            parts.setdefault(int(row["round"]), []).append(values)
    out = {}
    for round_k, rows in sorted(parts.items()):
        out[round_k] = {key: float(np.mean([r[key] for r in rows if key in r]))
                        for key in (*PARTS, "silo_cycle") if any(key in r for r in rows)}
    return out


def cycle_breakdown(silo_rows: dict[int, list[dict[str, Any]]]) -> dict[str, Any]:
    """Mean ms a silo-round spent in each part (``compute_ms``, ``encode_publish_ms``,
    ``transfer_receive_ms``, ``waiting_ms``, ``mixing_ms``, ``other_ms``) and the mean silo cycle
    they add up to (``silo_cycle_ms``), over the silo-rounds whose cycle is known (over every row
    when none is: a one-round run; then other and the cycle are None). ``communication_ms`` is
    encode + publish, under the name older summaries gave it; ``flight_ms`` the mean arrival
    minus send of every message received."""
    rows = [(row, cycle) for rows in silo_rows.values() for row, cycle in silo_cycles(rows)]
    timed = [(row, cycle) for row, cycle in rows if cycle is not None] or rows
    out: dict[str, Any] = {f"{part}_ms": None for part in PARTS}
    out.update(silo_cycle_ms=None, communication_ms=None, flight_ms=None, transfer_measured=False, silo_rounds=0)
    if not timed:
        return out
    values = [row_parts(row) for row, _ in timed]
    for part in PARTS:
        if part != "other":
            out[f"{part}_ms"] = float(np.mean([v[part] for v in values]))
    cycles = [cycle for _, cycle in timed if cycle is not None]
    if cycles:
        out["silo_cycle_ms"] = float(np.mean(cycles))
        out["other_ms"] = out["silo_cycle_ms"] - sum(out[f"{p}_ms"] for p in PARTS if p != "other")
    out["communication_ms"] = out["encode_publish_ms"]
    flights = [float(row["t_flight"]) * 1e3 for row, _ in rows
               if isinstance(row.get("t_flight"), (int, float)) and np.isfinite(row["t_flight"])]
    out["flight_ms"] = float(np.mean(flights)) if flights else None
    out["transfer_measured"] = any("t_transfer" in row for row, _ in rows)
    out["silo_rounds"] = len(timed)
    return out


def clock_note(config: Any) -> str:
    """Which clocks the breakdown's transfer is measured on, for the reader of a run."""
    bus = config.bus
    loopback = bus.host in ("127.0.0.1", "localhost", "::1")
    if config.mode == "cll":
        return "one process"
    if bus.kind == "memory":
        return "one clock: every silo in one process"
    if bus.zenoh_mode == "peer" and loopback:
        return "one clock: every process on this host"
    return ("each silo's own clock; transfer is arrival here minus the sender's send stamp, so across hosts "
            "it includes the offset between their clocks")
