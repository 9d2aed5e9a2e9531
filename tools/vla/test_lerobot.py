#!/usr/bin/env python3
"""LeRobot datasets on the road to a policy, with small generated episodes:
1. `vla.to_lerobot` writes them with lerobot's own writer (in .venv-lerobot), as PNG images
   and as video; the result is a v3.0 dataset with the episodes, frames and task;
2. `vla.lerobot_episodes` reads them back in this venv: actions, joints, instruction and
   success exactly; PNG frames bit-equal; video frames each nearest its own step's frame;
3. `m2tok.data` cuts the same chunks from the dataset as from the HDF5 episodes, and
   `vla.train` on the dataset (every 4th frame) follows the same loss curve as on HDF5
   episodes storing every 4th frame;
4. bad input is refused naming the episode and key: an episode not framed at every step
   or with NaN actions (writer), a missing key, NaN in a column, frames of the wrong shape
   and an episode shorter than a chunk (reader).

usage: python -m vla.test_lerobot WORKDIR
"""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

from vla.episodes import EpisodeError, read_episode, read_source, write_episode
from vla.lerobot_episodes import expand_sources, read_lerobot_episode
from vla.make_tiny import make

ROOT = Path(__file__).resolve().parents[2]
LEROBOT_PY = ROOT / ".venv-lerobot" / "bin" / "python"
FRAME = (48, 64)
LENGTHS = (40, 33, 36, 44, 38)


def frame_at(t, phase):
    """A smooth frame that says which step it is: a bright square that moves with t (a video
    codec keeps it; noise it would not)."""
    img = np.zeros((*FRAME, 3), np.uint8)
    img[..., 0] = np.linspace(20, 200, FRAME[1], dtype=np.uint8)[None, :]
    img[..., 2] = int(60 + 40 * np.sin(phase))
    y, x = 8 + (t * 3) % 28, 4 + (t * 5) % 48
    img[y:y + 10, x:x + 10, 1] = 250
    return img


