"""M²Tok in PyTorch, as SPEC §1 describes the released code.

Module names mirror the released checkpoints' state-dict keys (encoder.model.0.0,
quant_proj.0.attn.q_proj, quantizer.codebooks.0.codebook, ...), so a user's checkpoint
loads with `load_state_dict` unchanged. Activations are [batch, time, channels] at the
interface; convolutions run on [batch, channels, time] inside.
"""
from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class M2TokConfig:
    action_dim: int = 7
    chunk_len: int = 8
    hidden: int = 512
    down_blocks: int = 2
    resnet_blocks: int = 3
    resnet_width_mult: int = 3
    quant_dims: list = field(default_factory=lambda: [512, 2048, 2048])
    post_quant_dims: list = field(default_factory=lambda: [2048, 2048, 512])
    attn_heads: int = 8
    quant_heads: int = 8
    codes: int = 256
    rms_eps: float = 1e-6
    # Ablation of the paper: one codebook shared by all heads (the released model has one
    # per head). Its state dict then holds only `quantizer.codebooks.0`.
    shared_codebook: bool = False

    @property
    def code_dim(self):
        return self.quant_dims[-1] // self.quant_heads

    @property
    def latent_steps(self):
        return self.chunk_len >> self.down_blocks


class ResConv1DBlock(nn.Module):
    """x + conv_k1(GELU(conv_k3(GELU(x)))): keys model.1 and model.3."""

    def __init__(self, width, hidden):
        super().__init__()
        self.model = nn.Sequential(nn.GELU(), nn.Conv1d(width, hidden, 3, 1, 1), nn.GELU(), nn.Conv1d(hidden, width, 1))

    def forward(self, x):
        return x + self.model(x)


class Resnet1D(nn.Module):
    def __init__(self, width, depth, width_mult):
        super().__init__()
        self.model = nn.Sequential(*[ResConv1DBlock(width, width * width_mult) for _ in range(depth)])

    def forward(self, x):
        return self.model(x)


class Encoder(nn.Module):
    def __init__(self, c: M2TokConfig):
        super().__init__()
        blocks = [nn.Sequential(nn.Conv1d(c.action_dim, c.hidden, 3, 1, 1), nn.ReLU())]
        for _ in range(c.down_blocks):
            blocks.append(nn.Sequential(nn.Conv1d(c.hidden, c.hidden, 4, 2, 1),
                                        Resnet1D(c.hidden, c.resnet_blocks, c.resnet_width_mult)))
        blocks.append(nn.Conv1d(c.hidden, c.hidden, 3, 1, 1))
        self.model = nn.Sequential(*blocks)

    def forward(self, x):
        return self.model(x)


class Decoder(nn.Module):
    def __init__(self, c: M2TokConfig):
        super().__init__()
        blocks = []
        for _ in range(c.down_blocks):
            blocks.append(nn.Sequential(Resnet1D(c.hidden, c.resnet_blocks, c.resnet_width_mult),
                                        nn.Upsample(scale_factor=2, mode="nearest"),
                                        nn.Conv1d(c.hidden, c.hidden, 3, 1, 1)))
        blocks.append(nn.Conv1d(c.hidden, c.action_dim, 3, 1, 1))
        self.model = nn.Sequential(*blocks)

    def forward(self, x):
        return self.model(x)


class RMSNorm(nn.Module):
    def __init__(self, dim, eps):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        var = x.pow(2).mean(-1, keepdim=True)
        return self.weight * (x * torch.rsqrt(var + self.eps))


class Attention(nn.Module):
    """Plain bidirectional multi-head attention, no mask, no positions."""

    def __init__(self, d_in, d_out, heads):
        super().__init__()
        self.heads = heads
        self.q_proj = nn.Linear(d_in, d_out, bias=False)
        self.k_proj = nn.Linear(d_in, d_out, bias=False)
        self.v_proj = nn.Linear(d_in, d_out, bias=False)
        self.o_proj = nn.Linear(d_out, d_out, bias=False)

    def forward(self, x):
        b, r, _ = x.shape
        split = lambda t: t.view(b, r, self.heads, -1).transpose(1, 2)
        q, k, v = split(self.q_proj(x)), split(self.k_proj(x)), split(self.v_proj(x))
        a = F.scaled_dot_product_attention(q, k, v)
        return self.o_proj(a.transpose(1, 2).reshape(b, r, -1))


class MLP(nn.Module):
    def __init__(self, d_in, d_out):
        super().__init__()
        self.gate_proj = nn.Linear(d_in, d_out, bias=False)
        self.up_proj = nn.Linear(d_in, d_out, bias=False)
        self.down_proj = nn.Linear(d_out, d_out, bias=False)

    def forward(self, x):
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class ProcessLayer(nn.Module):
    """h = Attn(n(x)) + MLP_a(n(x)); y = h + MLP_b(n'(h)). No skip from x."""

    def __init__(self, d_in, d_out, heads, eps):
        super().__init__()
        self.input_layernorm = RMSNorm(d_in, eps)
        self.attn = Attention(d_in, d_out, heads)
        self.mlp_input = MLP(d_in, d_out)
        self.post_attention_layernorm = RMSNorm(d_out, eps)
        self.mlp_hidden = MLP(d_out, d_out)

    def forward(self, x):
        xn = self.input_layernorm(x)
        h = self.attn(xn) + self.mlp_input(xn)
        return h + self.mlp_hidden(self.post_attention_layernorm(h))


