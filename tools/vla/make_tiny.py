#!/usr/bin/env python3
"""Tiny random-weight VLA checkpoints built with transformers from configs (nothing is
downloaded): `Qwen2ForCausalLM`, `SiglipVisionModel`, the two projectors, an M²Tok, and a
minimal `tokenizer.json`; the released layouts at small sizes, for tests and CI.

usage: python -m vla.make_tiny OUT_DIR [--seed 0]
writes OUT_DIR/{lm/, vision/, projectors.safetensors, m2tok.safetensors, tokenizer.json,
vla.json}
"""
import argparse
import json
from dataclasses import asdict
from pathlib import Path

import torch
from safetensors.torch import save_file
from transformers import Qwen2Config, Qwen2ForCausalLM, SiglipVisionConfig, SiglipVisionModel

from m2tok.export import export
from m2tok.model import M2Tok, M2TokConfig
from m2tok.train import TINY
from vla.reference import Specials, mlp

BASE_TOKENS = 200  # plain tokens t0..t199, then <|endoftext|>
STATE_BINS = 512
TEXT_LEN = 40


def tokenizer_json(base):
    vocab = {f"t{i}": i for i in range(base)}
    return {"version": "1.0", "added_tokens": [{"id": base, "content": "<|endoftext|>", "special": True}],
            "model": {"type": "BPE", "vocab": vocab, "merges": []}}


def make(out, seed=0, lm_layers=3, vision_layers=3):
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    (out / "tokenizer.json").write_text(json.dumps(tokenizer_json(BASE_TOKENS)))
    m2cfg = M2TokConfig(**TINY)
    sp = Specials(BASE_TOKENS + 1, STATE_BINS, m2cfg.quant_heads * m2cfg.codes)
    lm_cfg = Qwen2Config(vocab_size=sp.vocab_size, hidden_size=64, intermediate_size=128,
                         num_hidden_layers=lm_layers, num_attention_heads=4, num_key_value_heads=2,
                         rms_norm_eps=1e-6, rope_theta=1e6, tie_word_embeddings=True,
                         max_position_embeddings=512, initializer_range=0.05)
    lm = Qwen2ForCausalLM(lm_cfg)
    lm.save_pretrained(out / "lm")
    vis_cfg = SiglipVisionConfig(hidden_size=48, intermediate_size=96, num_hidden_layers=vision_layers,
                                 num_attention_heads=4, image_size=224, patch_size=14,
                                 hidden_act="gelu_pytorch_tanh", layer_norm_eps=1e-6)
    SiglipVisionModel(vis_cfg).save_pretrained(out / "vision")
    image_dims = [48, 96, 96, 64]
    action_dims = [m2cfg.code_dim, 32, 64, 64]
    proj = {f"image_projector.{k}": v for k, v in mlp(image_dims).state_dict().items()}
    proj.update({f"action_projector.{k}": v for k, v in mlp(action_dims).state_dict().items()})
    save_file({k: v.contiguous() for k, v in proj.items()}, str(out / "projectors.safetensors"))
    export(M2Tok(m2cfg).state_dict(), out / "m2tok.safetensors")
    (out / "vla.json").write_text(json.dumps({"base_len": sp.base_len, "state_bins": STATE_BINS,
                                              "text_len": TEXT_LEN, "image_dims": image_dims,
                                              "action_dims": action_dims, "m2tok": asdict(m2cfg)}, indent=1))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    print(f"tiny VLA checkpoints in {make(a.out, a.seed)}")


if __name__ == "__main__":
    main()
