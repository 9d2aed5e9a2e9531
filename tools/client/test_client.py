#!/usr/bin/env python3
"""The Python client against the running daemon (`m2tokd`) on the tiny demo model:

1. the ctypes mirrors match the Rust `#[repr(C)]` layouts field for field;
2. an observation sent from Python comes back as the chunk the Rust policy computes for
   the same frame, joints and instruction (`m2tok-policy step` on the same inputs);
3. NaN joints give an error chunk and serving goes on;
4. a client process that dies holding a loaned sample does not stop the daemon serving
   others;
5. IPC overhead per message (observation in + chunk out, p50/p99) against the step's
   compute time; the daemon stops cleanly on SIGINT.

usage: python -m client.test_client BIN_DIR WORKDIR
"""
import ctypes
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import client.m2tok_client as mc
from client.m2tok_client import (ChunkMsg, Client, DaemonAbsent, Header, HealthMsg, ObservationMsg, OwnerTaken,
                                 connect)


def check_layout(bin_dir):
    lines = [json.loads(x) for x in subprocess.run([str(bin_dir / "m2tok-layout")], capture_output=True, text=True,
                                                    check=True).stdout.splitlines()]
    rows = [r for r in lines if "field" in r]
    consts = [r for r in lines if "const" in r]
    types = {"ObservationMsg": ObservationMsg, "ChunkMsg": ChunkMsg, "HealthMsg": HealthMsg, "Header": Header}
    # Every field on both sides: none missing from the Rust list, none extra in the mirror.
    rust_fields = {r["field"] for r in rows if "." in r["field"]}
    py_fields = {f"{t}.{f[0]}" for t, c in types.items() if t != "Header" for f in c._fields_}
    assert rust_fields == py_fields, f"fields differ: Rust only {rust_fields - py_fields}, Python only {py_fields - rust_fields}"
    assert len(rust_fields) >= 30, f"only {len(rust_fields)} fields listed"
    n = 0
    for r in rows:
        name = r["field"]
        if name == "version":
            assert r["offset"] == mc.LAYOUT_VERSION, f"layout version {r['offset']} vs {mc.LAYOUT_VERSION}"
            continue
        if "." not in name:
            assert ctypes.sizeof(types[name]) == r["size"], f"{name}: size {ctypes.sizeof(types[name])} vs {r['size']}"
        else:
            t, f = name.split(".")
            field = getattr(types[t], f)
            assert (field.offset, field.size) == (r["offset"], r["size"]), f"{name}: {field.offset}/{field.size} vs {r}"
        n += 1
    for c in consts:
        group, key = c["const"].split(".")
        got = mc.daemon_timeout_ns(int(key)) if group == "DAEMON_TIMEOUT_NS" else getattr(mc, group)[key]
        assert got == c["value"], f"{c['const']}: Python {got} vs Rust {c['value']}"
    assert len(consts) >= 24, f"only {len(consts)} constants"
    print(f"layout: {n} fields and sizes and {len(consts)} protocol constants equal to the Rust side")


DEAD_CLIENT = """
import os, sys
sys.path.insert(0, {tools!r})
from client.m2tok_client import Client
from client.m2tok_client import connect
c = connect({prefix!r}, timeout=10)
s = c.obs_pub.loan_uninit()   # holds a sample, never sends it
os._exit(7)                   # a distinct code: not any Python exception's 1
"""


