#!/usr/bin/env python3
"""PyTorch counterpart of `latentdrive perception bench --json`.

The same encoder–decoder as perception/src/model.rs (no skip connections): encoder layers
1–15 (conv 4/2/1 ×5 with BatchNorm after the 2nd..5th, LeakyReLU 0.2, then conv 4/1/0 to 64),
decoder from layer 16 (convT 4/1/0 to 4×4, convT 4/2/1 up to 128×128×13, BatchNorm and
LeakyReLU between). Measures encoder forward ms/image at batch 1 and 16 (eval mode, no grad)
and the seconds of one training step (weighted cross-entropy, Adam) at batch 16, for each
width preset. Prints one JSON object. Not run by CI. To run it:

    pip install torch
    OMP_WAIT_POLICY=PASSIVE python3 bench/perception_torch.py [--threads 2] [--presets tiny,slim,full]

It can also load a LatentDrive encoder export (`--encoder models/encoder-default`) and print
its latents for a gray image, to check that encoder.safetensors loads in PyTorch
(`pip install safetensors`).
"""

import argparse
import json
import time

import torch
from torch import nn

PRESETS = {"full": (64, 128, 256, 512, 512), "slim": (32, 64, 128, 256, 256), "tiny": (16, 32, 64, 128, 128)}


class Encoder(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.convs = nn.ModuleList([nn.Conv2d(3, w[0], 4, 2, 1)] + [nn.Conv2d(w[k], w[k + 1], 4, 2, 1) for k in range(4)])
        self.norms = nn.ModuleList([nn.BatchNorm2d(w[k + 1]) for k in range(4)])
        self.head = nn.Conv2d(w[4], 64, 4, 1, 0)

    def forward(self, x):
        x = nn.functional.leaky_relu(self.convs[0](x), 0.2)
        for conv, norm in zip(self.convs[1:], self.norms):
            x = nn.functional.leaky_relu(norm(conv(x)), 0.2)
        return self.head(x).flatten(1)


class Decoder(nn.Module):
    def __init__(self, w):
        super().__init__()
        self.head = nn.ConvTranspose2d(64, w[4], 4, 1, 0)
        self.ups = nn.ModuleList([nn.ConvTranspose2d(w[k + 1], w[k], 4, 2, 1) for k in reversed(range(4))] + [nn.ConvTranspose2d(w[0], 13, 4, 2, 1)])
        self.norms = nn.ModuleList([nn.BatchNorm2d(w[4])] + [nn.BatchNorm2d(w[k]) for k in reversed(range(4))])

    def forward(self, z):
        x = nn.functional.leaky_relu(self.norms[0](self.head(z.view(z.shape[0], 64, 1, 1))), 0.2)
        for k, conv in enumerate(self.ups):
            x = conv(x)
            if k < len(self.ups) - 1:
                x = nn.functional.leaky_relu(self.norms[k + 1](x), 0.2)
        return x


def per_call(reps, f):
    f()
    t = time.perf_counter()
    for _ in range(reps):
        f()
    return (time.perf_counter() - t) / reps


def bench(name, reps):
    w = PRESETS[name]
    enc, dec = Encoder(w), Decoder(w)
    x1, x16 = torch.rand(1, 3, 128, 128) * 2 - 1, torch.rand(16, 3, 128, 128) * 2 - 1
    enc.eval()
    with torch.no_grad():
        b1 = per_call(reps * 5, lambda: enc(x1))
        b16 = per_call(reps, lambda: enc(x16))
    enc.train()
    dec.train()
    opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=1e-3)
    labels = torch.randint(0, 13, (16, 128, 128))
    weights = torch.full((13,), 1 / 13)

    def step():
        opt.zero_grad()
        loss = nn.functional.cross_entropy(dec(enc(x16)), labels, weight=weights)
        loss.backward()
        opt.step()

    train = per_call(max(1, reps // 3), step)
    return {"widths": list(w), "encode_ms_per_image_batch1": b1 * 1e3, "encode_ms_per_image_batch16": b16 * 1e3 / 16, "train_step_seconds_batch16": train}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--presets", default="tiny,slim,full")
    p.add_argument("--reps", type=int, default=8)
    p.add_argument("--encoder", help="a LatentDrive model folder to load encoder.safetensors from")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    if a.encoder:
        from safetensors.torch import load_file
        manifest = json.load(open(f"{a.encoder}/manifest.json"))
        enc = Encoder(manifest["widths"])
        enc.load_state_dict(load_file(f"{a.encoder}/encoder.safetensors"), strict=False)
        enc.eval()
        with torch.no_grad():
            print(json.dumps({"latent_of_gray_image": enc(torch.zeros(1, 3, 128, 128)).flatten().tolist()[:8]}))
        return
    out = {"framework": "torch", "torch": torch.__version__, "threads": a.threads, "presets": {n: bench(n, a.reps) for n in a.presets.split(",")}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
