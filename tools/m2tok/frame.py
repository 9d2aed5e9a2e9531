"""What a trained tokenizer's chunks are relative to, read from the files beside it
(dependency-free: the simulator's venv has no torch)."""
import json
from pathlib import Path


def tokenizer_frame(d):
    """"absolute" for joint targets (a model.json of `m2tok.train --representation
    absolute`, or a policy's vla.json with anchor none), else "to_qpos": chunks relative to
    the joints measured at their start."""
    d = Path(d)
    if (d / "model.json").exists():
        rep = json.loads((d / "model.json").read_text()).get("representation")
        return "absolute" if rep == "absolute" else "to_qpos"
    if (d / "vla.json").exists():
        return "absolute" if json.loads((d / "vla.json").read_text()).get("anchor") == "none" else "to_qpos"
    return "to_qpos"