class Codebook(nn.Module):
    def __init__(self, codes, dim):
        super().__init__()
        self.codebook = nn.Embedding(codes, dim)
        nn.init.normal_(self.codebook.weight)


class MultiHeadQuantizer(nn.Module):
    """Cosine nearest code per head on L2-normalised slices and codes; ids offset by head·N."""

    def __init__(self, heads, codes, dim, shared=False):
        super().__init__()
        self.heads, self.codes, self.dim = heads, codes, dim
        self.codebooks = nn.ModuleList([Codebook(codes, dim) for _ in range(1 if shared else heads)])

    def normalized_codes(self):
        books = [F.normalize(c.codebook.weight, dim=-1) for c in self.codebooks]
        return torch.stack(books * (self.heads // len(books)))  # [h, N, d]

    def forward(self, f):
        """f: [B, R, h·d] → (quantized [B, R, h·d] with straight-through, ids [B, R, h], vq loss)."""
        b, r, _ = f.shape
        fh = F.normalize(f.view(b, r, self.heads, self.dim), dim=-1)
        self.last_slices = fh.detach()
        books = self.normalized_codes()
        sims = torch.einsum("brhd,hnd->brhn", fh, books)
        idx = sims.argmax(-1)
        q = torch.stack([books[h][idx[..., h]] for h in range(self.heads)], dim=2)
        loss = 0.25 * F.mse_loss(q.detach(), fh) + 1.0 * F.mse_loss(q, fh.detach())
        q_st = fh + (q - fh).detach()
        offset = torch.arange(self.heads, device=f.device) * self.codes
        return q_st.reshape(b, r, -1), idx + offset, loss

    @torch.no_grad()
    def restart_codes(self, ids, idle, after):
        """Training aid, **not** in the released recipe: re-seed every code that no batch has
        chosen for `after` steps with a random slice of the last batch (the baselines'
        residual VQ does the same). `idle` [books, N] counts steps since each code's last
        use and is updated here. Returns how many codes were re-seeded."""
        slices = self.last_slices.reshape(-1, self.heads, self.dim)
        local = (ids - torch.arange(self.heads) * self.codes).reshape(-1, self.heads)
        restarted = 0
        for book, cb in enumerate(self.codebooks):
            heads = range(self.heads) if len(self.codebooks) == 1 else [book]
            used = torch.zeros(self.codes, dtype=torch.bool)
            for h in heads:
                used[local[:, h]] = True
            idle[book] = torch.where(used, torch.zeros_like(idle[book]), idle[book] + 1)
            dead = (idle[book] >= after).nonzero().flatten()
            if len(dead):
                h = heads[0] if len(heads) == 1 else int(torch.randint(0, self.heads, ()))
                pick = torch.randint(0, len(slices), (len(dead),))
                cb.codebook.weight[dead] = slices[pick, h]
                idle[book][dead] = 0
                restarted += len(dead)
        return restarted

    def lookup(self, ids):
        """ids [B, R, h] (offset) → normalised codes [B, R, h·d]."""
        books = self.normalized_codes().reshape(-1, self.dim)
        return books[ids].reshape(ids.shape[0], ids.shape[1], -1)


class M2Tok(nn.Module):
    def __init__(self, c: M2TokConfig = M2TokConfig()):
        super().__init__()
        self.config = c
        self.encoder = Encoder(c)
        self.quant_proj = nn.Sequential(*[ProcessLayer(a, b, c.attn_heads, c.rms_eps)
                                          for a, b in zip(c.quant_dims[:-1], c.quant_dims[1:])])
        self.quantizer = MultiHeadQuantizer(c.quant_heads, c.codes, c.code_dim, c.shared_codebook)
        self.post_quant_proj = nn.Sequential(*[ProcessLayer(a, b, c.attn_heads, c.rms_eps)
                                               for a, b in zip(c.post_quant_dims[:-1], c.post_quant_dims[1:])])
        self.decoder = Decoder(c)

    def latent(self, x):
        """x: [B, T, A] deltas → pre-quantization latent [B, R, h·d]."""
        z = self.encoder(x.transpose(1, 2)).transpose(1, 2)
        return self.quant_proj(z)

    def decode_latent(self, q):
        z = self.post_quant_proj(q)
        return self.decoder(z.transpose(1, 2)).transpose(1, 2)

    def forward(self, x):
        q, ids, vq_loss = self.quantizer(self.latent(x))
        return self.decode_latent(q), ids, vq_loss

    @torch.no_grad()
    def encode(self, x):
        """[B, T, A] → ids [B, R·h] (latent step first)."""
        _, ids, _ = self.quantizer(self.latent(x))
        return ids.reshape(ids.shape[0], -1)

    @torch.no_grad()
    def decode(self, ids):
        """ids [B, R·h] → [B, T, A]."""
        c = self.config
        return self.decode_latent(self.quantizer.lookup(ids.view(ids.shape[0], c.latent_steps, c.quant_heads)))


def to_deltas(chunk):
    """Absolute [.., T, A] → in-chunk deltas x[t] = a[t] − a[0]."""
    return chunk - chunk[..., :1, :]
