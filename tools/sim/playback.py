"""How the simulated robot plays a served model's chunks in real time: the flags
`tools/serve_closed_loop.sh` adds to `sim/closed_loop.py` for PLAYBACK.

A model trained on absolute joint-target chunks (its GGUF's `m2tok.vla.action.anchor` is
"none": `vla.train --targets absolute`) plays better by temporal ensembling in real time
(ACT's `exp(-m·i)` weights, m = 0.01): its chunks switch every 1–2 ticks, and each
switch is a jump toward another free-running guess. Measured (README, "Absolute joint
targets"): the newest chunk 0 of 50 solved / 8 lifted, ensembled 0 / 11, and 3 / 15 after
more training. A delta-anchored model (anchor "qpos_now") keeps the newest chunk, which is
what its README rows were measured with.

`auto` ensembles exactly when the model's chunks are absolute and the run is real time
(not `--sync`, which plays whole chunks, nor `--torch`) and the caller did not choose
(`--ensemble` given wins); `switch` adds nothing; `ensemble` always adds it.

usage: python tools/sim/playback.py BIN_DIR MODEL.gguf MODE [closed_loop.py args...]
       (prints the flags to add, one per line)
"""
import subprocess
import sys
from pathlib import Path

ANCHOR_KEY = "m2tok.vla.action.anchor"
ENSEMBLE_DECAY = 0.01
MODES = ("auto", "switch", "ensemble")


class PlaybackError(ValueError):
    """A mode that is not one of MODES, or a model whose anchor cannot be read."""


def model_anchor(bin_dir, model):
    """The anchor the GGUF names (`qpos_now` or `none`), read with `m2tok-model inspect`."""
    out = subprocess.run([str(Path(bin_dir) / "m2tok-model"), "inspect", str(model)],
                         capture_output=True, text=True)
    if out.returncode != 0:
        raise PlaybackError(f"m2tok-model inspect {model} failed: {out.stderr.strip()[-300:]}")
    for line in out.stdout.splitlines():
        key, sep, value = line.strip().partition(" = ")
        if sep and key == ANCHOR_KEY:
            return value.strip().strip('"')
    raise PlaybackError(f"{model}: no {ANCHOR_KEY} in its metadata (not a VLA policy file?)")


def playback_flags(anchor, mode, args):
    """The closed_loop.py flags that play a model with this anchor in this mode, given the
    caller's own `args` (which win where they already choose)."""
    if mode not in MODES:
        raise PlaybackError(f"PLAYBACK must be one of {', '.join(MODES)}, not {mode!r}")
    chosen = any(a == "--ensemble" or a.startswith("--ensemble=") for a in args)
    if mode == "switch" or chosen:
        return []
    if mode == "auto" and (anchor != "none" or "--sync" in args or "--torch" in args):
        return []
    return ["--ensemble", str(ENSEMBLE_DECAY)]


def main(argv):
    if len(argv) < 3:
        sys.exit(__doc__.rsplit("usage:", 1)[1])
    bin_dir, model, mode, args = argv[0], argv[1], argv[2], argv[3:]
    try:
        anchor = model_anchor(bin_dir, model) if mode == "auto" else None
        flags = playback_flags(anchor, mode, args)
    except PlaybackError as e:
        sys.exit(f"playback: {e}")
    print("\n".join(flags))


if __name__ == "__main__":
    main(sys.argv[1:])
