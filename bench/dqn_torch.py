#!/usr/bin/env python3
"""PyTorch at its best on LatentDrive's DQN update, beside `latentdrive bench learner`.

The same update as learner/src/dqn.rs, batch 512 of random finite transitions:

- the paper's network 64-100-50-25-15-8-3 (`--preset paper`, the default), or the general
  setting's 69-100-50-25-15-8-5 (`--preset general`: the previous action one-hot in the input,
  Double DQN, Huber loss δ 1), ReLU between layers, and a target network;
- loss mean(w · ℓ(td)), td = y − Q(s, a), ℓ = ½td² (or Huber), y = r + γⁿ(1 − done)·V(s'),
  V the target's max (Double DQN: the target's value of the online network's greedy action);
- each parameter's gradient clipped to norm 10 on its own (the learner's `max_grad_norm`),
  then Adam (lr 1e-3, β 0.9 / 0.999, ε 1e-5);
- the |td| of every item read back each update (the learner returns them for priorities), as
  a NumPy view, not Python floats.

Every variant below runs in turn, and the best is reported beside them (a peer gets its best
configuration, not its default):

    eager-foreach   eager, Adam(foreach=True), clipping with torch._foreach_norm
    eager-fused     eager, Adam(fused=True) where this torch has it on CPU
    compiled        torch.compile of the whole step: forward, loss, backward, clipping and
                    the optimizer step (Adam(foreach=True) inside the compiled region)

Prints one JSON line per variant, then {"best": ...}. Not run by CI. To run it:

    pip install torch numpy
    OMP_WAIT_POLICY=PASSIVE python3 bench/dqn_torch.py [--preset general] [--threads 1] [--seconds 10]

Run it alternating with `LATENTDRIVE_BENCH_THREADS=1 latentdrive [--config config/general.toml]
bench learner` in one script on an otherwise idle machine, the same thread count on both sides
(OMP_WAIT_POLICY=PASSIVE keeps idle OpenMP threads from spinning on a 2-core machine).
"""

import argparse
import json
import time

import torch
from torch import nn

LATENT = 64
HIDDEN = [100, 50, 25, 15, 8]
PRESETS = {
    "paper": {"actions": 3, "prev_action": False, "double": False, "huber": False},
    "general": {"actions": 5, "prev_action": True, "double": True, "huber": True},
}


def q_network(d_in: int, num_actions: int) -> nn.Sequential:
    widths = [d_in, *HIDDEN, num_actions]
    layers = []
    for i, (a, b) in enumerate(zip(widths, widths[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def random_batch(n: int, d_in: int, num_actions: int, gen: torch.Generator):
    states = torch.rand(n, d_in, generator=gen) * 2 - 1
    next_states = torch.rand(n, d_in, generator=gen) * 2 - 1
    actions = torch.randint(0, num_actions, (n,), generator=gen)
    rewards = torch.rand(n, generator=gen) * 2 - 1
    dones = (torch.rand(n, generator=gen) < 0.05).float()
    discounts = 0.999 * (1 - dones)
    weights = torch.ones(n)
    return states, actions, rewards, next_states, discounts, weights


def make_step(q_net, target, optimizer, batch, preset, clip: float):
    states, actions, rewards, next_states, discounts, weights = batch
    params = list(q_net.parameters())

    def step():
        with torch.no_grad():
            target_q = target(next_states)
            if preset["double"]:
                greedy = q_net(next_states).argmax(dim=1, keepdim=True)
                v_next = target_q.gather(1, greedy).squeeze(1)
            else:
                v_next = target_q.max(dim=1).values
            y = rewards + discounts * v_next
        q = q_net(states).gather(1, actions.unsqueeze(1)).squeeze(1)
        td = y - q
        if preset["huber"]:
            per_item = torch.nn.functional.huber_loss(q, y, reduction="none", delta=1.0)
        else:
            per_item = 0.5 * td.square()
        loss = (weights * per_item).mean()
        optimizer.zero_grad(set_to_none=False)
        loss.backward()
        if clip > 0:
            # Each parameter's gradient clipped on its own (the learner's rule), in one
            # foreach call for the norms and one for the scaling.
            grads = [p.grad for p in params]
            norms = torch._foreach_norm(grads)
            scales = [torch.clamp(clip / (n + 1e-6), max=1.0) for n in norms]
            torch._foreach_mul_(grads, scales)
        optimizer.step()
        return loss.detach(), td.detach().abs()

    return step


def bench(variant: str, preset_name: str, threads: int, batch_size: int, seconds: float,
          clip: float) -> dict:
    preset = PRESETS[preset_name]
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    d_in = LATENT + (preset["actions"] if preset["prev_action"] else 0)
    q_net = q_network(d_in, preset["actions"])
    target = q_network(d_in, preset["actions"])
    target.load_state_dict(q_net.state_dict())
    kwargs = {"lr": 1e-3, "betas": (0.9, 0.999), "eps": 1e-5}
    if variant == "eager-fused":
        optimizer = torch.optim.Adam(q_net.parameters(), fused=True, **kwargs)
    else:
        optimizer = torch.optim.Adam(q_net.parameters(), foreach=True, **kwargs)
    step = make_step(q_net, target, optimizer, random_batch(batch_size, d_in, preset["actions"], gen),
                     preset, clip)
    if variant == "compiled":
        step = torch.compile(step)

    def update():
        loss, td_abs = step()
        _ = td_abs.numpy()
        return float(loss)

    # Warm-up: compilation and the allocator's first buffers, then as long again untimed.
    for _ in range(20):
        update()
    n = 0
    start = time.perf_counter()
    while n == 0 or time.perf_counter() - start < seconds:
        update()
        n += 1
    elapsed = time.perf_counter() - start
    return {
        "framework": "torch",
        "torch": torch.__version__,
        "variant": variant,
        "preset": preset_name,
        "threads": threads,
        "batch": batch_size,
        "clip": clip,
        "seconds": round(elapsed, 3),
        "updates_per_sec": n / elapsed,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", choices=sorted(PRESETS), default="paper")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--clip", type=float, default=10.0,
                   help="clip each parameter's gradient to this norm (the learner's max_grad_norm; 0: off)")
    p.add_argument("--variants", nargs="+", default=["eager-foreach", "eager-fused", "compiled"])
    args = p.parse_args()
    results = []
    for variant in args.variants:
        try:
            r = bench(variant, args.preset, args.threads, args.batch, args.seconds, args.clip)
        except Exception as e:  # a variant this torch cannot run (e.g. fused Adam on CPU)
            r = {"variant": variant, "error": f"{type(e).__name__}: {e}"[:300]}
        print(json.dumps(r), flush=True)
        results.append(r)
    ran = [r for r in results if "updates_per_sec" in r]
    if ran:
        best = max(ran, key=lambda r: r["updates_per_sec"])
        print(json.dumps({"best": best}), flush=True)


if __name__ == "__main__":
    main()
