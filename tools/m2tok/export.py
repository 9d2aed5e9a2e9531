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


def export(state_dict, path):
    save_file(clean_state_dict(state_dict), str(path))


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    export(torch.load(sys.argv[1], map_location="cpu", weights_only=True), sys.argv[2])


if __name__ == "__main__":
    main()