def episodes(out, every=1, nan=False):
    """The same five episodes, frames at every `every`-th step."""
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for e, steps in enumerate(LENGTHS):
        t = np.arange(steps)[:, None]
        phase = np.linspace(0, 2 * np.pi, 14, endpoint=False) + e
        action = (0.3 * np.sin(0.1 * t + phase)).astype(np.float32)
        qpos = np.roll(action, 1, axis=0)
        qpos[0] = action[0]
        if nan:
            action[steps // 2, 3] = np.nan
        keep = np.arange(0, steps, every)
        frames = np.stack([frame_at(int(s), e) for s in keep])
        p = out / f"ep_{e:02d}.hdf5"
        write_episode(p, action, qpos, frames, keep, f"pick up cube {e % 2}", success=e != 3, task="t", seed=e)
        paths.append(p)
    return paths


def to_lerobot(out, paths, images):
    return subprocess.run([str(LEROBOT_PY), "-m", "vla.to_lerobot", str(out), *map(str, paths),
                           "--frame", f"{FRAME[0]}x{FRAME[1]}", "--images", images],
                          capture_output=True, text=True, cwd=ROOT / "tools")


def refused(fn, *what):
    try:
        fn()
    except EpisodeError as e:
        msg = str(e)
        return all(w in msg for w in what), msg
    return False, "accepted"


def rewrite_data(root, edit):
    """Applies `edit(table) -> table` to the dataset's (one) data file."""
    import pyarrow.parquet as pq
    path = next((root / "data").glob("chunk-*/file-*.parquet"))
    pq.write_table(edit(pq.read_table(path)), path)


def main():
    work = Path(sys.argv[1])
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    passed, failed = 0, 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        passed, failed = passed + bool(ok), failed + (not ok)
        print(f"{'ok' if ok else 'FAILED'}: {name} {detail}")

    src = episodes(work / "every_step")
    sources = {}
    for images in ("png", "video"):
        out = work / f"lerobot_{images}"
        r = to_lerobot(out, src, images)
        if r.returncode:
            print(r.stdout[-2000:], r.stderr[-3000:])
        info = json.loads((out / "meta/info.json").read_text()) if r.returncode == 0 else {}
        check(f"lerobot's writer writes the {images} dataset",
              info.get("codebase_version") == "v3.0" and info.get("total_episodes") == len(LENGTHS)
              and info.get("total_frames") == sum(LENGTHS)
              and info["features"]["observation.images.top"]["dtype"] == ("image" if images == "png" else "video"),
              f"({info.get('codebase_version')}, {info.get('total_episodes')} episodes, {info.get('total_frames')} frames)")
        sources[images] = expand_sources([out])

    exact, frames_exact, nearest, err = True, True, True, []
    for images, refs in sources.items():
        for ref, path in zip(refs, src):
            h = read_episode(path, FRAME, 8)
            ep = read_source(ref, FRAME, 8, frames_every=3)
            exact &= (np.array_equal(ep.action, h.action) and np.array_equal(ep.qpos, h.qpos)
                      and ep.instruction == h.instruction and ep.success == h.success
                      and np.array_equal(ep.frame_steps, np.arange(0, len(h.action), 3)))
            want = h.frames[ep.frame_steps].astype(int)
            if images == "png":
                frames_exact &= np.array_equal(ep.frames, want.astype(np.uint8))
            else:
                got = ep.frames.astype(int)
                own = np.abs(got - want).mean(axis=(1, 2, 3))
                err.append(float(own.mean()))
                for shift in (-1, 1):
                    other = h.frames[np.clip(ep.frame_steps + shift, 0, len(h.frames) - 1)].astype(int)
                    moved = ep.frame_steps + shift != np.clip(ep.frame_steps + shift, 0, len(h.frames) - 1)
                    far = np.abs(got - other).mean(axis=(1, 2, 3))
                    nearest &= bool(np.all((own < far) | moved))
    check("reads actions, joints, instruction and success exactly", exact)
    check("PNG frames are bit-equal to the episodes'", frames_exact)
    check("each video frame is nearest its own step's frame", nearest and max(err) < 6.0,
          f"(mean abs error {np.mean(err):.2f} levels)")

    # m2tok.data: the same chunks from the dataset as from the HDF5 episodes.
    py = sys.executable
    chunks = {}
    for name, data in (("hdf5", [str(p) for p in src]), ("lerobot", [str(work / "lerobot_png")])):
        r = subprocess.run([py, "-m", "m2tok.data", str(work / f"chunks_{name}"), *data, "--k", "8", "--to-qpos",
                            "--val", "0.2"], capture_output=True, text=True)
        if r.returncode:
            print(r.stderr[-2000:])
        chunks[name] = [np.load(work / f"chunks_{name}" / f"{s}.npy") for s in ("train", "val")] if not r.returncode else None
    check("m2tok.data cuts the same chunks from the dataset", chunks["hdf5"] is not None and chunks["lerobot"] is not None
          and all(np.array_equal(a, b) for a, b in zip(chunks["hdf5"], chunks["lerobot"])))

    # vla.train: the dataset's every 4th frame = HDF5 episodes storing every 4th frame.
    init = make(work / "init", seed=1, byte_tokenizer=True)
    every4 = episodes(work / "every_4", every=4)
    common = ["--init", str(init), "--frame", f"{FRAME[0]}x{FRAME[1]}", "--batch", "8", "--lr", "2e-3", "--seed", "3",
              "--threads", "1", "--val", "0.2", "--val-every", "2", "--steps", "4", "--no-augment"]
    curves = {}
    for name, data in (("hdf5", [str(p) for p in every4]), ("lerobot", [str(work / "lerobot_png"), "--frames-every", "4"])):
        r = subprocess.run([py, "-m", "vla.train", "--out", str(work / f"train_{name}"), "--data", *data, *common],
                           capture_output=True, text=True)
        if r.returncode:
            print(r.stderr[-3000:])
        curves[name] = [json.loads(l) for l in open(work / f"train_{name}" / "log.jsonl")] if not r.returncode else None
    same = (curves["hdf5"] is not None and curves["lerobot"] is not None and len(curves["hdf5"]) == len(curves["lerobot"])
            and all(a["loss"] == b["loss"] and a.get("val_loss") == b.get("val_loss")
                    for a, b in zip(curves["hdf5"], curves["lerobot"])))
    check("vla.train on the dataset follows the HDF5 loss curve", same,
          f"({[round(e['loss'], 4) for e in curves['lerobot'] or []]})")

    # Bad input.
    r = to_lerobot(work / "bad_sparse", every4[:1], "png")
    check("writer refuses an episode without a frame at every step",
          r.returncode != 0 and "ep_00.hdf5" in r.stderr and "images/top" in r.stderr, f"({r.stderr.strip()[-160:]})")
    r = to_lerobot(work / "bad_nan", episodes(work / "nan", nan=True)[:1], "png")
    check("writer refuses NaN actions", r.returncode != 0 and "ep_00.hdf5" in r.stderr and "/action" in r.stderr,
          f"({r.stderr.strip()[-160:]})")
    import pyarrow as pa
    import pyarrow.compute as pc
    bad = work / "bad_missing"
    shutil.copytree(work / "lerobot_png", bad)
    rewrite_data(bad, lambda t: t.drop_columns(["action"]))
    ok, msg = refused(lambda: read_lerobot_episode(expand_sources([bad])[0], FRAME, 8), "episode_000000", "action")
    check("reader refuses a missing key", ok, f"({msg})")
    bad = work / "bad_nan_column"
    shutil.copytree(work / "lerobot_png", bad)

    def nan_at_row_5(t):
        rows = t.column("observation.state").to_pylist()
        rows[5][2] = float("nan")
        col = pa.array(rows, type=t.schema.field("observation.state").type)
        return t.set_column(t.column_names.index("observation.state"), "observation.state", col)
    rewrite_data(bad, nan_at_row_5)
    ok, msg = refused(lambda: read_lerobot_episode(expand_sources([bad])[0], FRAME, 8), "episode_000000",
                      "observation.state", "step 5")
    check("reader refuses NaN in a column", ok, f"({msg})")
    ok, msg = refused(lambda: read_lerobot_episode(sources["video"][1], (24, 32), 8), "episode_000001",
                      "observation.images.top", "[24, 32, 3]")
    check("reader refuses frames of the wrong shape", ok, f"({msg})")
    ok, msg = refused(lambda: read_lerobot_episode(sources["png"][2], FRAME, 64), "episode_000002",
                      "shorter than one chunk")
    check("reader refuses an episode shorter than a chunk", ok, f"({msg})")
    bad = work / "bad_order"
    shutil.copytree(work / "lerobot_png", bad)
    rewrite_data(bad, lambda t: t.set_column(t.column_names.index("frame_index"), "frame_index",
                                             pc.multiply(t.column("frame_index"), 2)))
    ok, msg = refused(lambda: read_lerobot_episode(expand_sources([bad])[0], FRAME, 8), "episode_000000", "frame_index")
    check("reader refuses rows out of order", ok, f"({msg})")

    print(f"test_lerobot: {passed} passed, {failed} failed")
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
