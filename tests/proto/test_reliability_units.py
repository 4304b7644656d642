"""Insiders and clocks, at the level no process is needed: short secrets, far-future frames,
WAN holds against a lying sender clock, the grace a dead peer costs, the control stream."""

from __future__ import annotations

import numpy as np
import pytest

from fedcdl.proto import keys
from fedcdl.proto.channel import WAN_HOLD_TOLERANCE_S, Channel, EmulatedWan
from fedcdl.proto.control import Roster, listen, send_roster, send_status
from fedcdl.proto.inbox import DEAD_GRACE_S, Inbox
from fedcdl.proto.liveness import Liveness
from fedcdl.proto.memory_bus import MemoryHub
from fedcdl.proto.wire import Message, encode, peek_header
from wire_support import SECRET

RUN = "rel"


@pytest.mark.parametrize("secret", [b"", b"x", b"y" * 31])
def test_short_secrets_are_refused_everywhere_a_run_uses_one(secret, tmp_path):
    from fedcdl.runtime.rundir import RunDir

    with pytest.raises(ValueError, match="at least 32 bytes"):
        Inbox(secret, RUN, "weights")
    with pytest.raises(ValueError, match="at least 32 bytes"):
        Channel(MemoryHub().endpoint(), secret, RUN, "silo-0")
    layout = RunDir(tmp_path).create()
    layout.secret.write_text(secret.hex())
    layout.secret.chmod(0o600)
    with pytest.raises(ValueError, match=f"{layout.secret}: a run secret must be at least 32 bytes"):
        layout.read_secret()
    assert len(RunDir(tmp_path / "new").create().write_secret()) >= 32


def _frame(round_k: int, sender: str = "silo-1", kind: str = "weights", clock_ns: int = 1) -> bytes:
    return encode(Message(kind, RUN, round_k, sender, clock_ns, 1, {"w": np.zeros(2, np.float32)}), SECRET)


def test_a_signed_frame_beyond_the_horizon_moves_no_state():
    box = Inbox(SECRET, RUN, "weights", expected_shapes={"w": ("float32", (2,))}, window_rounds=2,
                horizon_rounds=10)
    box.on_message(keys.weights(RUN, "silo-1"), _frame(2**63 - 1))
    box.on_message(keys.weights(RUN, "silo-1"), _frame(11))
    assert box.rejected["future_round"] == 2
    assert box.newest == {} and box.newest_round() == -1 and box.buffered_bytes == 0
    # within the horizon but past the window: it says how far the sender got, unbuffered
    box.on_message(keys.weights(RUN, "silo-1"), _frame(7))
    assert box.newest == {"silo-1": 7} and box.messages(7) == {}
    box.on_message(keys.weights(RUN, "silo-1"), _frame(1))
    assert set(box.messages(1)) == {"silo-1"}


def _message(clock_ns: int, sender: str = "silo-1") -> Message:
    return Message("weights", RUN, 0, sender, clock_ns, 1, {})


def test_a_wan_hold_is_capped_whatever_the_sender_clock_says():
    import time

    slept = []
    wan = EmulatedWan(transit_ms=lambda sender: 40.0)
    channel = Channel(MemoryHub().endpoint(), SECRET, RUN, "silo-0", wan=wan, sleep=slept.append)
    assert channel.hold_wan([_message(2**62)]) == pytest.approx(0.040 + WAN_HOLD_TOLERANCE_S)
    now_ns = time.time_ns()
    held = channel.hold_wan([_message(now_ns)])  # sent just now: the link's 40 ms, a little less
    assert 0.0 < held <= 0.040
    assert channel.hold_wan([_message(now_ns - 10**9)]) == 0.0  # sent a second ago: already arrived
    assert slept == [pytest.approx(0.540), held]
    extra = EmulatedWan(transit_ms=lambda sender: 40.0, extra_latency_ms=5000.0)
    assert extra.delay_s("silo-1") == pytest.approx(5.04)


