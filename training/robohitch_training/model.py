"""The RoboHitch policy (paper §V): a dynamic graph autoencoder (GAE) on the 20 disordered
keypoints, a convolutional autoencoder (CAE) on the RGB image, bidirectional cross-attention
(keypoints → image for picking, image → keypoints for placing), factored heads
P(i) P(θ | i) P(p | i, θ), and a done classifier.

Variants (ablations, paper Table IV): A keypoints only, B RGB only, C concatenation, D
cross-attention (the default).

Everything exports to ONNX (opset 17) at batch 1 with the interface of `ExportWrapper`: the
kNN graph is a dense masked neighbour choice (j is a neighbour of i when fewer than k other
points are closer, ties by index), so no TopK and no Gather; the selected pick and rotation are
one-hot masks from ArgMax.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

N_K = 20


@dataclass
class ModelConfig:
    variant: str = "D"  # A | B | C | D
    hidden: int = 64  # GAE hidden, attention QKV
    knn_k: int = 3
    message_steps: int = 2
    cae_channels: tuple = (32, 64, 128)
    image_scale: int = 4  # the 640×480 frame is averaged over scale×scale blocks in the graph
    rotation_bins: int = 13
    place_cells: tuple = (192, 152)  # W, H
    place_cell_px: float = 4.0
    place_origin_px: tuple = (-64.0, -64.0)
    heads: int = 4
    # Keypoint normalisation (base frame): (p − centre) / scale_m.
    kp_centre_m: tuple = (0.75, 0.25, 0.0)
    kp_scale_m: float = 0.25

    def to_json(self) -> dict:
        d = asdict(self)
        return {k: list(v) if isinstance(v, tuple) else v for k, v in d.items()}

    @staticmethod
    def from_json(d: dict) -> "ModelConfig":
        fields = ModelConfig.__dataclass_fields__
        unknown = set(d) - set(fields)
        if unknown:
            raise ValueError(f"unknown model config keys {sorted(unknown)}")
        return ModelConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})

    # Geometry derived from the above.
    @property
    def image_hw(self) -> tuple[int, int]:
        return 480 // self.image_scale, 640 // self.image_scale

    @property
    def token_hw(self) -> tuple[int, int]:
        h, w = self.image_hw
        return h // 8, w // 8

    @property
    def token_px(self) -> float:
        return 8.0 * self.image_scale

    @property
    def grid_hw(self) -> tuple[int, int]:
        """Place tokens (rows, cols); each decodes to 8×8 place cells."""
        w, h = self.place_cells
        return h // 8, w // 8

    @property
    def grid_offset(self) -> tuple[int, int]:
        """Where the image tokens sit in the place-token grid (rows, cols)."""
        # The token grid has the same pixel pitch as the image tokens when place_cell_px·8 ==
        # token_px; the image's first token starts at pixel 0.
        step = self.place_cell_px * 8
        return int(round(-self.place_origin_px[1] / step)), int(round(-self.place_origin_px[0] / step))

    def check(self) -> None:
        if self.variant not in ("A", "B", "C", "D"):
            raise ValueError(f"variant {self.variant!r} is not one of A, B, C, D")
        w, h = self.place_cells
        if w % 8 or h % 8:
            raise ValueError(f"place_cells {self.place_cells} must be multiples of 8 (3 transposed convs)")
        if abs(self.place_cell_px * 8 - self.token_px) > 1e-9:
            raise ValueError(f"place_cell_px {self.place_cell_px} × 8 must equal the image token pitch {self.token_px} px")
        gh, gw = self.grid_hw
        th, tw = self.token_hw
        oy, ox = self.grid_offset
        if oy < 0 or ox < 0 or oy + th > gh or ox + tw > gw:
            raise ValueError(f"the place grid {self.place_cells} at {self.place_origin_px} does not contain the image")
        for o, step in ((self.place_origin_px[0], ox), (self.place_origin_px[1], oy)):
            if abs(o + step * self.token_px) > 1e-6:
                raise ValueError(f"place_origin_px {self.place_origin_px} is not a whole number of tokens ({self.token_px} px) from the image corner")


def mlp(sizes: list[int], last_relu: bool = False) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def knn_mask(x: torch.Tensor, k: int) -> torch.Tensor:
    """(B, N, D) → (B, N, N) bool: j is one of i's k nearest others (ties broken by index).

    Dense: rank_ij = #{l ≠ i : d_il < d_ij or (d_il = d_ij and l < j)}; neighbour iff rank < k.
    Exactly permutation-equivariant for distinct distances, and exports without TopK."""
    n = x.shape[1]
    d = ((x.unsqueeze(2) - x.unsqueeze(1)) ** 2).sum(-1)  # (B, N, N)
    idx = torch.arange(n, device=x.device)
    eye = idx.view(n, 1) == idx.view(1, n)
    big = torch.full_like(d, 1e9)
    d = torch.where(eye.unsqueeze(0), big, d)
    dl = d.unsqueeze(3)  # (B, i, l, 1)
    dj = d.unsqueeze(2)  # (B, i, 1, j)
    before = (dl < dj) | ((dl == dj) & (idx.view(1, 1, n, 1) < idx.view(1, 1, 1, n)))
    rank = before.to(x.dtype).sum(2)  # (B, i, j)
    return (rank < k) & ~eye.unsqueeze(0)


class EdgeConv(nn.Module):
    """h_i' = h_i + max_{j ∈ kNN(i)} MLP(h_i ‖ h_j − h_i) (2 hidden layers of 64)."""

    def __init__(self, h: int):
        super().__init__()
        self.mlp = mlp([2 * h, h, h, h])

    def forward(self, h: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        n = h.shape[1]
        hi = h.unsqueeze(2).expand(-1, -1, n, -1)
        hj = h.unsqueeze(1).expand(-1, n, -1, -1)
        m = self.mlp(torch.cat([hi, hj - hi], dim=-1))  # (B, i, j, H)
        m = torch.where(mask.unsqueeze(-1), m, torch.full_like(m, -1e4))
        return h + m.max(dim=2).values


class GAE(nn.Module):
    """Dynamic graph autoencoder: encoder MLP → 2 EdgeConv steps (kNN k = 3 on positions, then on
    features: the graph is rebuilt per layer) → per-keypoint features f_pt (B, 20, 64). The
    decoder (pretraining) reconstructs the set from the pooled code (Chamfer loss)."""

    def __init__(self, c: ModelConfig):
        super().__init__()
        h = c.hidden
        self.k = c.knn_k
        self.enc = mlp([5, h, h])
        self.steps = nn.ModuleList([EdgeConv(h) for _ in range(c.message_steps)])
        self.dec = mlp([h, h, N_K * 5])

    def forward(self, nodes: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        h = self.enc(nodes)
        for s, layer in enumerate(self.steps):
            mask = knn_mask(pos if s == 0 else h, self.k)
            h = layer(h, mask)
        return h

    def reconstruct(self, f: torch.Tensor) -> torch.Tensor:
        return self.dec(f.max(dim=1).values).view(-1, N_K, 5)


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    d = ((a.unsqueeze(2) - b.unsqueeze(1)) ** 2).sum(-1)
    return d.min(2).values.mean() + d.min(1).values.mean()


class CAE(nn.Module):
    """Convolutional autoencoder: 3 stride-2 3×3 convs 32→64→128 (f_rgb: (B, 128, H/8, W/8)),
    3 transposed convs 64→32→3 back to the image (pretraining)."""

    def __init__(self, c: ModelConfig):
        super().__init__()
        c1, c2, c3 = c.cae_channels
        self.enc = nn.Sequential(
            nn.Conv2d(3, c1, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(c1, c2, 3, 2, 1), nn.ReLU(),
            nn.Conv2d(c2, c3, 3, 2, 1), nn.ReLU(),
        )
        self.dec = nn.Sequential(
            nn.ConvTranspose2d(c3, c2, 3, 2, 1, output_padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c2, c1, 3, 2, 1, output_padding=1), nn.ReLU(),
            nn.ConvTranspose2d(c1, 3, 3, 2, 1, output_padding=1), nn.Sigmoid(),
        )

    def forward(self, img: torch.Tensor) -> torch.Tensor:
        return self.enc(img)


class CrossAttention(nn.Module):
    """Queries attend to keys/values (QKV 64), then a residual feed-forward block."""

    def __init__(self, h: int, heads: int):
        super().__init__()
        self.h, self.heads = h, heads
        self.q, self.k, self.v, self.o = nn.Linear(h, h), nn.Linear(h, h), nn.Linear(h, h), nn.Linear(h, h)
        self.n1, self.n2 = nn.LayerNorm(h), nn.LayerNorm(h)
        self.ff = mlp([h, 2 * h, h])

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        b, nq, h = x.shape
        nk = ctx.shape[1]
        dh = h // self.heads
        q = self.q(x).view(b, nq, self.heads, dh).transpose(1, 2)
        k = self.k(ctx).view(b, nk, self.heads, dh).transpose(1, 2)
        v = self.v(ctx).view(b, nk, self.heads, dh).transpose(1, 2)
        a = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(dh), dim=-1)
        y = (a @ v).transpose(1, 2).reshape(b, nq, h)
        x = self.n1(x + self.o(y))
        return self.n2(x + self.ff(x))


def sample_tokens(tokens: torch.Tensor, uv: torch.Tensor, c: ModelConfig) -> torch.Tensor:
    """Image tokens (B, T, H) at keypoint pixels (B, 20, 2): bilinear (tent) weights over the
    token grid, as a matmul (no GridSample, no Gather)."""
    th, tw = c.token_hw
    p = c.token_px
    ys = (torch.arange(th, dtype=uv.dtype, device=uv.device) + 0.5) * p
    xs = (torch.arange(tw, dtype=uv.dtype, device=uv.device) + 0.5) * p
    wy = F.relu(1.0 - (uv[..., 1:2] - ys.view(1, 1, th)).abs() / p)  # (B, 20, th)
    wx = F.relu(1.0 - (uv[..., 0:1] - xs.view(1, 1, tw)).abs() / p)  # (B, 20, tw)
    w = (wy.unsqueeze(3) * wx.unsqueeze(2)).reshape(uv.shape[0], uv.shape[1], th * tw)
    w = w / (w.sum(-1, keepdim=True) + 1e-6)
    return w @ tokens


class RoboHitchPolicy(nn.Module):
    def __init__(self, c: ModelConfig):
        super().__init__()
        c.check()
        self.c = c
        h = c.hidden
        nr = c.rotation_bins
        self.use_pt = c.variant in ("A", "C", "D")
        self.use_rgb = c.variant in ("B", "C", "D")
        self.register_buffer("kp_centre", torch.tensor(c.kp_centre_m, dtype=torch.float32))
        self.register_buffer("uv_centre", torch.tensor([320.0, 240.0]))
        if self.use_pt:
            self.gae = GAE(c)
        if self.use_rgb:
            self.cae = CAE(c)
            self.img_proj = nn.Linear(c.cae_channels[2], h)
        th, tw = c.token_hw
        gh, gw = c.grid_hw
        self.img_pos = nn.Parameter(torch.randn(1, th * tw, h) * 0.02)
        self.grid_pos = nn.Parameter(torch.randn(1, gh * gw, h) * 0.02)
        self.outside = nn.Parameter(torch.zeros(1, 1, h))
        self.uv_enc = mlp([2, h, h])
        if c.variant == "D":
            self.pt_to_rgb = CrossAttention(h, c.heads)
            self.rgb_to_pt = CrossAttention(h, c.heads)
        elif c.variant == "C":
            self.kp_fuse = mlp([2 * h, h, h])
            self.grid_fuse = mlp([2 * h, h, h])
        elif c.variant == "B":
            self.kp_fuse = mlp([2 * h, h, h])
            self.grid_fuse = mlp([h, h, h])
        else:  # A
            self.kp_fuse = mlp([h, h, h])
            self.grid_fuse = mlp([2 * h, h, h])
        self.pick_head = mlp([h, h, 1])
        self.rot_head = mlp([2 * h, h, h, nr])
        self.place_cond = mlp([h + nr, h, 2 * h])
        self.place_dec = nn.Sequential(
            nn.ConvTranspose2d(h, h, 3, 2, 1, output_padding=1), nn.ReLU(),
            nn.ConvTranspose2d(h, 32, 3, 2, 1, output_padding=1), nn.ReLU(),
            nn.ConvTranspose2d(32, 1, 3, 2, 1, output_padding=1),
        )
        self.done_head = mlp([2 * h, h, h, 1])

    # -- encoders ------------------------------------------------------------------------
    def node_features(self, kp: torch.Tensor, uv: torch.Tensor):
        pos = (kp - self.kp_centre) / self.c.kp_scale_m
        uvn = (uv - self.uv_centre) / 320.0
        return torch.cat([pos, uvn], dim=-1), pos, uvn

    def image_tokens(self, img: torch.Tensor):
        f = self.cae(img)  # (B, 128, th, tw)
        b = f.shape[0]
        t = f.flatten(2).transpose(1, 2)  # (B, T, 128)
        return self.img_proj(t) + self.img_pos, f

    def place_grid(self, img_tok: torch.Tensor | None, b: int) -> torch.Tensor:
        """Place tokens (B, gh·gw, H): the image tokens where the image is, a learned 'outside'
        token elsewhere, plus a position embedding."""
        c = self.c
        gh, gw = c.grid_hw
        th, tw = c.token_hw
        oy, ox = c.grid_offset
        h = c.hidden
        if img_tok is None:
            g = self.outside.expand(b, gh * gw, h)
        else:
            im = img_tok.transpose(1, 2).reshape(b, h, th, tw)
            im = F.pad(im, (ox, gw - tw - ox, oy, gh - th - oy))
            inside = F.pad(torch.ones(1, 1, th, tw, device=img_tok.device), (ox, gw - tw - ox, oy, gh - th - oy))
            out = self.outside.transpose(1, 2).reshape(1, h, 1, 1)
            g = (im + (1.0 - inside) * out).flatten(2).transpose(1, 2)
        return g + self.grid_pos

    def features(self, img: torch.Tensor, kp: torch.Tensor, uv: torch.Tensor):
        """→ keypoint tokens g_pt (B, 20, H), place tokens g_grid (B, G, H), pooled done input."""
        b = kp.shape[0]
        nodes, pos, uvn = self.node_features(kp, uv)
        f_pt = self.gae(nodes, pos) if self.use_pt else None
        if self.use_rgb:
            img_tok, _ = self.image_tokens(img)
        else:
            img_tok = None
        grid = self.place_grid(img_tok, b)
        v = self.c.variant
        if v == "D":
            g_pt = self.pt_to_rgb(f_pt, img_tok)
            g_grid = self.rgb_to_pt(grid, f_pt)
            pooled_img = img_tok.mean(1)
        elif v == "C":
            g_pt = self.kp_fuse(torch.cat([f_pt, sample_tokens(img_tok, uv, self.c)], -1))
            g_grid = self.grid_fuse(torch.cat([grid, f_pt.max(1).values.unsqueeze(1).expand_as(grid)], -1))
            pooled_img = img_tok.mean(1)
        elif v == "B":
            g_pt = self.kp_fuse(torch.cat([sample_tokens(img_tok, uv, self.c), self.uv_enc(uvn)], -1))
            g_grid = self.grid_fuse(grid)
            pooled_img = img_tok.mean(1)
        else:  # A
            g_pt = self.kp_fuse(f_pt)
            g_grid = self.grid_fuse(torch.cat([grid, f_pt.max(1).values.unsqueeze(1).expand_as(grid)], -1))
            pooled_img = f_pt.mean(1)
        done_in = torch.cat([pooled_img, g_pt.max(1).values], -1)
        return g_pt, g_grid, done_in

    # -- heads ---------------------------------------------------------------------------
    def heads(self, g_pt, g_grid, done_in, pick_onehot: torch.Tensor | None, rot_onehot: torch.Tensor | None):
        """Pick logits (B, 20); rotation logits (B, N_r) for the pick `pick_onehot` (the
        arg-max pick when None); place logits (B, H, W) for that pick and `rot_onehot` (the
        arg-max rotation when None); done logit (B,)."""
        c = self.c
        pick_logits = self.pick_head(g_pt).squeeze(-1)
        if pick_onehot is None:
            pick_onehot = F.one_hot(pick_logits.argmax(-1), N_K).to(g_pt.dtype)
        picked = (pick_onehot.unsqueeze(-1) * g_pt).sum(1)  # (B, H)
        rot_logits = self.rot_head(torch.cat([picked, g_pt.max(1).values], -1))
        if rot_onehot is None:
            rot_onehot = F.one_hot(rot_logits.argmax(-1), c.rotation_bins).to(g_pt.dtype)
        film = self.place_cond(torch.cat([picked, rot_onehot], -1))
        gamma, beta = film[:, : c.hidden], film[:, c.hidden :]
        g = g_grid * (1.0 + gamma.unsqueeze(1)) + beta.unsqueeze(1)
        gh, gw = c.grid_hw
        b = g.shape[0]
        g = g.transpose(1, 2).reshape(b, c.hidden, gh, gw)
        place_logits = self.place_dec(g).squeeze(1)  # (B, 8gh, 8gw)
        done_logit = self.done_head(done_in).squeeze(-1)
        return pick_logits, rot_logits, place_logits, done_logit

    def forward(self, img, kp, uv, pick_onehot=None, rot_onehot=None):
        g_pt, g_grid, done_in = self.features(img, kp, uv)
        return self.heads(g_pt, g_grid, done_in, pick_onehot, rot_onehot)


class ExportWrapper(nn.Module):
    """The ONNX interface: `rgb` uint8 [1, 480, 640, 3] as recorded, `keypoints` float32
    [1, 20, 3] (base frame, m), `keypoint_uv` float32 [1, 20, 2] (px) → `pick_logits` [1, 20],
    `rotation_logits` [1, N_r] (for the arg-max pick), `place_logits` [1, H, W] (for the arg-max
    pick and rotation), `done_logit` [1]. The image is averaged over scale×scale blocks inside."""

    def __init__(self, policy: RoboHitchPolicy):
        super().__init__()
        self.policy = policy

    def forward(self, rgb: torch.Tensor, keypoints: torch.Tensor, keypoint_uv: torch.Tensor):
        s = self.policy.c.image_scale
        img = rgb.to(torch.float32).permute(0, 3, 1, 2) / 255.0
        img = F.avg_pool2d(img, s, s)
        pick, rot, place, done = self.policy(img, keypoints, keypoint_uv)
        # An input a variant does not use (A: the image, B: the positions) enters as an exact
        # zero (finite inputs), so every variant has the same ONNX interface.
        if not self.policy.use_rgb:
            done = done + 0.0 * img.mean()
        if not self.policy.use_pt:
            done = done + 0.0 * keypoints.mean()
        return pick, rot, place, done
