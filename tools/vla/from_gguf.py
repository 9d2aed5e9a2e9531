#!/usr/bin/env python3
"""A VLA model file (`m2tok-model convert`'s GGUF) back to the trainer's checkpoint
directory (`vla.make_tiny`'s layout: lm/, vision/, projectors.safetensors,
m2tok.safetensors, tokenizer.json, vla.json), so training can go on from a policy of which
only the model file is left — the shipped `models/transfer_cube.gguf` as `vla.train --init`
(another DAgger round, or a warm start for another task), its M²Tok as the tokenizer
(`POLICY_DIR/tokenizer/m2tok.safetensors` for `train_policy.sh`).

What the file does not hold is what the runtime never computes: SigLIP's layers after the
feature layer (SPEC: the second-to-last layer's output is the image feature), its
post-layernorm and pooling head, and the LM's output head (tied to the embedding). Those
come from a fixed-seed fresh init and are listed on stderr; they do not change the
policy's output, so the directory gives the same tokens and chunk as the file. F32 files
give back the trained weights bit for bit; F16, BF16, Q8_0 and Q4_0 tensors are widened /
dequantized (a warm start, not the original weights: said on stderr).

usage: python -m vla.from_gguf MODEL.gguf OUT_DIR
"""
import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch

PREFIX_LM = "model."
PREFIX_VISION = "vision_model."
PREFIX_PROJ = ("image_projector.", "action_projector.")


class FromGgufError(Exception):
    """A model file this importer cannot turn into a checkpoint directory (the message says why)."""


def _fields(reader):
    """Metadata as plain Python values."""
    out = {}
    for name, f in reader.fields.items():
        if name.startswith("GGUF."):
            continue
        v = f.contents()
        out[name] = v.tolist() if isinstance(v, np.ndarray) else v
    return out


def _tensors(reader):
    """{name: float32 torch tensor in the checkpoint's shape}, and the names of those not
    stored as F32 (widened or dequantized)."""
    from gguf import GGMLQuantizationType
    from gguf.quants import dequantize

    out, inexact = {}, []
    for t in reader.tensors:
        shape = tuple(int(d) for d in reversed(t.shape))
        kind = GGMLQuantizationType(t.tensor_type)
        vals = dequantize(t.data, kind)  # F32 passes through unchanged
        if kind != GGMLQuantizationType.F32:
            inexact.append(t.name)
        vals = np.ascontiguousarray(vals, dtype=np.float32).reshape(shape)
        if not np.isfinite(vals).all():
            raise FromGgufError(f"tensor {t.name}: non-finite values")
        out[t.name] = torch.from_numpy(vals.copy())
    return out, inexact


def _f32(x):
    """A float32 metadata value as the shortest decimal that reads back to it (1e-06, not
    9.99999997e-07), as the checkpoint's config had it."""
    return float(str(np.float32(x)))


def _need(meta, key):
    if key not in meta:
        raise FromGgufError(f"metadata key {key} is missing (not a VLA model file of this project?)")
    return meta[key]


def m2tok_config(meta):
    """The M²Tok's trainer config from the file's `m2tok.tokenizer.*` keys."""
    from m2tok.model import M2TokConfig

    g = lambda k: _need(meta, f"m2tok.tokenizer.{k}")  # noqa: E731
    hidden, width = int(g("hidden")), int(g("resnet_width"))
    if width % hidden:
        raise FromGgufError(f"resnet width {width} is not a multiple of hidden {hidden}")
    cfg = M2TokConfig(action_dim=int(g("action_dim")), chunk_len=int(g("chunk_len")), hidden=hidden,
                      down_blocks=int(g("down_blocks")), resnet_blocks=int(g("resnet_blocks")),
                      resnet_width_mult=width // hidden, quant_dims=[int(d) for d in g("quant_proj.dims")],
                      post_quant_dims=[int(d) for d in g("post_quant_proj.dims")], attn_heads=int(g("attn_heads")),
                      quant_heads=int(g("quant_heads")), codes=int(g("codes")), rms_eps=_f32(g("rms_eps")))
    if cfg.code_dim != int(g("code_dim")) or cfg.latent_steps != int(g("latent_steps")):
        raise FromGgufError("code_dim / latent_steps disagree with the M²Tok's other sizes")
    return cfg


def _load(module, sd, what, allowed_missing):
    """Loads `sd` into `module`; every key the file lacks must be one `allowed_missing`
    accepts (kept at the module's init), and the file may hold nothing the module lacks."""
    result = module.load_state_dict(sd, strict=False)
    bad = [k for k in result.missing_keys if not allowed_missing(k)]
    if result.unexpected_keys or bad:
        raise FromGgufError(f"{what}: tensors the file has but the model lacks {result.unexpected_keys[:5]}, "
                           f"tensors it lacks {bad[:5]}")
    return list(result.missing_keys)


