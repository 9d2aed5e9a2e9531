"""The two learned baseline tokenizers of SPEC §3, in PyTorch, with the same interface
as `M2Tok` (forward → (reconstruction, ids, vq loss); encode; decode) so one trainer and
one evaluation serve every row of the reconstruction table. Both see one arm's chunk of
in-chunk deltas, [B, T, A], as M²Tok does.

- `VqBet`: VQ-BET's tokenizer. MLP encoder over the flattened chunk (T·A → 128 → 128 →
  512), residual VQ with 2 layers, MLP decoder (512 → 128 → 128 → T·A).
- `VqVla`: VQ-VLA's tokenizer. Causal convolutional encoder over time (8 → 4 → 2 latent
  steps), residual VQ with 4 layers × 256 codes of dim 128 at every latent step, causal
  convolutional decoder.

Residual VQ here follows the common implementation these baselines use
(`vector_quantize_pytorch`): Euclidean nearest code per layer on the residual left by
the layers before it, codebooks updated by exponential moving averages (decay 0.99)
instead of a codebook loss, initialised from the first batch's residuals, and codes left
unused for `dead_after` steps re-seeded from the batch; the encoder gets the commitment
loss 0.25·mse(f, sg(q)). Ids are offset by layer·codes, as M²Tok offsets by head.
"""
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


class ResidualVQ(nn.Module):
    def __init__(self, layers, codes, dim, decay=0.99, dead_after=50):
        super().__init__()
        self.layers, self.codes, self.dim = layers, codes, dim
        self.decay, self.dead_after = decay, dead_after
        self.register_buffer("embed", torch.randn(layers, codes, dim))
        self.register_buffer("ema_sum", torch.zeros(layers, codes, dim))
        self.register_buffer("ema_count", torch.zeros(layers, codes))
        self.register_buffer("idle", torch.zeros(layers, codes))
        self.register_buffer("initialised", torch.zeros((), dtype=torch.bool))

    def _nearest(self, r, layer):
        e = self.embed[layer]
        d = r.pow(2).sum(-1, keepdim=True) - 2 * r @ e.T + e.pow(2).sum(-1)[None]
        return d.argmin(-1)

    @torch.no_grad()
    def _update(self, layer, r, idx):
        if not self.initialised:
            pick = torch.randint(0, len(r), (self.codes,))
            self.embed[layer] = r[pick]
            self.ema_sum[layer] = r[pick]
            self.ema_count[layer] = 1.0
            return
        onehot = F.one_hot(idx, self.codes).to(r.dtype)
        count = onehot.sum(0)
        self.ema_count[layer].mul_(self.decay).add_(count, alpha=1 - self.decay)
        self.ema_sum[layer].mul_(self.decay).add_(onehot.T @ r, alpha=1 - self.decay)
        n = self.ema_count[layer].sum()
        smoothed = (self.ema_count[layer] + 1e-5) / (n + self.codes * 1e-5) * n
        self.embed[layer] = self.ema_sum[layer] / smoothed[:, None]
        self.idle[layer] = torch.where(count > 0, torch.zeros_like(count), self.idle[layer] + 1)
        dead = self.idle[layer] >= self.dead_after
        if dead.any():
            pick = torch.randint(0, len(r), (int(dead.sum()),))
            self.embed[layer][dead] = r[pick]
            self.ema_sum[layer][dead] = r[pick]
            self.ema_count[layer][dead] = 1.0
            self.idle[layer][dead] = 0

    def forward(self, f):
        """f: [M, dim] → (quantized [M, dim] with straight-through, ids [M, layers], loss)."""
        residual = f.detach()
        q = torch.zeros_like(residual)
        ids = []
        for layer in range(self.layers):
            idx = self._nearest(residual, layer)
            if self.training:
                self._update(layer, residual, idx)
                idx = self._nearest(residual, layer)
            chosen = self.embed[layer][idx]
            q = q + chosen
            residual = residual - chosen
            ids.append(idx + layer * self.codes)
        if self.training:
            self.initialised.fill_(True)
        loss = 0.25 * F.mse_loss(f, q.detach())
        return f + (q - f).detach(), torch.stack(ids, -1), loss

    def lookup(self, ids):
        """ids [M, layers] (offset) → sum of the chosen codes [M, dim]."""
        return self.embed.reshape(-1, self.dim)[ids].sum(-2)


