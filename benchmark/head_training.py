"""The PyTorch anchor of benchmark/head_training.sh: the angle-robust navigator's head written as
a PyTorch user would write it (nn.Linear, nn.LayerNorm, scaled_dot_product_attention with a
causal mask and dropout, GELU, Hardtanh), the same sizes as uavnav's Config::paper, trained one
step at a time with torch.optim.AdamW on a batch of cached features. Prints one line of
`key value` pairs with the median step time (the upper one of an even count), like benchmark/head_training.rs.

    python head_training.py THREADS STEPS BATCH EXPECTED_PARAMETERS
"""

import math
import sys
import time

import torch
from torch import nn
from torch.nn import functional as F

FEATURES, WIDTH, DEPTH, HEADS, FFN, TOKENS, CLASSES, DROPOUT = 1280, 512, 4, 8, 1024, 6, 100, 0.1


class Layer(nn.Module):
    def __init__(self):
        super().__init__()
        self.ln1 = nn.LayerNorm(WIDTH)
        self.qkv = nn.Linear(WIDTH, 3 * WIDTH)
        self.out = nn.Linear(WIDTH, WIDTH)
        self.ln2 = nn.LayerNorm(WIDTH)
        self.up = nn.Linear(WIDTH, FFN)
        self.down = nn.Linear(FFN, WIDTH)
        self.drop = nn.Dropout(DROPOUT)

    def forward(self, x):
        b, t, w = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, HEADS, w // HEADS).permute(2, 0, 3, 1, 4)
        mixed = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=DROPOUT if self.training else 0.0)
        x = x + self.drop(self.out(mixed.transpose(1, 2).reshape(b, t, w)))
        return x + self.drop(self.down(F.gelu(self.up(self.ln2(x)))))


class Navigator(nn.Module):
    def __init__(self):
        super().__init__()
        self.register_buffer("input_mean", torch.zeros(FEATURES))
        self.register_buffer("input_scale", torch.ones(FEATURES))
        self.image_proj = nn.Linear(FEATURES, WIDTH)
        self.displacement_proj = nn.Linear(2, WIDTH)
        self.token = nn.Linear(2 * WIDTH, WIDTH)
        self.positions = nn.Parameter(0.02 * torch.randn(TOKENS, WIDTH))
        self.layers = nn.ModuleList(Layer() for _ in range(DEPTH))
        self.drop = nn.Dropout(DROPOUT)
        self.angle = nn.Sequential(
            nn.LayerNorm(WIDTH), nn.Hardtanh(), nn.Linear(WIDTH, 256), nn.Hardtanh(), nn.Linear(256, 256), nn.GELU(),
            nn.Linear(256, 2))
        self.current = nn.Sequential(nn.LayerNorm(WIDTH), nn.Linear(WIDTH, WIDTH), nn.GELU(), nn.Linear(WIDTH, CLASSES))
        self.next = nn.Sequential(nn.LayerNorm(WIDTH), nn.Linear(WIDTH, WIDTH), nn.GELU(), nn.Linear(WIDTH, CLASSES))
        self.log_vars = nn.Parameter(torch.zeros(3))

    def forward(self, features, moves):
        image = self.image_proj((features - self.input_mean) * self.input_scale)
        x = self.token(torch.cat([image, self.displacement_proj(moves)], -1)) + self.positions
        x = self.drop(x)
        for layer in self.layers:
            x = layer(x)
        last = x[:, -1]
        return self.angle(last), self.current(last), self.next(last)

    def loss(self, outputs, angle, current, nxt):
        a, c, n = outputs
        terms = [((a - angle) ** 2).sum(1).mean(), F.cross_entropy(c, current), F.cross_entropy(n, nxt)]
        return sum(torch.exp(-s) * term + s for s, term in zip(self.log_vars, terms))


def main():
    threads, steps, batch, expected = (int(v) for v in sys.argv[1:5])
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    model = Navigator()
    parameters = sum(p.numel() for p in model.parameters())
    if parameters != expected:
        sys.exit(f"head_training.py: the PyTorch model has {parameters} parameters, uavnav's {expected}")
    optimiser = torch.optim.AdamW(model.parameters(), lr=1e-4, weight_decay=0.1)
    features = 3 * torch.rand(batch, TOKENS, FEATURES)
    moves = 8 * torch.rand(batch, TOKENS, 2) - 4
    turn = 2 * math.pi * torch.rand(batch)
    angle = torch.stack([turn.sin(), turn.cos()], 1)
    current = torch.randint(0, CLASSES, (batch,))
    nxt = torch.randint(0, CLASSES, (batch,))
    model.train()
    times = []
    for _ in range(steps + 2):
        started = time.perf_counter()
        optimiser.zero_grad(set_to_none=True)
        loss = model.loss(model(features, moves), angle, current, nxt)
        loss.backward()
        optimiser.step()
        times.append(1e3 * (time.perf_counter() - started))
    print(f"impl pytorch-{torch.__version__} threads {threads} batch {batch} distinct_frames {batch * TOKENS} "
          f"parameters {parameters} step_ms {sorted(times[2:])[len(times[2:]) // 2]:.1f}")


if __name__ == "__main__":
    main()
