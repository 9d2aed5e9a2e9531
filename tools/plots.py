#!/usr/bin/env python3
"""The README's pictures, from the benchmark results the bench scripts write.

- `latency MD PNG`: the latency table (`benches/results/vla_latency.md`, written by the
  `vla_latency` bench) as stacked bars per column — vision + projector, prefill, decode,
  the rest — beside the paper's RTX 4090 totals (Table 6: M²Tok 121.6 ms, with vLLM
  17.8 ms). `tools/vla_latency.sh` calls it.
- `jitter PNG MODE=LOG ...`: the control-tick lateness histogram and the chunk delay
  histogram that `m2tokd` logs at exit, one series per daemon log (`tools/daemon_jitter.sh`
  calls it with its normal and real-time runs).

usage: python tools/plots.py latency benches/results/vla_latency.md benches/results/vla_latency.png
       python tools/plots.py jitter benches/results/daemon_jitter.png normal=target/jitter/normal.log ...
"""
import ast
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
    """(lateness bucket bounds µs, lateness counts, chunk delay counts 0..7, too late) from an m2tokd log."""
    text = Path(path).read_text()
    m = re.search(r"lateness histogram: ticks below (\[[^\]]*\]) µs, and above: (\[[^\]]*\])", text)
    d = re.search(r"chunk delay in consumed actions: mean [0-9.]+; histogram 0\.\.7 (\[[^\]]*\]), too late (\d+)", text)
    if not m or not d:
        raise SystemExit(f"{path}: no lateness or chunk delay histogram (did the daemon stop cleanly?)")
    return ast.literal_eval(m.group(1)), ast.literal_eval(m.group(2)), ast.literal_eval(d.group(1)), int(d.group(2))


def jitter(png, runs):
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    width = 0.8 / len(runs)
    for k, (name, path) in enumerate(runs):
        bounds, counts, delays, late = parse_jitter_log(path)
        n = sum(counts)
        labels = [f"<{x}" if x < 1000 else f"<{x // 1000}k" for x in bounds] + [f"≥{bounds[-1] // 1000}k"]
        a.bar([i + k * width for i in range(len(counts))], [c / n for c in counts], width, label=name)
        m = sum(delays) + late
        b.bar([i + k * width for i in range(len(delays) + 1)], [c / m for c in delays + [late]], width, label=name)
    a.set_xticks(range(len(labels)), labels, fontsize=7, rotation=45)
    a.set_yscale("log")
    a.set_xlabel("tick lateness after its deadline, µs")
    a.set_ylabel("fraction of ticks")
    a.legend(fontsize=8)
    b.set_xticks(range(9), [str(i) for i in range(8)] + ["too late"], fontsize=8)
    b.set_yscale("log")
    b.set_xlabel("chunk delay: actions already in the past when taken")
    b.set_ylabel("fraction of chunks")
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    print(f"wrote {png}")


def main():
    if len(sys.argv) >= 4 and sys.argv[1] == "latency":
        latency(sys.argv[2], sys.argv[3])
    elif len(sys.argv) >= 4 and sys.argv[1] == "jitter":
        jitter(sys.argv[2], [tuple(a.split("=", 1)) for a in sys.argv[3:]])
    else:
        sys.exit(__doc__)


if __name__ == "__main__":
    main()