def mlp(sizes):
    layers = []
    for a, b in zip(sizes[:-1], sizes[1:]):
        layers += [nn.Linear(a, b), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


@dataclass
class VqBetConfig:
    action_dim: int = 7
    chunk_len: int = 8
    hidden: int = 128
    latent: int = 512
    rvq_layers: int = 2
    codes: int = 256

    @property
    def tokens_per_arm(self):
        return self.rvq_layers


class VqBet(nn.Module):
    def __init__(self, c: VqBetConfig = VqBetConfig()):
        super().__init__()
        self.config = c
        n = c.chunk_len * c.action_dim
        self.encoder = mlp([n, c.hidden, c.hidden, c.latent])
        self.quantizer = ResidualVQ(c.rvq_layers, c.codes, c.latent)
        self.decoder = mlp([c.latent, c.hidden, c.hidden, n])

    def forward(self, x):
        b = x.shape[0]
        q, ids, loss = self.quantizer(self.encoder(x.reshape(b, -1)))
        return self.decoder(q).view_as(x), ids, loss

    @torch.no_grad()
    def encode(self, x):
        return self.quantizer(self.encoder(x.reshape(x.shape[0], -1)))[1]

    @torch.no_grad()
    def decode(self, ids):
        c = self.config
        return self.decoder(self.quantizer.lookup(ids)).view(-1, c.chunk_len, c.action_dim)


class CausalConv1d(nn.Conv1d):
    """Conv1d that sees only the present and the past: all padding on the left."""

    def __init__(self, c_in, c_out, kernel, stride=1):
        super().__init__(c_in, c_out, kernel, stride)
        self.left = kernel - stride

    def forward(self, x):
        return super().forward(F.pad(x, (self.left, 0)))


class CausalResBlock(nn.Module):
    def __init__(self, width):
        super().__init__()
        self.conv1 = CausalConv1d(width, width, 3)
        self.conv2 = CausalConv1d(width, width, 1)

    def forward(self, x):
        return x + self.conv2(F.silu(self.conv1(F.silu(x))))


@dataclass
class VqVlaConfig:
    action_dim: int = 7
    chunk_len: int = 8
    hidden: int = 128
    down_blocks: int = 2
    rvq_layers: int = 4
    codes: int = 256

    @property
    def latent_steps(self):
        return self.chunk_len >> self.down_blocks

    @property
    def tokens_per_arm(self):
        return self.latent_steps * self.rvq_layers


class VqVla(nn.Module):
    def __init__(self, c: VqVlaConfig = VqVlaConfig()):
        super().__init__()
        self.config = c
        w = c.hidden
        enc = [CausalConv1d(c.action_dim, w, 3)]
        for _ in range(c.down_blocks):
            enc += [CausalResBlock(w), CausalConv1d(w, w, 4, stride=2)]
        enc += [CausalResBlock(w), CausalConv1d(w, w, 3)]
        self.encoder = nn.Sequential(*enc)
        self.quantizer = ResidualVQ(c.rvq_layers, c.codes, w)
        dec = [CausalConv1d(w, w, 3), CausalResBlock(w)]
        for _ in range(c.down_blocks):
            dec += [nn.Upsample(scale_factor=2, mode="nearest"), CausalConv1d(w, w, 3), CausalResBlock(w)]
        dec += [CausalConv1d(w, c.action_dim, 3)]
        self.decoder = nn.Sequential(*dec)

    def _latent(self, x):
        z = self.encoder(x.transpose(1, 2)).transpose(1, 2)  # [B, R, w]
        return z.reshape(-1, z.shape[-1])

    def forward(self, x):
        b, c = x.shape[0], self.config
        q, ids, loss = self.quantizer(self._latent(x))
        recon = self.decoder(q.view(b, c.latent_steps, -1).transpose(1, 2)).transpose(1, 2)
        return recon, ids.view(b, -1), loss

    @torch.no_grad()
    def encode(self, x):
        return self.quantizer(self._latent(x))[1].view(x.shape[0], -1)

    @torch.no_grad()
    def decode(self, ids):
        c = self.config
        b = ids.shape[0]
        q = self.quantizer.lookup(ids.view(b * c.latent_steps, c.rvq_layers))
        return self.decoder(q.view(b, c.latent_steps, -1).transpose(1, 2)).transpose(1, 2)
