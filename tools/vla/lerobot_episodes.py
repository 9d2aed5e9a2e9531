"""LeRobot datasets (codebase v3.0, what `lerobot` 0.6 writes and the hub serves) read as the
trainers' episodes, in the main venv: parquet through pyarrow, video through PyAV, neither
lerobot nor its torch needed.

A dataset root holds `meta/info.json` (features, fps, path templates), `meta/episodes/…`
(per episode: length, which data and video file holds it, and where in the video),
`meta/tasks.parquet` and `data/…` (one row per step). The trainers take the features
LeRobot's ALOHA datasets use: `action` and `observation.state` ([14] float32) and a camera
`observation.images.top` (video or image). Every check names the dataset, the episode and
the key, as `vla.episodes` does for HDF5: a missing key, NaN, frames of another shape, rows
out of order or an episode shorter than a chunk refuse the whole dataset.
"""
import io
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from vla.episodes import Episode, EpisodeError

ACTION, STATE, IMAGE = "action", "observation.state", "observation.images.top"


@dataclass(frozen=True, order=True)
class LeRobotRef:
    """One episode of a LeRobot dataset: the dataset's root and the episode's index."""
    root: Path
    index: int

    @property
    def name(self):
        return f"{self.root.name}/episode_{self.index:06d}"

    def __str__(self):
        return f"{self.root}#episode={self.index}"


def is_lerobot(path):
    """True when `path` is a LeRobot dataset's root (it has meta/info.json)."""
    return (Path(path) / "meta" / "info.json").is_file()


def _parquet(path):
    import pyarrow.parquet as pq
    return pq.read_table(path)


@lru_cache(maxsize=8)
def _meta(root):
    """(info, {episode index: its row of meta/episodes}) of the dataset at `root`."""
    root = Path(root)
    info = json.loads((root / "meta" / "info.json").read_text())
    for key in ("features", "fps", "data_path"):
        if key not in info:
            raise EpisodeError(f"{root.name}: meta/info.json has no {key!r}")
    rows = {}
    files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise EpisodeError(f"{root.name}: no meta/episodes/chunk-*/file-*.parquet")
    for f in files:
        for row in _parquet(f).to_pylist():
            rows[int(row["episode_index"])] = row
    return info, rows


@lru_cache(maxsize=4)
def _data_file(path):
    t = _parquet(path)
    return {name: t.column(name) for name in t.column_names}


def episodes_of(root):
    """Every episode of the dataset at `root`, in index order."""
    _, rows = _meta(Path(root))
    return [LeRobotRef(Path(root), i) for i in sorted(rows)]


def parse_source(text):
    """An episode source back from its `str` (run.json): `ROOT#episode=N` or an HDF5 path."""
    root, sep, index = str(text).rpartition("#episode=")
    return LeRobotRef(Path(root), int(index)) if sep and index.isdigit() else Path(text)


def run_sources(run, key, base):
    """The episode sources a `vla.train` run.json lists under `key` ("train_episodes" or
    "val_episodes"), relative paths taken from `base` (where the trainer ran: the run's
    "cwd" if it has one)."""
    base = Path(run.get("cwd", base))
    rebase = lambda p: p if p.is_absolute() else base / p  # noqa: E731
    return [LeRobotRef(rebase(s.root), s.index) if isinstance(s, LeRobotRef) else rebase(s)
            for s in map(parse_source, run[key])]


def expand_sources(paths):
    """Episode sources for the trainers: an HDF5 file stays a path; a LeRobot dataset's
    root becomes one `LeRobotRef` per episode."""
    out = []
    for p in paths:
        p = Path(p)
        out.extend(episodes_of(p) if p.is_dir() and is_lerobot(p) else [p])
    return out


def _rows(ref):
    """The episode's data rows: {column: numpy array}, checked to be its steps 0..T-1."""
    info, rows = _meta(ref.root)
    if ref.index not in rows:
        raise EpisodeError(f"{ref.name}: no such episode in meta/episodes")
    row = rows[ref.index]
    path = ref.root / info["data_path"].format(chunk_index=row["data/chunk_index"],
                                               file_index=row["data/file_index"])
    cols = _data_file(path)
    ep = cols["episode_index"].to_numpy()
    sel = np.flatnonzero(ep == ref.index)
    length = int(row["length"])
    if len(sel) != length:
        raise EpisodeError(f"{ref.name}: {path.name} has {len(sel)} rows, meta/episodes says {length}")
    frame_index = cols["frame_index"].to_numpy()[sel]
    order = np.argsort(frame_index, kind="stable")
    if not np.array_equal(frame_index[order], np.arange(length)):
        raise EpisodeError(f"{ref.name}: frame_index is not 0..{length - 1}")
    return row, {name: col for name, col in cols.items()}, sel[order]


