"""sim/playback.py: the anchor is read from real converted files (fixtures converted with
each anchor), `auto` ensembles only absolute-target models in real time, the caller's own
flags win, and a bad mode or a file that is no policy is refused (run by tools/test.sh).

usage: python -m sim.test_playback BIN_DIR OUT_DIR
"""
import subprocess
import sys
from pathlib import Path

from sim.playback import PlaybackError, model_anchor, playback_flags
from vla.convert import convert_checkpoint

ENSEMBLE = ["--ensemble", "0.01"]


def convert(bin_dir, d, anchor):
    out = d / f"policy-{anchor}.gguf"
    convert_checkpoint(bin_dir, d, out, "--anchor", anchor).check_returncode()
    return out


def refused(f):
    try:
        f()
    except PlaybackError:
        return True
    return False


def main():
    bin_dir, d = Path(sys.argv[1]).resolve(), Path(sys.argv[2])
    d.mkdir(parents=True, exist_ok=True)
    subprocess.run([str(bin_dir / "m2tok-model"), "fixtures", str(d), "3"], check=True, capture_output=True)
    absolute, delta = convert(bin_dir, d, "none"), convert(bin_dir, d, "qpos_now")
    m2tok_only = d / "m2tok-only.gguf"
    subprocess.run([str(bin_dir / "m2tok-model"), "convert", "--m2tok", str(d / "m2tok.safetensors"),
                    "--out", str(m2tok_only)], check=True, capture_output=True)
    rt = ["--episodes", "3", "--steps", "400"]
    checks = {
        "the anchor of a file converted with --anchor none reads none": model_anchor(bin_dir, absolute) == "none",
        "the anchor of a file converted with --anchor qpos_now reads qpos_now":
        model_anchor(bin_dir, delta) == "qpos_now",
        "auto: an absolute-target model ensembles in real time": playback_flags("none", "auto", rt) == ENSEMBLE,
        "auto: a delta-anchored model plays the newest chunk": playback_flags("qpos_now", "auto", rt) == [],
        "auto: --sync plays whole chunks": playback_flags("none", "auto", rt + ["--sync"]) == [],
        "auto: --torch (in-process, synchronous) adds nothing": playback_flags("none", "auto", ["--torch", "m"]) == [],
        "the caller's --ensemble wins over every mode": all(
            playback_flags(a, m, rt + ["--ensemble", "0.1"]) == [] for a in ("none", "qpos_now") for m in
            ("auto", "ensemble")) and playback_flags("none", "auto", ["--ensemble=0.1"]) == [],
        "switch never ensembles": playback_flags("none", "switch", rt) == [],
        "ensemble ensembles a delta-anchored model too": playback_flags("qpos_now", "ensemble", rt) == ENSEMBLE,
        "a mode that is not auto, switch or ensemble is refused": refused(lambda: playback_flags("none", "newest", rt)),
        "a file without a VLA anchor is refused": refused(lambda: model_anchor(bin_dir, m2tok_only)),
        "a missing file is refused": refused(lambda: model_anchor(bin_dir, d / "absent.gguf")),
    }
    for name, ok in checks.items():
        print(f"playback: {name}: {'ok' if ok else 'FAILED'}")
    failed = [n for n, ok in checks.items() if not ok]
    if failed:
        sys.exit(f"test_playback: {len(failed)} failed")
    print(f"test_playback: {len(checks)} passed")


if __name__ == "__main__":
    main()
