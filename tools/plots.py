#!/usr/bin/env python3
"""The README's pictures, from the benchmark results the bench scripts write.

- `latency MD PNG`: the latency table (`benches/results/vla_latency.md`, written by the
  `vla_latency` bench) as stacked bars per column — vision + projector, prefill, decode,
  the rest — beside the paper's RTX 4090 totals (Table 6: M²Tok 121.6 ms, with vLLM
  17.8 ms). `tools/vla_latency.sh` calls it.
- `jitter PNG MODE=LOG ...`: the control-tick lateness histogram and the chunk delay
  histogram that `m2tokd` logs at exit, one series per daemon log (`tools/daemon_jitter.sh`
  calls it with its normal and real-time runs).
- `closed_loop PNG JSON LOG`: one closed-loop run of the simulated robot (`sim/closed_loop.py
  --json`) and its daemon's log: the policy step per stage (median), the observation → chunk
  latency per chunk, the chunk delay and the control-tick lateness (`tools/demo.sh` calls it).
- `stills PNG MP4 TICK...`: frames of a closed-loop video (`sim/closed_loop.py --video`, one
  frame per control tick) side by side, each titled with its tick (in `.venv-sim`: imageio
  decodes the mp4).

usage: python tools/plots.py latency benches/results/vla_latency.md benches/results/vla_latency.png
       python tools/plots.py jitter benches/results/daemon_jitter.png normal=target/jitter/normal.log ...
       python tools/plots.py closed_loop target/demo/closed_loop.png target/demo/closed_loop.json target/demo/m2tokd.log
       python tools/plots.py stills benches/results/closed_loop_solved.png target/demo/closed_loop.mp4 60 120 180 240 300 399
"""
import ast
import json
import textwrap
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

PAPER_GPU_MS = {"paper: M²Tok, RTX 4090": 121.6, "paper: M²Tok + vLLM, RTX 4090": 17.8}


def read_table(md):
    """The first markdown table of `md` whose header starts with `stage`: (columns, {row: [median ms]})."""
    lines = Path(md).read_text().splitlines()
    start = next(i for i, l in enumerate(lines) if l.startswith("| stage |"))
    cols = [c.strip() for c in lines[start].strip("|").split("|")][1:]
    rows = {}
    for l in lines[start + 2:]:
        if not l.startswith("|"):
            break
        cells = [c.strip() for c in l.strip("|").split("|")]
        rows[cells[0]] = [float(c.split("/")[0]) if c[0].isdigit() else float("nan") for c in cells[1:]]
    return cols, rows


def latency(md, png):
    cols, rows = read_table(md)
    parts = {
        "vision tower + projector": [a + b for a, b in zip(rows["vision tower"], rows["image projector"])],
        "prefill": rows["prefill (prompt + first <soa>)"],
        "decode (all passes)": rows["all decode passes"],
    }
    total = rows["total step"]
    parts["preprocess, M²Tok, rest"] = [t - sum(p[i] for p in parts.values()) for i, t in enumerate(total)]
    names = cols + list(PAPER_GPU_MS)
    fig, ax = plt.subplots(figsize=(12, 5.2))
    bottom = [0.0] * len(cols)
    for label, vals in parts.items():
        ax.bar(range(len(cols)), vals, bottom=bottom, label=label)
        bottom = [b + v for b, v in zip(bottom, vals)]
    ax.bar(range(len(cols), len(names)), list(PAPER_GPU_MS.values()), color="0.6", label="paper (GPU, total)")
    for i, t in enumerate(total + list(PAPER_GPU_MS.values())):
        ax.text(i, t, f"{t / 1000:.2f} s" if t >= 1000 else f"{t:.0f} ms", ha="center", va="bottom", fontsize=8)
    ax.set_xticks(range(len(names)), [textwrap.fill(n.replace("paper: ", ""), 11) for n in names], fontsize=7)
    ax.set_ylabel("ms per policy step (median)")
    title = Path(md).read_text().splitlines()[0].lstrip("# ")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    print(f"wrote {png}")


def parse_jitter_log(path):
    """(lateness bucket bounds µs, lateness counts, chunk delay counts 0.., too late) from an m2tokd log.

    The daemon prints the delay histogram up to the largest delay it saw, so its length varies."""
    text = Path(path).read_text()
    m = re.search(r"lateness histogram: ticks below (\[[^\]]*\]) µs, and above: (\[[^\]]*\])", text)
    d = re.search(r"chunk delay in consumed actions: mean [0-9.]+; histogram 0\.\.\d+ (\[[^\]]*\]), too late (\d+)", text)
    if not m or not d:
        raise SystemExit(f"{path}: no lateness or chunk delay histogram (did the daemon stop cleanly?)")
    return ast.literal_eval(m.group(1)), ast.literal_eval(m.group(2)), ast.literal_eval(d.group(1)), int(d.group(2))


def jitter(png, runs):
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    parsed = [(name, parse_jitter_log(path)) for name, path in runs]
    bins = max(len(p[2]) for _, p in parsed)
    width = 0.8 / len(runs)
    for k, (name, (bounds, counts, delays, late)) in enumerate(parsed):
        lateness_bars(a, bounds, counts, k, width, name)
        delays = delays + [0] * (bins - len(delays))
        delay_bars(b, delays, late, k, width, name)
    delay_axis(b, bins)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    print(f"wrote {png}")


