#!/usr/bin/env python3
"""The VLA trainer on a tiny model and small generated episodes:
1. bad episodes (a missing key, NaN actions, frames of the wrong shape, an episode shorter
   than a chunk) are refused with a message naming the episode and the key;
2. the loss falls on a fixed dataset, and the exported model has the converter's layout;
3. two DistributedDataParallel processes (torchrun, gloo) follow the one-process loss
   curve on the same global batches, with the answer's codes corrupted (`--code-noise`)
   and mixed with the policy's own choices (`--self-feed`);
4. the trainer's answer is the context the runtime decodes in: teacher-forced on the
   reference's own free-running choices, the trainer chooses them again, slot for slot;
   `corrupt_codes` keeps every code in its head and draws per sample;
5. `--decode parallel` (one pass, zeroed action inputs, bidirectional answer block): the
   trainer's choices are the reference's one-pass choices whatever codes it is given, the
   export records the decoding, and the Rust policy converted with `--decode parallel`
   chooses the reference's tokens in one LM pass; code noise is refused with it;
6. `--targets absolute`: the commands as targets, exported and served with anchor none.

usage: python -m vla.test_train WORKDIR
"""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from vla.convert import convert_checkpoint
from vla.episodes import EpisodeError, read_episode, write_episode
from vla.make_tiny import make

FRAME = (48, 64)
STEPS = 40  # episode length


def episode(path, rng, *, steps=STEPS, frame=FRAME, nan=False, drop=None):
    t = np.arange(steps)[:, None]
    phase = rng.uniform(0, 2 * np.pi, 14)
    action = (0.3 * np.sin(0.1 * t + phase)).astype(np.float32)
    qpos = np.roll(action, 1, axis=0)
    qpos[0] = action[0]
    frame_steps = np.arange(0, steps, 4)
    # Frames that depend on the state, so the policy has something to see.
    frames = np.zeros((len(frame_steps), *frame, 3), np.uint8)
    for i, s in enumerate(frame_steps):
        frames[i, ..., 0] = int(127 + 120 * action[s, 0] / 0.3)
        frames[i, : frame[0] // 2, :, 1] = int(127 + 120 * action[s, 7] / 0.3)
    if nan:
        action[steps // 2, 3] = np.nan
    write_episode(path, action, qpos, frames, frame_steps, "pick up the cube")
    if drop:
        import h5py
        with h5py.File(path, "a") as f:
            del f[drop]


def expect_refused(path, what):
    try:
        read_episode(path, FRAME, 8)
    except EpisodeError as e:
        msg = str(e)
        assert path.name in msg and what in msg, f"{path.name}: message {msg!r} does not name {what!r}"
        return msg
    raise AssertionError(f"{path.name} was accepted")


def curve(run):
    return [json.loads(l) for l in open(run / "log.jsonl")]


def parallel_checks(check, py, common, work, paths, release, words):
    """Part 5 of the module's checks: a policy trained and served with parallel decoding."""
    import h5py
    import torch
    from vla.compare_rust import run_rust
    from vla.reference import load_dir, pil_bicubic
    from vla.train import TrainableVLA, pixels
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "par"), "--steps", "12", "--decode", "parallel",
                        *common], capture_output=True, text=True)
    check("trains with --decode parallel", r.returncode == 0, r.stderr[-1500:] if r.returncode else "")
    if r.returncode:
        return
    model = work / "par" / "model"
    meta = json.loads((model / "vla.json").read_text())
    check("the export records the parallel decoding", meta.get("decode") == "parallel", f"({meta.get('decode')})")
    refused = subprocess.run([py, "-m", "vla.train", "--out", str(work / "par_noise"), "--steps", "1",
                              "--decode", "parallel", "--code-noise", "0.2", *common], capture_output=True, text=True)
    check("parallel decoding refuses --code-noise", refused.returncode != 0 and "parallel" in refused.stderr,
          refused.stderr[-300:])
    ref = load_dir(model)
    tv = TrainableVLA(ref).eval()
    gguf = work / "par.gguf"
    conv = convert_checkpoint(release, model, gguf, "--decode", "parallel")
    check("a parallel model converts", conv.returncode == 0, conv.stderr[-500:])
    agree, same_slots, passes, differ = [], [], [], []
    for i, p in enumerate(paths[:3]):
        with h5py.File(p) as f:
            frame, qpos = f["observations/images/top"][2 + i], f["observations/qpos"][8 + 4 * i]
        out = ref.step(frame, qpos, words)
        want = out["action_ids"]
        ids, img_at, mask = ref.prompt_ids(words, qpos)
        pix = pixels(torch.from_numpy(pil_bicubic(frame, ref.vision.config.image_size).copy())[None],
                     ref.mean, ref.std)
        # Any fed codes: parallel decoding must not read them.
        g = torch.Generator().manual_seed(i)
        n = ref.latent_steps * ref.heads
        fed = (torch.randint(0, ref.codes, (1, 2, n), generator=g) + (torch.arange(n) % ref.heads) * ref.codes)
        with torch.no_grad():
            forced = tv(pix, torch.tensor([ids]), torch.tensor([mask]), img_at, fed, choices=True)[3]
        same_slots.append(float((forced.flatten().numpy() == want).mean()))
        ref.decode = "autoregressive"
        # The trained model may choose the same ids both ways; its logits cannot agree.
        differ.append(float(np.abs(ref.step(frame, qpos, words)["step_logits"] - out["step_logits"]).max()))
        ref.decode = "parallel"
        if conv.returncode == 0:
            got = run_rust(release, gguf, (frame, qpos, words), work)
            agree.append(float((got["action_ids"].astype(np.int64) == want).mean()))
            passes.append(got["_report"].get("decode_passes"))
    check("the trainer's parallel choices are the reference's one-pass choices, whatever is fed",
          min(same_slots) == 1.0, f"(per observation {same_slots})")
    check("parallel and autoregressive decoding of one model differ (the mode is applied)", min(differ) > 1e-3,
          f"(largest logit difference per observation {[f'{d:.3g}' for d in differ]})")
    check("Rust (--decode parallel) and PyTorch choose the same tokens in one pass",
          conv.returncode == 0 and min(agree, default=0) == 1.0 and set(passes) == {1},
          f"(agreement {agree}, decode passes {passes})")


