"""Shared activation arenas (runtime/arena.py) in real forked processes over real shared memory.

Each test runs a script in a fresh interpreter: it reserves the arenas as the fork server does,
forks the processes that use them and reports what they saw as JSON. The pytest process itself
never installs the allocator.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import pytest

from fedcdl.runtime import arena

PRELUDE = textwrap.dedent("""
    import json, os, sys, time
    import torch
    from fedcdl.runtime import arena

    def fork(body):
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:
            os.close(r)
            try:
                out = body()
            except BaseException as exc:
                out = {"error": repr(exc)}
            os.write(w, json.dumps(out).encode())
            os._exit(0)
        os.close(w)
        return pid, r

    def result(child):
        pid, r = child
        chunks = []
        while chunk := os.read(r, 1 << 16):
            chunks.append(chunk)
        os.waitpid(pid, 0)
        return json.loads(b"".join(chunks))
""")


def run_script(body: str, cache, tmp_path) -> dict:
    script = tmp_path / "script.py"
    script.write_text(PRELUDE + textwrap.dedent(body))
    env = {**os.environ, "FEDCDL_CACHE": str(cache)}
    done = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=240, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A cache folder of the module's own, with the library compiled into it once."""
    cache = tmp_path_factory.mktemp("arena-cache")
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("FEDCDL_CACHE", str(cache))
        library = arena.build()
    assert library.parent == cache / "native" and library.exists()
    return cache


def test_steps_in_an_arena_are_bit_identical_and_the_next_process_reuses_its_pages(built, tmp_path):
    got = run_script("""
        from fedcdl.learn.models import build_model
        from fedcdl.runtime.allocator import keep_freed_memory
        keep_freed_memory()
        torch.set_num_threads(1)

        def steps(use_arena):
            def body():
                if use_arena:
                    assert arena.install(2), arena.unavailable()
                torch.manual_seed(0)
                model = build_model("dronet", 64).to(memory_format=torch.channels_last)
                opt = torch.optim.Adam(model.parameters(), 1e-3)
                x = torch.rand(16, 1, 64, 64).contiguous(memory_format=torch.channels_last)
                y = torch.rand(16)
                for _ in range(3):
                    def step():
                        opt.zero_grad()
                        out = model(x)
                        out = out[0] if isinstance(out, tuple) else out
                        torch.nn.functional.mse_loss(out.reshape(-1), y).backward()
                        opt.step()
                    if use_arena:
                        with arena.scope(0) as spilled:
                            step()
                        assert not spilled()
                    else:
                        step()
                weights = torch.cat([p.detach().reshape(-1) for p in model.parameters()])
                held, carved = arena.usage(0)
                return {"weights": weights.tolist(), "carved": carved, "held_by_me": arena.usage(0, os.getpid())[0]}
            return result(fork(body))

        assert arena.reserve(2, 256 << 20), arena.unavailable()
        plain = steps(False)
        first = steps(True)
        second = steps(True)
        print(json.dumps({"plain": plain["weights"] == first["weights"] == second["weights"],
                          "carved": [first["carved"], second["carved"]],
                          "held": [first["held_by_me"], second["held_by_me"]]}))
    """, built, tmp_path)
    assert got["plain"], "steps in an arena changed the weights"
    first, second = got["carved"]
    assert first > 1 << 20  # the activations went into the arena
    assert second <= first * 1.1, got  # the second process reused the first one's blocks
    assert got["held"][0] > 0  # Adam's state, created in the first step, stays held (not reused)


def test_a_tensor_kept_past_the_scope_is_not_handed_to_the_next_holder(built, tmp_path):
    got = run_script("""
        assert arena.reserve(1, 64 << 20), arena.unavailable()
        go_r, go_w = os.pipe()

        def keeper():
            arena.install(1)
            with arena.scope(0):
                kept = torch.full((1 << 20,), 7.0)  # 4 MB, past the scope
            os.read(go_r, 1)  # the other process has filled the arena meanwhile
            return {"intact": bool((kept == 7.0).all())}

        def filler():
            arena.install(1)
            with arena.scope(0):
                for _ in range(8):
                    t = torch.zeros(1 << 20)
                    t.fill_(-1.0)
            return {"ok": True}

        k = fork(keeper)
        time.sleep(1.0)
        assert result(fork(filler))["ok"]
        os.write(go_w, b"x")
        print(json.dumps(result(k)))
    """, built, tmp_path)
    assert got == {"intact": True}


def test_blocks_of_a_dead_holder_are_freed_by_the_next_one_and_overflow_spills(built, tmp_path):
    got = run_script("""
        assert arena.reserve(1, 16 << 20), arena.unavailable()

        def dies_holding():
            arena.install(1)
            with arena.scope(0):
                kept = torch.ones(2 << 20)  # 8 MB
            os._exit(0)  # without freeing it

        pid, _ = fork(dies_holding)
        os.waitpid(pid, 0)
        before = arena.usage(0, pid)[0]

        def next_one():
            arena.install(1)
            with arena.scope(0) as spilled:
                freed = arena.usage(0, pid)[0]
                fits = torch.ones(2 << 20)
                big = torch.ones(8 << 20)  # 32 MB: more than the arena
                return {"freed": freed, "spilled": spilled(), "sum": float(big.sum() + fits.sum())}

        out = result(fork(next_one))
        out["before"] = before
        print(json.dumps(out))
    """, built, tmp_path)
    assert got["before"] >= 8 << 20  # the dead process's block was still held
    assert got["freed"] == 0  # ... until the next holder entered
    assert got["spilled"] is True and got["sum"] == float((8 << 20) + (2 << 20))


def test_no_compiler_says_so_in_one_line(tmp_path, monkeypatch):
    monkeypatch.setenv("FEDCDL_CACHE", str(tmp_path))
    monkeypatch.setenv("CXX", "no-such-compiler-here")
    with pytest.raises(arena.ArenaUnavailable, match="need a C.. compiler: 'no-such-compiler-here' is not on PATH"):
        arena.build()


def test_a_process_forked_by_a_holder_neither_frees_its_blocks_nor_takes_new_ones(built, tmp_path):
    got = run_script("""
        assert arena.reserve(1, 64 << 20), arena.unavailable()

        def holder():
            arena.install(1)
            with arena.scope(0):
                kept = [torch.full((1 << 20,), 3.0)]  # 4 MB in the arena
                me = os.getpid()

                def child():
                    fresh = torch.ones(1 << 20)  # inside the inherited scope, but not the holder
                    mine = arena.usage(0, os.getpid())[0]
                    kept.clear()  # the inherited tensor dies here, not in the holder
                    return {"child_took": mine, "fresh": float(fresh.sum())}

                seen = result(fork(child))
                return {**seen, "still_held": arena.usage(0, me)[0], "intact": bool((kept[0] == 3.0).all())}

        print(json.dumps(result(fork(holder))))
    """, built, tmp_path)
    assert got["child_took"] == 0, got
    assert got["still_held"] >= 4 << 20 and got["intact"], got