def lateness_bars(ax, bounds, counts, k, width, name):
    """Control-tick lateness as fractions of ticks per bucket, series `k` of bars `width` wide."""
    n = sum(counts)
    labels = [f"<{x}" if x < 1000 else f"<{x // 1000}k" for x in bounds] + [f"≥{bounds[-1] // 1000}k"]
    ax.bar([i + k * width for i in range(len(counts))], [c / max(n, 1) for c in counts], width, label=name)
    ax.set_xticks(range(len(labels)), labels, fontsize=7, rotation=45)
    ax.set_yscale("log")
    ax.set_xlabel("tick lateness after its deadline, µs")
    ax.set_ylabel("fraction of ticks")
    ax.legend(fontsize=8)


def delay_bars(ax, delays, late, k, width, name):
    """Chunk delay (actions already past when a chunk is taken) as fractions of chunks."""
    m = max(sum(delays) + late, 1)
    ax.bar([i + k * width for i in range(len(delays) + 1)], [c / m for c in delays + [late]], width, label=name)


def delay_axis(ax, bins):
    ax.set_xticks(range(bins + 1), [str(i) for i in range(bins)] + ["too late"], fontsize=8)
    ax.set_yscale("log")
    ax.set_xlabel("chunk delay: actions already in the past when taken")
    ax.set_ylabel("fraction of chunks")
    ax.legend(fontsize=8)


def closed_loop(png, summary_json, log):
    """Four panels of one closed-loop run: stage medians, latency per chunk, chunk delay, lateness."""
    r = json.loads(Path(summary_json).read_text())
    bounds, counts, delays, late = parse_jitter_log(log)
    episodes = r["episodes"]
    solved = sum(e["success"] for e in episodes)
    # ACT's criterion (closed_loop.episode_outcome); older summaries have only max_reward.
    reached = sum(e.get("reached_max", e.get("max_reward") == 4) for e in episodes)
    fig, ((s, h), (d, t)) = plt.subplots(2, 2, figsize=(11, 7.5))
    stages = {k: v["p50"] for k, v in r["stages_ms"].items() if k != "total"}
    s.barh(list(stages)[::-1], list(stages.values())[::-1], color="tab:blue")
    s.set_xlabel("ms, median over chunks")
    s.set_title(f"policy step per stage (total {r['stages_ms']['total']['p50']:.1f} ms)", fontsize=9)
    samples = r.get("observation_to_chunk_ms_samples", [])
    h.hist(samples, bins=40, color="tab:orange")
    h.set_xlabel("observation → chunk, ms (capture to publish)")
    h.set_ylabel("chunks")
    h.set_title(f"p50 {r['observation_to_chunk_ms']['p50']:.1f} ms, p99 {r['observation_to_chunk_ms']['p99']:.1f} ms",
                fontsize=9)
    delay_bars(d, delays, late, 0, 0.8, "m2tokd")
    delay_axis(d, len(delays))
    lateness_bars(t, bounds, counts, 0, 0.8, "m2tokd")
    fig.suptitle(f"closed loop: {solved} / {len(episodes)} episodes solved at the final tick, "
                 f"{reached} reached the last stage", fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    print(f"wrote {png}")


def stills(png, frames, title):
    """Frames {tick: H×W×3 uint8} in tick order, two rows, each panel titled with its tick."""
    ticks = sorted(frames)
    cols = (len(ticks) + 1) // 2
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 5.6), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, tick in zip(axes.flat, ticks):
        ax.imshow(frames[tick])
        ax.set_title(f"tick {tick} ({tick / 50:.1f} s)", fontsize=9)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    print(f"wrote {png}")


def video_frames(mp4, ticks):
    """The frames at `ticks` of an mp4 written one frame per control tick."""
    import imageio.v2 as imageio

    want, frames = set(ticks), {}
    with imageio.get_reader(str(mp4)) as r:
        for i, frame in enumerate(r):
            if i in want:
                frames[i] = frame
                if len(frames) == len(want):
                    break  # the rest of the video need not be decoded
    missing = want - set(frames)
    if missing:
        sys.exit(f"plots: {mp4} has no frame at tick(s) {sorted(missing)}")
    return frames


def main():
    if len(sys.argv) >= 4 and sys.argv[1] == "latency":
        latency(sys.argv[2], sys.argv[3])
    elif len(sys.argv) >= 4 and sys.argv[1] == "jitter":
        jitter(sys.argv[2], [tuple(a.split("=", 1)) for a in sys.argv[3:]])
    elif len(sys.argv) == 5 and sys.argv[1] == "closed_loop":
        closed_loop(*sys.argv[2:])
    elif len(sys.argv) >= 5 and sys.argv[1] == "stills":
        ticks = [int(t) for t in sys.argv[4:]]
        stills(sys.argv[2], video_frames(sys.argv[3], ticks), f"{Path(sys.argv[3]).name}: ticks {', '.join(sys.argv[4:])}")
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