def import_gguf(path, out, seed=0):
    """Writes the checkpoint directory `out` from the VLA model file `path` → {"kept_init":
    names left at the fresh init, "inexact": names that were not F32}."""
    from gguf import GGUFReader
    from safetensors.torch import save_file
    from transformers import Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

    from m2tok.export import export
    from m2tok.model import M2Tok

    path, out = Path(path), Path(out)
    try:
        reader = GGUFReader(str(path))
    except (ValueError, OSError, IndexError) as e:
        raise FromGgufError(f"{path}: not a readable GGUF file ({e})") from e
    meta = _fields(reader)
    if meta.get("general.architecture") != "m2tok-vla":
        raise FromGgufError(f"{path}: architecture {meta.get('general.architecture')!r}, not a VLA (m2tok-vla) file")
    for key, want in (("m2tok.vla.state.min", -3.0), ("m2tok.vla.state.max", 3.0), ("m2tok.vla.action.scale", 1.0)):
        if float(_need(meta, key)) != want:
            raise FromGgufError(f"{key} = {meta[key]}: the trainer only knows {want}")
    tensors, inexact = _tensors(reader)
    torch.manual_seed(seed)
    out.mkdir(parents=True, exist_ok=True)

    g = lambda k: _need(meta, f"m2tok.lm.{k}")  # noqa: E731
    hidden, heads = int(g("hidden")), int(g("heads"))
    if hidden % heads or hidden // heads != int(g("head_dim")):
        raise FromGgufError(f"LM head_dim {g('head_dim')} is not hidden / heads ({hidden} / {heads})")
    if not g("tied_embeddings"):
        raise FromGgufError("the LM's output head is not tied to its embedding: the trainer's layout ties it")
    lm_cfg = Qwen2Config(vocab_size=int(g("vocab")), hidden_size=hidden, intermediate_size=int(g("intermediate")),
                         num_hidden_layers=int(g("layers")), num_attention_heads=heads,
                         num_key_value_heads=int(g("kv_heads")), max_position_embeddings=int(g("max_positions")),
                         rms_norm_eps=_f32(g("rms_eps")), rope_theta=_f32(g("rope_theta")), tie_word_embeddings=True)
    lm = Qwen2ForCausalLM(lm_cfg)
    # The output head is the embedding (tied), not a fresh init.
    _load(lm, {k: v for k, v in tensors.items() if k.startswith(PREFIX_LM)}, "LM", lambda k: k == "lm_head.weight")
    lm.tie_weights()
    lm.save_pretrained(out / "lm")

    v = lambda k: _need(meta, f"m2tok.vision.{k}")  # noqa: E731
    stored = int(v("layers"))
    vis_cfg = SiglipVisionConfig(image_size=int(v("image_size")), patch_size=int(v("patch")),
                                 num_channels=int(v("channels")), hidden_size=int(v("hidden")),
                                 intermediate_size=int(v("intermediate")), num_hidden_layers=int(v("source_layers")),
                                 num_attention_heads=int(v("heads")), layer_norm_eps=_f32(v("ln_eps")),
                                 hidden_act="gelu_pytorch_tanh")
    vision = SiglipVisionModel(vis_cfg)
    # The file names SigLIP's tensors as the full checkpoints do (vision_model.*); a tower
    # on its own names them without the prefix in recent transformers.
    bare = not any(k.startswith(PREFIX_VISION) for k in vision.state_dict())
    vis_sd = {(k.removeprefix(PREFIX_VISION) if bare else k): t for k, t in tensors.items()
              if k.startswith(PREFIX_VISION)}

    def unused(k):
        k = k.removeprefix(PREFIX_VISION)
        return (k.startswith(("post_layernorm.", "head.")) or
                (k.startswith("encoder.layers.") and int(k.split(".")[2]) >= stored))

    kept = _load(vision, vis_sd, "vision", unused)
    vision.save_pretrained(out / "vision")

    proj = {k: t.contiguous() for k, t in tensors.items() if k.startswith(PREFIX_PROJ)}
    image_dims = [int(d) for d in _need(meta, "m2tok.projector.image.dims")]
    action_dims = [int(d) for d in _need(meta, "m2tok.projector.action.dims")]
    save_file(proj, str(out / "projectors.safetensors"))

    cfg = m2tok_config(meta)
    m2 = M2Tok(cfg)
    m2_sd = {k: t for k, t in tensors.items() if not k.startswith((PREFIX_LM, PREFIX_VISION, *PREFIX_PROJ))}
    _load(m2, m2_sd, "M²Tok", lambda k: False)
    export(m2.state_dict(), out / "m2tok.safetensors")

    (out / "tokenizer.json").write_text(_need(meta, "tokenizer.huggingface.json"))
    vla = {"base_len": int(_need(meta, "m2tok.vla.token.base_len")), "state_bins": int(_need(meta, "m2tok.vla.state.bins")),
           "text_len": int(_need(meta, "m2tok.vla.text_len")), "image_dims": image_dims, "action_dims": action_dims,
           "m2tok": asdict(cfg), "decode": _need(meta, "m2tok.vla.decode"), "anchor": _need(meta, "m2tok.vla.action.anchor")}
    (out / "vla.json").write_text(json.dumps(vla, indent=1))
    return {"kept_init": kept, "inexact": inexact}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("model", type=Path)
    ap.add_argument("out", type=Path)
    args = ap.parse_args()
    try:
        report = import_gguf(args.model, args.out)
    except FromGgufError as e:
        sys.exit(f"from_gguf: {e}")
    print(f"from_gguf: {args.model} → {args.out}", file=sys.stderr)
    if report["kept_init"]:
        print(f"from_gguf: not in the file (never computed by the policy), fresh init: "
              f"{len(report['kept_init'])} tensors, e.g. {report['kept_init'][0]}", file=sys.stderr)
    if report["inexact"]:
        print(f"from_gguf: {len(report['inexact'])} tensors were not F32 and are dequantized: a warm start, "
              f"not the trained weights", file=sys.stderr)


if __name__ == "__main__":
    main()
