"""`m2tok-model convert` of a checkpoint directory in the trainer's export layout (m2tok,
lm/, vision/, projectors, tokenizer.json) to an F32 model file, for the tests."""
import subprocess
from pathlib import Path


def convert_checkpoint(bin_dir, ckpt, out, *flags):
    """Converts `ckpt` to `out` (all tensors F32, then `flags`) → the finished process (the
    caller checks its return code: some tests expect a refusal)."""
    bin_dir, ckpt = Path(bin_dir), Path(ckpt)
    return subprocess.run([str(bin_dir / "m2tok-model"), "convert", "--m2tok", str(ckpt / "m2tok.safetensors"),
                           "--lm", str(ckpt / "lm"), "--vision", str(ckpt / "vision"),
                           "--projectors", str(ckpt / "projectors.safetensors"),
                           "--tokenizer", str(ckpt / "tokenizer.json"), "--out", str(out), "--type", "all=f32",
                           *flags], capture_output=True, text=True)
