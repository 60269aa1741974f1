#!/usr/bin/env python3
"""PyTorch counterpart of `latentdrive perception bench --json`.

The same encoder–decoder as perception/src/model.rs (no skip connections): encoder layers
1–15 (conv 4/2/1 ×5 with BatchNorm after the 2nd..5th, LeakyReLU 0.2, then conv 4/1/0 to 64),
decoder from layer 16 (convT 4/1/0 to 4×4, convT 4/2/1 up to 128×128×13, BatchNorm and
LeakyReLU between). Measures encoder forward ms/image at batch 1 and 16 and the seconds of one
training step (weighted cross-entropy, Adam) at batch 16, for each width preset, in every
variant PyTorch offers for it, and reports the best beside them (a peer at its best):
inference under `no_grad` or `inference_mode`, contiguous or `channels_last`, BatchNorm folded
into the convolutions as LatentDrive folds it, and `torch.compile` of the folded encoder; the
training step eager or compiled whole (forward, loss, backward, Adam(foreach)), contiguous or
`channels_last`. Each variant: three untimed calls, then as many timed ones as
`latentdrive perception bench` makes (40 at batch 1, 8 at batch 16, 3 training steps, after the
same three warm-ups), or more with --reps / --min-seconds. Prints one JSON object. Not run by CI. To run it:

    pip install torch
    OMP_WAIT_POLICY=PASSIVE python3 bench/perception_torch.py [--threads 2] [--presets tiny,slim,full]

It can also load a LatentDrive encoder export (`--encoder models/encoder-default`) and print
its latents for a gray image, to check that encoder.safetensors loads in PyTorch
(`pip install safetensors`).
"""

import argparse
import copy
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


def timed(f, reps, min_seconds):
    """Seconds per call of `f`: three untimed calls, then at least `reps` calls and `min_seconds`."""
    for _ in range(3):
        f()
    n, t = 0, time.perf_counter()
    while n < reps or time.perf_counter() - t < min_seconds:
        f()
        n += 1
    return (time.perf_counter() - t) / n


def fused_for_inference(enc):
    """A copy of `enc` (eval mode) with each BatchNorm folded into the convolution before it, as
    LatentDrive's inference path does."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    f = copy.deepcopy(enc).eval()
    for k in range(4):
        f.convs[k + 1] = fuse_conv_bn_eval(f.convs[k + 1], f.norms[k])
        f.norms[k] = nn.Identity()
    return f


def inference_variants(enc):
    """(name, module, input layout, grad mode) of every encoder-forward variant measured."""
    enc.eval()
    fused = fused_for_inference(enc)
    cl = torch.channels_last
    yield "no_grad", enc, torch.contiguous_format, torch.no_grad
    yield "inference_mode", enc, torch.contiguous_format, torch.inference_mode
    yield "inference_mode+channels_last", copy.deepcopy(enc).to(memory_format=cl), cl, torch.inference_mode
    yield "fused_bn+inference_mode", fused, torch.contiguous_format, torch.inference_mode
    yield "fused_bn+inference_mode+channels_last", copy.deepcopy(fused).to(memory_format=cl), cl, torch.inference_mode
    yield "fused_bn+compiled", torch.compile(copy.deepcopy(fused)), torch.contiguous_format, torch.inference_mode


def bench_inference(enc, reps, min_seconds):
    x1, x16 = torch.rand(1, 3, 128, 128) * 2 - 1, torch.rand(16, 3, 128, 128) * 2 - 1
    rows = []
    for name, module, layout, mode in inference_variants(enc):
        a, b = x1.contiguous(memory_format=layout), x16.contiguous(memory_format=layout)
        try:
            with mode():
                b1 = timed(lambda: module(a), reps * 5, min_seconds)
                b16 = timed(lambda: module(b), reps, min_seconds)
            rows.append({"variant": name, "ms_per_image_batch1": b1 * 1e3, "ms_per_image_batch16": b16 * 1e3 / 16})
        except Exception as e:  # a variant this torch cannot run
            rows.append({"variant": name, "error": f"{type(e).__name__}: {e}"[:300]})
    return rows


def bench_training(w, reps, min_seconds):
    """Seconds of one training step (weighted cross-entropy, Adam) at batch 16, per variant."""
    x16 = torch.rand(16, 3, 128, 128) * 2 - 1
    labels = torch.randint(0, 13, (16, 128, 128))
    weights = torch.full((13,), 1 / 13)
    rows = []
    for name in ["eager", "eager+channels_last", "compiled", "compiled+channels_last"]:
        torch.manual_seed(0)
        enc, dec = Encoder(w).train(), Decoder(w).train()
        layout = torch.channels_last if "channels_last" in name else torch.contiguous_format
        enc, dec = enc.to(memory_format=layout), dec.to(memory_format=layout)
        x = x16.contiguous(memory_format=layout)
        opt = torch.optim.Adam(list(enc.parameters()) + list(dec.parameters()), lr=1e-3, foreach=True)

        def step():
            opt.zero_grad(set_to_none=False)
            loss = nn.functional.cross_entropy(dec(enc(x)), labels, weight=weights)
            loss.backward()
            opt.step()
            return loss.detach()

        # The whole step compiled: forward, loss, backward and the optimizer step.
        f = torch.compile(step) if name.startswith("compiled") else step
        try:
            rows.append({"variant": name, "seconds_batch16": timed(f, max(1, reps * 3 // 8), min_seconds)})
        except Exception as e:
            rows.append({"variant": name, "error": f"{type(e).__name__}: {e}"[:300]})
    return rows


def best(rows, key):
    ran = [r for r in rows if key in r]
    return min(ran, key=lambda r: r[key]) if ran else None


def bench(name, reps, min_seconds):
    w = PRESETS[name]
    inference = bench_inference(Encoder(w), reps, min_seconds)
    training = bench_training(w, reps, min_seconds)
    b1, b16, tr = best(inference, "ms_per_image_batch1"), best(inference, "ms_per_image_batch16"), best(training, "seconds_batch16")
    return {
        "widths": list(w),
        "encode_ms_per_image_batch1": b1 and b1["ms_per_image_batch1"],
        "encode_ms_per_image_batch16": b16 and b16["ms_per_image_batch16"],
        "train_step_seconds_batch16": tr and tr["seconds_batch16"],
        "best_variants": {"batch1": b1 and b1["variant"], "batch16": b16 and b16["variant"], "train": tr and tr["variant"]},
        "inference": inference,
        "training": training,
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--presets", default="tiny,slim,full")
    p.add_argument("--reps", type=int, default=8,
                   help="timed calls per variant: 5× this at batch 1, this at batch 16, 3/8 of it for the training step "
                        "(the default: `latentdrive perception bench`'s 40, 8 and 3)")
    p.add_argument("--min-seconds", type=float, default=0.0, help="and each variant timed at least this long")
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
    out = {"framework": "torch", "torch": torch.__version__, "threads": a.threads, "presets": {n: bench(n, a.reps, a.min_seconds) for n in a.presets.split(",")}}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