def absolute_checks(check, py, common, work, other, paths):
    """`--targets absolute`: the samples' targets are the commands themselves, a tokenizer
    trained on another representation is refused, the export says anchor none, and the
    reference and the converted Rust policy both take the decoded chunk as joint targets."""
    import shutil

    import h5py
    from vla.compare_rust import run_rust
    from vla.episodes import read_source
    from vla.reference import load_dir
    from vla.train import build_samples, text_ids
    tok = work / "abs_tok"
    tok.mkdir(exist_ok=True)
    shutil.copy(other / "m2tok.safetensors", tok / "m2tok.safetensors")
    (tok / "model.json").write_text(json.dumps({"representation": "absolute"}))
    wrong = subprocess.run([py, "-m", "vla.train", "--out", str(work / "abs_wrong"), "--steps", "1",
                            "--m2tok", str(tok / "m2tok.safetensors"), *common], capture_output=True, text=True)
    check("a tokenizer trained on absolute chunks is refused for to_qpos targets",
          wrong.returncode != 0 and "absolute" in wrong.stderr, wrong.stderr[-300:])
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "abs"), "--steps", "2", "--targets", "absolute",
                        "--m2tok", str(tok / "m2tok.safetensors"), *common], capture_output=True, text=True)
    check("trains with --targets absolute", r.returncode == 0, r.stderr[-1500:])
    if r.returncode:
        return
    model = work / "abs" / "model"
    meta = json.loads((model / "vla.json").read_text())
    run = json.loads((work / "abs" / "run.json").read_text())
    check("the export of absolute targets says anchor none", meta.get("anchor") == "none"
          and run.get("targets") == "absolute", f"(anchor {meta.get('anchor')}, targets {run.get('targets')})")
    ref = load_dir(model)
    release = Path(__file__).resolve().parents[2] / "target" / "release"
    text_of = text_ids(model / "tokenizer.json", release / "m2tok-text")
    k = ref.m2tok.config.chunk_len
    data = build_samples(ref, paths[:1], FRAME, text_of, "absolute")
    ep = read_source(paths[0], FRAME, k, 1)
    want = np.stack([ep.action[t:t + k] for _, t in data["where"]])
    check("absolute samples' targets are the commanded joints", np.array_equal(data["deltas"].numpy(), want))
    words = np.array(text_of("pick up the cube"), np.uint32)
    with h5py.File(paths[1]) as f:
        frame, qpos = f["observations/images/top"][2], f["observations/qpos"][8]
    out = ref.step(frame, qpos, words)
    gguf = work / "abs.gguf"
    conv = convert_checkpoint(release, model, gguf, "--anchor", "none")
    got = run_rust(release, gguf, (frame, qpos, words), work) if conv.returncode == 0 else {}
    ok = (conv.returncode == 0 and np.array_equal(out["chunk"], out["deltas"])
          and np.array_equal(got["action_ids"].astype(np.int64), out["action_ids"])
          and np.abs(got["chunk"].reshape(out["chunk"].shape) - out["chunk"]).max() < 1e-4)
    check("anchor none: PyTorch's and Rust's chunks are the decoded joint targets, not added to the joints", ok,
          conv.stderr[-500:] if conv.returncode else
          f"(Rust-PyTorch {np.abs(got['chunk'].reshape(out['chunk'].shape) - out['chunk']).max():.2e} rad)")