def test_emulated_loss_is_seeded_and_near_its_rate():
    wan = EmulatedWan(transit_ms=lambda sender: 0.0, loss=0.5, seed=3)
    draws = [wan.lost("silo-0", "silo-1", k) for k in range(2000)]
    assert draws == [wan.lost("silo-0", "silo-1", k) for k in range(2000)]
    assert 0.45 < np.mean(draws) < 0.55
    assert draws != [EmulatedWan(transit_ms=lambda s: 0.0, loss=0.5, seed=4).lost("silo-0", "silo-1", k)
                     for k in range(2000)]


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_a_dead_peer_costs_its_grace_once():
    """Gone for less than the grace: still waited for (its last message may be in flight);
    after that, never again: the gather does not wait for it at all."""
    hub = MemoryHub()
    bus, peer = hub.endpoint(), hub.endpoint()
    clock = FakeClock()
    liveness = Liveness(bus, RUN, 3, clock=clock)
    peer.declare_alive(keys.alive(RUN, "silo", "1"))
    assert "silo-1" in liveness() and liveness.settled_dead() == set()
    peer.close()
    liveness()
    assert "silo-1" in liveness.dead() and liveness.settled_dead() == set()
    clock.now += DEAD_GRACE_S
    assert liveness.settled_dead() == {"silo-1"}
    channel = Channel(bus, SECRET, RUN, "silo-0")
    box = channel.inbox(keys.weights(RUN, "silo-1"), "weights", expected_shapes={"w": ("float32", (2,))})
    waited = []
    box.wait = lambda round_k, senders, deadline_s, alive=None: waited.append(set(senders)) or {}
    channel.gather(box, 0, {"silo-1", "silo-2"}, 30.0, alive=liveness)
    assert waited == [{"silo-2"}]
    liveness.declare_out({"silo-2"}, "diverged")
    channel.gather(box, 1, {"silo-1", "silo-2"}, 30.0, alive=liveness)
    assert waited[-1] == set() and liveness.out == {"silo-2": "diverged"}



class _StaleView:
    """A bus whose token view missed a going-away event until it is re-read (as Zenoh's can
    under load)."""

    def __init__(self, inner) -> None:
        self.inner, self.view, self.refreshes = inner, None, 0

    def alive(self, key_expr: str) -> set[str]:
        if self.view is None:
            self.view = self.inner.alive(key_expr)
        return set(self.view)

    def refresh_alive(self, key_expr: str, timeout_s: float = 1.0) -> None:
        self.refreshes += 1
        self.view = self.inner.alive(key_expr)

    def token_arrivals(self, token_key: str) -> int:
        return self.inner.token_arrivals(token_key)


def test_a_lost_going_away_event_costs_a_lease_not_the_deadline():
    hub = MemoryHub()
    peer = hub.endpoint()
    peer.declare_alive(keys.alive(RUN, "silo", "1"))
    stale, clock = _StaleView(hub.endpoint()), FakeClock()
    liveness = Liveness(stale, RUN, 2, clock=clock, refresh_after_s=3.0)
    assert "silo-1" in liveness()
    peer.close()  # gone; the view does not know
    poll = liveness.polled()
    clock.now += 2.9
    assert "silo-1" in poll() and stale.refreshes == 0  # within a lease the view is trusted
    clock.now += 0.1
    assert "silo-1" not in poll() and stale.refreshes == 1 and "silo-1" in liveness.dead()
    clock.now += 1.0
    poll()
    assert stale.refreshes == 1  # then once a lease, not at every poll

def test_roster_and_status_travel_signed_on_the_control_stream():
    hub = MemoryHub()
    coordinator = Channel(hub.endpoint(), SECRET, RUN, keys.COORDINATOR)
    silo = Channel(hub.endpoint(), SECRET, RUN, "silo-2")
    rosters, statuses = [], []
    listen(silo, 10, rosters.append, lambda *args: statuses.append(args))
    send_roster(coordinator, Roster(frozenset({"silo-4"}), abort=False))
    send_status(silo, "diverged", 3)
    forged = Channel(hub.endpoint(), b"z" * 32, RUN, keys.COORDINATOR)  # another key: not the run's
    send_roster(forged, Roster(frozenset({"silo-2"}), abort=True, reason="forged"))
    impostor = Channel(hub.endpoint(), SECRET, RUN, "silo-5")  # a silo cannot send a roster
    impostor.send(keys.ctl(RUN, "roster"), "ctl", 0, {}, meta={"topic": "roster", "absent": ["silo-2"], "abort": True})
    assert rosters == [Roster(frozenset({"silo-4"}), abort=False, reason="")]
    assert statuses == [("silo-2", "diverged", 3)]
    with pytest.raises(ValueError, match="unknown silo state"):
        send_status(silo, "tired", 1)


def test_the_coordinators_closed_word_reaches_the_silos_and_nobody_else_can_send_it():
    from fedcdl.proto.control import closed_key, send_closed

    hub = MemoryHub()
    coordinator = Channel(hub.endpoint(), SECRET, RUN, keys.COORDINATOR)
    silo = Channel(hub.endpoint(), SECRET, RUN, "silo-2")
    closed = []
    listen(silo, 10, lambda roster: None, lambda *args: None, closed.append)
    impostor = Channel(hub.endpoint(), SECRET, RUN, "silo-5")
    impostor.send(closed_key(RUN), "ctl", 9, {}, meta={"topic": "closed"})
    assert closed == []
    send_closed(coordinator, 9)
    coordinator.republish([closed_key(RUN)])  # re-sent while silos linger: harmless
    assert closed == [9, 9]


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o620, 0o602, 0o660, 0o644, 0o666, 0o610, 0o601])
def test_a_group_or_world_accessible_secret_is_refused(mode, tmp_path):
    from fedcdl.runtime.rundir import RunDir

    layout = RunDir(tmp_path).create()
    key = layout.write_secret()
    assert layout.read_secret() == key  # 0600, as written
    layout.secret.chmod(0o400)
    assert layout.read_secret() == key  # owner-only read is fine too
    layout.secret.chmod(mode)
    with pytest.raises(PermissionError, match="must not be readable by group or others"):
        layout.read_secret()