def _vector(ref, cols, sel, key):
    if key not in cols:
        raise EpisodeError(f"{ref.name}: missing key {key}")
    a = np.asarray(cols[key].take(sel).to_pylist(), np.float32)
    if a.ndim != 2 or a.shape[1] != 14:
        raise EpisodeError(f"{ref.name}: {key} has shape {list(a.shape)}, expected [T, 14]")
    bad = np.argwhere(~np.isfinite(a))
    if len(bad):
        raise EpisodeError(f"{ref.name}: {key} is not finite at step {int(bad[0][0])}")
    return a


def read_vectors(ref, key):
    """The episode's [T, 14] `key` (action or observation.state), checked."""
    _, cols, sel = _rows(ref)
    return _vector(ref, cols, sel, key)


def _video_frames(ref, info, row, steps, image_key):
    """RGB frames [len(steps), H, W, 3] at the episode's `steps`, decoded from its video."""
    import av
    tmpl = info.get("video_path")
    if not tmpl:
        raise EpisodeError(f"{ref.name}: {image_key} is a video but meta/info.json has no video_path")
    path = ref.root / tmpl.format(video_key=image_key, chunk_index=row[f"videos/{image_key}/chunk_index"],
                                  file_index=row[f"videos/{image_key}/file_index"])
    t0 = float(row[f"videos/{image_key}/from_timestamp"])
    fps = float(info["fps"])
    want = {int(s): i for i, s in enumerate(steps)}
    out = [None] * len(steps)
    last = int(max(steps)) if len(steps) else -1
    with av.open(str(path)) as f:
        stream = f.streams.video[0]
        f.seek(int(t0 / stream.time_base), stream=stream, backward=True, any_frame=False)
        for frame in f.decode(stream):
            step = int(round((float(frame.pts * stream.time_base) - t0) * fps))
            if step > last:
                break
            if step in want:
                out[want[step]] = frame.to_ndarray(format="rgb24")
    missing = [int(s) for s, i in want.items() if out[i] is None]
    if missing:
        raise EpisodeError(f"{ref.name}: {image_key} has no video frame at step {missing[0]} ({path.name})")
    return np.stack(out)


def _image_frames(ref, cols, sel, steps, image_key):
    from PIL import Image
    frames = []
    for s in steps:
        cell = cols[image_key].take([int(sel[s])]).to_pylist()[0]
        if cell is None or (cell.get("bytes") is None and not cell.get("path")):
            raise EpisodeError(f"{ref.name}: {image_key} has no image at step {int(s)}")
        src = io.BytesIO(cell["bytes"]) if cell.get("bytes") is not None else ref.root / cell["path"]
        with Image.open(src) as im:
            frames.append(np.asarray(im.convert("RGB")))
    return np.stack(frames)


def read_lerobot_episode(ref, frame_hw, chunk_len, frames_every=1, image_key=IMAGE):
    """One LeRobot episode as the trainers' `Episode`: actions and measured joints at every
    step, the camera frames of every `frames_every`-th step (frame_steps says which), the
    episode's first task as the instruction, success from `next.success` where present."""
    info, _ = _meta(ref.root)
    feats = info["features"]
    for key in (ACTION, STATE, image_key):
        if key not in feats:
            raise EpisodeError(f"{ref.name}: missing key {key} (meta/info.json features)")
    row, cols, sel = _rows(ref)
    action = _vector(ref, cols, sel, ACTION)
    qpos = _vector(ref, cols, sel, STATE)
    if len(action) < chunk_len:
        raise EpisodeError(f"{ref.name}: {ACTION} has {len(action)} steps, shorter than one chunk "
                           f"({chunk_len}); refused, not skipped")
    h, w = frame_hw
    shape = list(feats[image_key].get("shape", []))
    if shape != [h, w, 3]:
        raise EpisodeError(f"{ref.name}: {image_key} is {shape}, expected [{h}, {w}, 3]")
    steps = np.arange(0, len(action), max(1, frames_every), dtype=np.int64)
    if feats[image_key]["dtype"] == "video":
        frames = _video_frames(ref, info, row, steps, image_key)
    else:
        frames = _image_frames(ref, cols, sel, steps, image_key)
    if frames.dtype != np.uint8 or frames.shape[1:] != (h, w, 3):
        raise EpisodeError(f"{ref.name}: {image_key} decodes to {frames.dtype} {list(frames.shape)}, "
                           f"expected uint8 [F, {h}, {w}, 3]")
    tasks = row.get("tasks") or []
    if not tasks:
        raise EpisodeError(f"{ref.name}: missing key tasks (meta/episodes)")
    success = True
    if "next.success" in cols:
        success = bool(np.asarray(cols["next.success"].take(sel).to_pylist()).any())
    return Episode(ref.root / f"episode_{ref.index:06d}", action, qpos, frames, steps, str(tasks[0]), success)
