#!/usr/bin/env python3
"""Export an M²Tok checkpoint (a PyTorch state_dict pickle, `.pt`) to safetensors, the
input of `m2tok-model convert`.

usage: python -m m2tok.export CHECKPOINT.pt OUT.safetensors
Accepts a bare state_dict or a dict holding one under 'model' or 'state_dict'; strips
the 'module.' prefix DistributedDataParallel adds.
"""
import sys

import torch
from safetensors.torch import save_file


def clean_state_dict(obj):
    sd = obj
    for key in ("model", "state_dict"):
        if isinstance(sd, dict) and key in sd and isinstance(sd[key], dict):
            sd = sd[key]
    out = {}
    for k, v in sd.items():
        if not torch.is_tensor(v):
            continue
        out[k.removeprefix("module.")] = v.detach().to(torch.float32).contiguous()
    return out


def replicate_shared_codebook(sd, heads):
    """A shared-codebook M²Tok (the paper's ablation) stores one codebook; the model file
    has one per head, so write the shared one under every head's key (same decoding)."""
    key = "quantizer.codebooks.{}.codebook.weight"
    if key.format(0) in sd and key.format(1) not in sd and heads > 1:
        for h in range(1, heads):
            sd[key.format(h)] = sd[key.format(0)].clone()
    return sd


def export(state_dict, path, heads=None):
    """Write a state dict as safetensors; `heads` (given for a shared-codebook model)
    replicates its codebook per head."""
    sd = clean_state_dict(state_dict)
    if heads:
        sd = replicate_shared_codebook(sd, heads)
    save_file(sd, str(path))


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    export(torch.load(sys.argv[1], map_location="cpu", weights_only=True), sys.argv[2])


if __name__ == "__main__":
    main()