def test_a_token_never_seen_is_not_guessed_dead():
    """silo-2 never declared a token (not up yet, or the event was lost): it counts as alive
    however long we wait, and never as dead; silo-1's token came and went: dead."""
    hub = MemoryHub()
    bus, peer = hub.endpoint(), hub.endpoint()
    clock = FakeClock()
    liveness = Liveness(bus, RUN, 3, clock=clock)
    assert liveness() == {"silo-0", "silo-1", "silo-2"} and liveness.dead() == set()
    peer.declare_alive(keys.alive(RUN, "silo", "1"))
    assert {"silo-1", "silo-2"} <= liveness()
    peer.close()
    assert "silo-1" not in liveness()  # seen, then gone
    clock.now += 1000.0
    assert "silo-2" in liveness() and "silo-1" not in liveness()
    assert liveness.dead() == {"silo-1"} and liveness.settled_dead() == {"silo-1"}


def test_a_token_declared_again_between_two_looks_is_a_return():
    """A link that breaks and re-forms between two looks: the token is back before we saw it
    go, but what was published meanwhile is lost all the same, so it counts as returned (the
    DFL silo republishes to it). Its first sighting, and a look with no new declaration, are not."""
    hub = MemoryHub()
    bus, peer = hub.endpoint(), hub.endpoint()
    returns: list[set[str]] = []
    liveness = Liveness(bus, RUN, 3, on_return=returns.append, clock=FakeClock())
    peer.declare_alive(keys.alive(RUN, "silo", "1"))
    assert "silo-1" in liveness() and returns == []
    assert "silo-1" in liveness() and returns == []
    peer.close()
    again = hub.endpoint()
    again.declare_alive(keys.alive(RUN, "silo", "1"))  # gone and back, unseen
    assert "silo-1" in liveness() and returns == [{"silo-1"}]
    assert "silo-1" in liveness() and returns == [{"silo-1"}]  # once


def test_republish_sends_the_last_frames_of_each_key_oldest_first():
    """A DFL silo republishes its last two rounds: a link down across one of them loses nothing."""
    hub = MemoryHub()
    sender = Channel(hub.endpoint(), SECRET, RUN, "silo-1")
    receiver = Channel(hub.endpoint(), SECRET, RUN, "silo-2")
    key = keys.weights(RUN, "silo-1")
    got: list[int] = []
    for round_k in range(3):
        sender.send(key, "weights", round_k, {"w": np.full(2, round_k, np.float32)})
    hub.endpoint().subscribe(key, lambda _key, payload: got.append(peek_header(payload)["round"]))
    sender.republish()
    assert got == [2]
    sender.republish(frames=2)
    assert got == [2, 1, 2]
    inbox = receiver.inbox([key], "weights", window_rounds=3)
    sender.republish([key], frames=2)
    assert sorted(inbox.messages(1)) == ["silo-1"] and sorted(inbox.messages(2)) == ["silo-1"]
    with pytest.raises(ValueError, match="frames"):
        sender.republish(frames=3)


def test_a_name_held_only_under_another_secret_earns_no_benefit_of_the_doubt():
    """silo-2's name is held by a process with another secret (the run prepared twice): silo-2
    is not up, so it is not waited for (on a ring its neighbours would otherwise wait out every
    deadline, or each other at start-up); the real silo-2's signed token later is a return."""
    from fedcdl.proto.liveness import silo_token_view, token_key

    hub = MemoryHub()
    bus, impostor, real = hub.endpoint(), hub.endpoint(), hub.endpoint()
    returns: list[set[str]] = []
    liveness = Liveness(bus, RUN, 3, on_return=returns.append, clock=FakeClock(), secret=SECRET)
    impostor.declare_alive(token_key(b"another secret of 32 bytes......", RUN, "silo", "2"))
    assert silo_token_view(bus, RUN, SECRET) == ({}, {"silo-2"})
    assert liveness() == {"silo-0", "silo-1"} and liveness.dead() == {"silo-2"}
    real.declare_alive(token_key(SECRET, RUN, "silo", "2"))
    assert "silo-2" in liveness() and returns == [{"silo-2"}]
    assert silo_token_view(bus, RUN, SECRET)[1] == set()  # a signed token beside it: the name is its owner's
