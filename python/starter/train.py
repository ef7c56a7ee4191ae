#!/usr/bin/env python3
"""The starter kit's policy: a small angle regressor trained with PyTorch on CPU, exported as
an ONNX model file of the angle family (docs/submissions.md).

It looks at the current frame only and regresses the dataset's angle label (the direction to
the next point of the route), as (sin, cos). The contract's angle inputs are all declared, so
that a better model can use the history, the moves and the end frame without changing the
export.

    python3 python/starter/train.py out/quick out/starter/policy.onnx [--epochs 4]
"""
import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the checkout's python/ folder
import uavnav  # noqa: E402

HISTORY = 5


class AngleNet(nn.Module):
    """frames [1, K, 3, 180, 320] (RGB 0..255), end_frame, displacement -> heading (sin, cos)."""

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            nn.AvgPool2d(4),  # 45 x 80
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.BatchNorm2d(16), nn.ReLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.BatchNorm2d(32), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.BatchNorm2d(64), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.BatchNorm2d(64), nn.ReLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(),
        )
        self.head = nn.Linear(64, 2)

    def angle(self, image):
        return self.head(self.features(image / 255.0))

    def forward(self, frames, end_frame, displacement):
        out = self.angle(frames[:, -1])
        # The other inputs are part of the contract; this model does not use them.
        return out + 0.0 * (end_frame.mean() + displacement.mean())


def load(folder):
    import datasets

    datasets.disable_progress_bars()
    split = uavnav.load_dataset(folder, split="train")
    split = split.with_format("numpy", columns=["image", "angle_sin", "angle_cos"])
    images = np.stack([np.asarray(x, dtype=np.uint8) for x in split["image"]])
    targets = np.stack([split["angle_sin"], split["angle_cos"]], axis=1).astype(np.float32)
    return torch.from_numpy(images).permute(0, 3, 1, 2).float(), torch.from_numpy(targets)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("dataset")
    parser.add_argument("out")
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)
    started = time.time()
    images, targets = load(args.dataset)
    print(f"train: {len(images)} frames of {args.dataset} loaded in {time.time() - started:.1f} s", flush=True)
    model = AngleNet()
    optimiser = torch.optim.AdamW(model.parameters(), lr=2e-3, weight_decay=1e-4)
    trained = time.time()
    for epoch in range(args.epochs):
        order = torch.randperm(len(images))
        total, error = 0.0, 0.0
        model.train()
        for i in range(0, len(order), args.batch):
            batch = order[i:i + args.batch]
            out = model.angle(images[batch])
            loss = ((out - targets[batch]) ** 2).sum(1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += loss.item() * len(batch)
            with torch.no_grad():
                diff = torch.atan2(out[:, 0], out[:, 1]) - torch.atan2(targets[batch, 0], targets[batch, 1])
                error += torch.rad2deg(torch.atan2(torch.sin(diff), torch.cos(diff)).abs()).sum().item()
        print(f"epoch {epoch + 1}: loss {total / len(images):.4f}, mean angle error {error / len(images):.1f} deg", flush=True)
    seconds = time.time() - trained
    model.eval()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    inputs = (torch.zeros(1, HISTORY, 3, 180, 320), torch.zeros(1, 3, 180, 320), torch.zeros(1, HISTORY, 2))
    partial = out.with_suffix(".partial")
    torch.onnx.export(model, inputs, str(partial), input_names=["frames", "end_frame", "displacement"],
                      output_names=["heading"], opset_version=17, dynamo=False)
    partial.replace(out)
    print(f"train: {args.epochs} epochs in {seconds:.1f} s on {torch.get_num_threads()} threads; wrote {out}")


if __name__ == "__main__":
    main()