def main():
    work = Path(sys.argv[1])
    work.mkdir(parents=True, exist_ok=True)
    passed, failed = 0, 0

    def check(name, ok, detail=""):
        nonlocal passed, failed
        passed, failed = passed + bool(ok), failed + (not ok)
        print(f"{'ok' if ok else 'FAILED'}: {name} {detail}")

    rng = np.random.default_rng(0)
    bad = work / "bad"
    bad.mkdir(exist_ok=True)
    episode(bad / "no_qpos.hdf5", rng, drop="observations/qpos")
    episode(bad / "nan.hdf5", rng, nan=True)
    episode(bad / "small_frames.hdf5", rng, frame=(24, 32))
    episode(bad / "short.hdf5", rng, steps=5)
    for name, what in [("no_qpos", "observations/qpos"), ("nan", "/action"),
                       ("small_frames", "images/top"), ("short", "shorter than one chunk")]:
        msg = expect_refused(bad / f"{name}.hdf5", what)
        check(f"refuses {name}", True, f"({msg})")

    init = make(work / "init", seed=1, byte_tokenizer=True)
    data = work / "data"
    data.mkdir(exist_ok=True)
    paths = []
    for e in range(6):
        p = data / f"ep_{e:02d}.hdf5"
        episode(p, rng)
        paths.append(str(p))
    py = sys.executable
    common = ["--init", str(init), "--data", *paths, "--frame", f"{FRAME[0]}x{FRAME[1]}", "--batch", "8",
              "--lr", "2e-3", "--seed", "3", "--threads", "1", "--val", "0.2", "--val-every", "10"]
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "one"), "--steps", "30", *common],
                       capture_output=True, text=True)
    if r.returncode:
        print(r.stderr[-3000:])
    check("trains on one process", r.returncode == 0)
    one = curve(work / "one")
    first, last = np.mean([e["loss"] for e in one[:3]]), np.mean([e["loss"] for e in one[-3:]])
    check("loss falls", last < 0.8 * first, f"(first 3 steps {first:.3f}, last 3 {last:.3f})")
    # bfloat16 autocast: the same batches, a falling loss near the f32 one (the first step
    # starts from the same weights), and the run says it used it.
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "bf16"), "--steps", "30", "--bf16", *common],
                       capture_output=True, text=True)
    bf = curve(work / "bf16") if r.returncode == 0 else []
    ok = (len(bf) == 30 and abs(bf[0]["loss"] - one[0]["loss"]) < 0.02 * one[0]["loss"]
          and np.mean([e["loss"] for e in bf[-3:]]) < 0.8 * np.mean([e["loss"] for e in bf[:3]])
          and json.loads((work / "bf16" / "run.json").read_text())["bf16"] is True)
    check("trains under --bf16", ok, r.stderr[-1500:] if r.returncode else
          f"(first loss {bf[0]['loss'] if bf else None} against f32's {one[0]['loss']:.4f})")
    # Smooth state rows: the exported table's state rows are a function of the bin's value
    # (in the span of the trainer's basis, visited or not), which free rows are not.
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "smooth"), "--steps", "30", "--state-embed",
                        "smooth", *common], capture_output=True, text=True)
    check("trains with --state-embed smooth", r.returncode == 0, r.stderr[-1500:])
    if r.returncode == 0:
        import torch
        from safetensors.torch import load_file
        from vla.reference import load_dir
        from vla.train import state_basis
        sm = curve(work / "smooth")
        ref = load_dir(work / "smooth" / "model")
        basis = state_basis(ref.t.state_bins, *ref.state_range, 8).double()

        def off_span(lm_dir):
            w = next(v for k, v in load_file(str(lm_dir / "model.safetensors")).items() if "embed_tokens" in k)
            rows = w[ref.t.state_base:ref.t.state_base + ref.t.state_bins].double()
            fit = basis @ torch.linalg.lstsq(basis, rows).solution
            return float((fit - rows).norm() / rows.norm())

        smooth_res, free_res = off_span(work / "smooth" / "model" / "lm"), off_span(work / "one" / "model" / "lm")
        check("smooth state rows are exported in the basis' span", smooth_res < 1e-3 < 0.5 < free_res
              and np.mean([e["loss"] for e in sm[-3:]]) < 0.8 * np.mean([e["loss"] for e in sm[:3]]),
              f"(off the span: smooth {smooth_res:.1e}, free {free_res:.2f})")
        # --state-noise: the prompt shows the perturbed joints' bins, the target is the chunk
        # re-anchored there, half the samples are left alone, and the draws follow the seeds.
        from vla.reference import state_bins
        from vla.train import encode_chunks, perturb_state, text_ids
        words = np.array(text_ids(work / "smooth" / "model" / "tokenizer.json", Path(__file__).resolve().parents[2]
                                  / "target" / "release" / "m2tok-text")("pick up the cube"), np.uint32)
        rng2 = np.random.default_rng(5)
        qpos = torch.from_numpy(rng2.uniform(-1.5, 1.5, (16, 14)).astype(np.float32))
        deltas = torch.from_numpy(rng2.normal(0, 0.05, (16, ref.m2tok.config.chunk_len, 14)).astype(np.float32))
        prompt = torch.tensor([ref.prompt_ids(words, q.numpy())[0] for q in qpos])
        seeds = list(range(100, 116))
        p2, ids2, noise = perturb_state(ref, prompt, qpos, deltas, 0.1, seeds)
        at = (prompt >= ref.t.state_base) & (prompt < ref.t.state_base + ref.t.state_bins)
        want_bins = torch.from_numpy(state_bins((qpos + noise).numpy(), ref.t.state_bins, *ref.state_range))
        moved = noise.abs().sum(1) > 0
        again = perturb_state(ref, prompt, qpos, deltas, 0.1, seeds)
        check("--state-noise re-anchors the state and the target together",
              torch.equal(p2[at].view(16, 14) - ref.t.state_base, want_bins)
              and torch.equal(p2[~at], prompt[~at])
              and torch.equal(ids2, encode_chunks(ref, deltas - noise[:, None, :]))
              and not torch.equal(ids2[moved], encode_chunks(ref, deltas)[moved])
              and torch.equal(p2[~moved], prompt[~moved]) and 3 <= int(moved.sum()) <= 13
              and torch.equal(again[0], p2) and torch.equal(again[2], noise),
              f"({int(moved.sum())} of 16 samples moved, offset RMS {float(noise[moved].pow(2).mean().sqrt()):.3f})")
    # vla.state_coverage: a recorded state the training sampled is covered, one at the
    # range's end (a bin no training sample visits here) is not.
    import h5py
    trained_on = json.loads((work / "one" / "run.json").read_text())["train_episodes"][0]
    with h5py.File(trained_on) as f:
        seen = np.asarray(f["observations/qpos"])[np.asarray(f["observations/images/steps"])[:2]]
    np.savez(work / "recorded.npz", qpos=np.concatenate([seen, np.full((2, 14), 2.99)]).astype(np.float32),
             episode=np.zeros(4, np.int64), tick=np.array([0, 4, 8, 12]))
    r = subprocess.run([py, "-m", "vla.state_coverage", str(work / "one" / "run.json"), str(work / "recorded.npz")],
                       capture_output=True, text=True)
    rows = [line.split("|")[3:5] for line in r.stdout.splitlines() if line.startswith("| ") and line[2].isdigit()]
    check("state_coverage counts the unvisited bins", r.returncode == 0 and len(rows) == 14
          and all(float(a) == float(b) == 0.5 for a, b in rows), r.stderr[-500:] or r.stdout[-500:])
    model = work / "one" / "model"
    layout = all((model / n).exists() for n in ("lm", "vision", "projectors.safetensors", "m2tok.safetensors",
                                                 "tokenizer.json", "vla.json"))
    check("exports the converter's inputs", layout)
    check("validates on held-out episodes", "val_loss" in one[-1])
    # vla.chunk_error's teacher-forced choices on the held-out episodes are the ones the
    # trainer's validation scored: the same accuracy.
    r = subprocess.run([py, "-m", "vla.chunk_error", str(model), str(work / "one" / "run.json"), "--threads", "1",
                        "--text-bin", str(Path(__file__).resolve().parents[2] / "target/release/m2tok-text")],
                       capture_output=True, text=True)
    rows = [line.split("|") for line in r.stdout.splitlines() if line.startswith("| all |")]
    acc = float(rows[0][3]) if rows else float("nan")
    check("chunk_error scores what validation scored", r.returncode == 0 and abs(acc - one[-1]["val_acc"]) < 2e-3,
          f"(accuracy {acc} against validation's {one[-1].get('val_acc')}; {r.stderr[-300:]})")

    # Trained with another M²Tok (--m2tok): the export carries that tokenizer, not the
    # init's (an export that copied the init's made every trained policy decode its codes
    # with a tokenizer it never saw).
    other = make(work / "other", seed=7, byte_tokenizer=True)
    r = subprocess.run([py, "-m", "vla.train", "--out", str(work / "with_m2tok"), "--steps", "2",
                        "--m2tok", str(other / "m2tok.safetensors"), *common], capture_output=True, text=True)
    exported = work / "with_m2tok" / "model" / "m2tok.safetensors"
    same = r.returncode == 0 and exported.read_bytes() == (other / "m2tok.safetensors").read_bytes()
    check("exports the M²Tok it was trained with", same,
          "" if same else f"(exit {r.returncode}; {r.stderr[-500:]})")

    absolute_checks(check, py, common, work, other, paths)

    # The exported model, converted, in the Rust policy against the PyTorch reference on
    # observations from the episodes: the same tokens (F32 weights).
    release = Path(__file__).resolve().parents[2] / "target" / "release"
    gguf = work / "trained.gguf"
    conv = convert_checkpoint(release, model, gguf)
    check("the exported model converts", conv.returncode == 0, conv.stderr[-500:])
    if conv.returncode == 0:
        import h5py
        from vla.compare_rust import run_rust
        from vla.reference import load_dir
        from vla.train import text_ids
        ref = load_dir(model)
        words = np.array(text_ids(model / "tokenizer.json", release / "m2tok-text")("pick up the cube"), np.uint32)
        agree = []
        for p in paths[:3]:
            with h5py.File(p) as f:
                frame, qpos = f["observations/images/top"][2], f["observations/qpos"][8]
            want = ref.step(frame, qpos, words)["action_ids"]
            got = run_rust(release, gguf, (frame, qpos, words), work)["action_ids"]
            agree.append(float((got.astype(np.int64) == want).mean()))
        check("Rust and PyTorch choose the same tokens on the trained model", min(agree) == 1.0,
              f"(agreement per observation {agree})")

    if conv.returncode == 0:
        import torch
        from vla.train import TrainableVLA, corrupt_codes, mix_codes, pixels
        from vla.reference import pil_bicubic
        # Free decoding feeds each choice back; teacher forcing on those same choices must
        # see the same context at every slot, so it must choose them again. A trainer whose
        # answer differed from the decode loop's (a special out of place, a code embedded
        # otherwise) scores well teacher-forced and drives the robot with another model.
        tv = TrainableVLA(ref).eval()
        same_slots = []
        for p in paths[:3]:
            with h5py.File(p) as f:
                frame, qpos = f["observations/images/top"][2], f["observations/qpos"][8]
            free = torch.from_numpy(ref.step(frame, qpos, words)["action_ids"]).view(1, 2, -1)
            ids, img_at, mask = ref.prompt_ids(words, qpos)
            pix = pixels(torch.from_numpy(pil_bicubic(frame, ref.vision.config.image_size))[None], ref.mean, ref.std)
            with torch.no_grad():
                forced = tv(pix, torch.tensor([ids]), torch.tensor([mask]), img_at, free, choices=True)[3]
            same_slots.append(float((forced == free).float().mean()))
        check("teacher forcing on the free-running choices chooses them again", min(same_slots) == 1.0,
              f"(per observation {same_slots})")
        slot_head = torch.arange(ref.latent_steps * ref.heads) % ref.heads
        ids = (slot_head * ref.codes).expand(2, 2, -1).clone()  # code 0 of each slot's head
        noisy = corrupt_codes(ids, ref.heads, ref.codes, 0.5, [11, 12])
        check("corrupt_codes keeps each code in its head", bool((noisy // ref.codes == slot_head).all()))
        rate = float((noisy != ids).float().mean())
        check("corrupt_codes replaces about the fraction asked", 0.25 < rate < 0.6, f"({rate:.2f} at p 0.5)")
        alone = corrupt_codes(ids[1:], ref.heads, ref.codes, 0.5, [12])
        check("corrupt_codes draws per sample", bool((alone == noisy[1:]).all())
              and bool((corrupt_codes(ids, ref.heads, ref.codes, 0.0, [1, 2]) == ids).all()))

        other_ids = noisy.flip(0)
        mixed = mix_codes(ids, other_ids, 0.5, [3, 4])
        from_either = bool(((mixed == ids) | (mixed == other_ids)).all())
        check("mix_codes takes each slot from one of its two inputs, per sample",
              from_either and bool((mix_codes(ids, other_ids, 1.0, [3, 4]) == other_ids).all())
              and bool((mix_codes(ids[1:], other_ids[1:], 0.5, [4]) == mixed[1:]).all()))

    if conv.returncode == 0:
        parallel_checks(check, py, common, work, paths, release, words)

    # The answer's codes corrupted and mixed with the policy's own choices in both runs
    # (the draws follow each sample's seed, so the split over processes must not change them).
    common += ["--code-noise", "0.3", "--self-feed", "0.5"]
    ddp = [py, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2", "-m", "vla.train",
           "--out", str(work / "two"), "--steps", "6", *common]
    for attempt in range(2):
        # One retry: the rendezvous can lose a race for its port on a busy machine.
        r = subprocess.run(ddp, capture_output=True, text=True)
        if r.returncode == 0:
            break
        print(f"torchrun attempt {attempt + 1} failed:\n{r.stderr[-2000:]}")
    check("trains under torchrun (2 gloo processes)", r.returncode == 0)
    if r.returncode == 0:
        r1 = subprocess.run([py, "-m", "vla.train", "--out", str(work / "one6"), "--steps", "6", *common],
                            capture_output=True, text=True)
        a = np.array([e["loss"] for e in curve(work / "one6")])
        b = np.array([e["loss"] for e in curve(work / "two")])
        worst = float(np.max(np.abs(a - b) / np.abs(a))) if len(a) == len(b) else float("inf")
        check("2 processes follow 1 on the same global batches", r1.returncode == 0 and worst < 1e-3,
              f"(max relative loss difference over {len(a)} steps {worst:.1e})")
    print(f"vla train: {passed} passed, {failed} failed")
    raise SystemExit(1 if failed else 0)


if __name__ == "__main__":
    main()