def main():
    bin_dir, work = Path(sys.argv[1]).resolve(), Path(sys.argv[2]).resolve()
    work.mkdir(parents=True, exist_ok=True)
    check_layout(bin_dir)

    fx = work / "fx"
    subprocess.run([str(bin_dir / "m2tok-model"), "fixtures", str(fx), "3"], check=True, stdout=subprocess.DEVNULL)
    model = work / "vla.gguf"
    subprocess.run([str(bin_dir / "m2tok-model"), "convert", "--m2tok", str(fx / "m2tok.safetensors"), "--lm",
                    str(fx / "lm"), "--vision", str(fx / "vision"), "--projectors", str(fx / "projectors.safetensors"),
                    "--tokenizer", str(fx / "tokenizer.json"), "--out", str(model), "--type", "all=f32"],
                   check=True, stdout=subprocess.DEVNULL)
    prefix = f"m2tok-pytest-{os.getpid()}"
    cfg = work / "m2tokd.json"
    cfg.write_text(json.dumps({"model": str(model), "prefix": prefix, "frame_width": 64, "frame_height": 48,
                               "threads": 1, "amx": False, "control_hz": 50, "deadline_ms": 10000,
                               "stale_ms": 10000}))
    try:
        Client(prefix)
        raise AssertionError("connected before the daemon started")
    except DaemonAbsent as e:
        print(f"no daemon yet: {e}".split("(")[0])
    daemon = subprocess.Popen([str(bin_dir / "m2tokd"), str(cfg)], stderr=subprocess.PIPE, text=True)
    try:
        client = connect(prefix)
        rng = np.random.default_rng(0)
        frame = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
        qpos = rng.uniform(-1, 1, 14).astype(np.float32)
        text = "pick up the cube"
        seq = client.send_observation(frame, qpos, text)
        c = client.wait_chunk(seq, timeout=30)
        assert c.error == 0, f"error chunk {c.error}"
        got = c.chunk()
        assert c.steps == 8 and got.shape == (8, 14), (c.steps, got.shape)

        # The same observation through the Rust policy CLI.
        ids = json.loads(subprocess.run([str(bin_dir / "m2tok-text"), str(model)], input=text + "\n",
                                        capture_output=True, text=True, check=True).stdout)
        inp = work / "in"
        inp.mkdir(exist_ok=True)
        np.save(inp / "frame.npy", frame)
        np.save(inp / "qpos.npy", qpos)
        np.save(inp / "text.npy", np.array(ids, np.uint32))
        subprocess.run([str(bin_dir / "m2tok-policy"), "step", str(model), str(inp), str(work / "out"), "--threads", "1"],
                       check=True, stderr=subprocess.DEVNULL)
        want = np.load(work / "out" / "chunk.npy")
        assert np.array_equal(got, want), f"chunk differs: max {np.abs(got - want).max()}"
        print("python client: chunk equal to the Rust policy's on the same observation")

        bad = qpos.copy()
        bad[2] = np.nan
        seq = client.send_observation(frame, bad, text)
        assert client.wait_chunk(seq, timeout=30).error == 2
        seq = client.send_observation(frame, qpos, text)
        assert client.wait_chunk(seq, timeout=30).error == 0
        print("python client: NaN joints answered with an error chunk; serving goes on")

        # One robot, one owner: a second client is refused; a reader is not.
        try:
            Client(prefix)
            raise AssertionError("a second owner was let in")
        except OwnerTaken:
            pass
        reader = Client(prefix, owner=False)
        print("python client: a second owner refused with OwnerTaken; a reader connects")

        # The owner hands over to a client that dies holding a loaned sample; its slot and
        # shared memory are reclaimed, and the next owner is served.
        client = None
        tools = str(Path(__file__).resolve().parent.parent)
        dead = subprocess.run([sys.executable, "-c", DEAD_CLIENT.format(tools=tools, prefix=prefix)])
        assert dead.returncode == 7, f"the dying client exited {dead.returncode}"
        client = connect(prefix, timeout=10)
        seq = client.send_observation(frame, qpos, text)
        c = client.wait_chunk(seq, timeout=30)
        assert c.error == 0 and c.session == client.session and seq == 1, (c.error, c.session, seq)
        print("python client: a client that died holding a sample did not stop the daemon; its slot was reclaimed")
        time.sleep(0.1)  # health is written every control tick (20 ms)
        h = reader.health()
        assert h is not None and h.heartbeat > 0 and h.steps >= 3 and h.bad_inputs >= 1, \
            (h.heartbeat, h.steps, h.bad_inputs)
        assert h.state == mc.STATE["RUNNING"] or h.hold_reasons & mc.HOLD["NO_CHUNK"], (h.state, h.hold_reasons)
        print(f"python client: health read (heartbeat {h.heartbeat}, {h.steps} steps, {h.bad_inputs} refused)")

        # IPC overhead: observation publish → daemon receive, and chunk publish → our receive.
        ipc_in, ipc_out, compute = [], [], []
        for _ in range(100):
            seq = client.send_observation(frame, qpos, text)
            c = client.wait_chunk(seq, timeout=30)
            now = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
            ipc_in.append((c.received_ns - c.obs_capture_ns) / 1e3)
            ipc_out.append((now - c.published_ns) / 1e3)
            compute.append(c.stage_us[6])
        p = lambda v, q: float(np.percentile(v, q))
        print(f"IPC per message: observation in p50 {p(ipc_in, 50):.0f} µs / p99 {p(ipc_in, 99):.0f} µs; "
              f"chunk out p50 {p(ipc_out, 50):.0f} µs / p99 {p(ipc_out, 99):.0f} µs (Python woken by the chunk_ready event); "
              f"policy step p50 {p(compute, 50):.0f} µs")
    finally:
        daemon.send_signal(signal.SIGINT)
        try:
            _, err = daemon.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            daemon.kill()
            _, err = daemon.communicate()
    assert daemon.returncode == 0, f"daemon exit {daemon.returncode}: {err[-2000:]}"
    ready = [line for line in err.splitlines() if "ready in" in line or "control ticks" in line]
    print("\n".join(ready))
    assert any("control ticks" in line for line in ready), "no exit summary from the daemon"
    print("test_client: 1 passed, 0 failed")


if __name__ == "__main__":
    main()
