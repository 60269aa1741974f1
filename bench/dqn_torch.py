#!/usr/bin/env python3
"""PyTorch counterpart of `cargo bench -p latentdrive-learner --bench learner`.

The same DQN update as learner/src/dqn.rs: the MLP 64-100-50-25-15-8-3 (ReLU between
layers), a target network, loss mean(w * 0.5 * td^2) with td = y - Q(s, a) and
y = r + gamma^n * (1 - done) * max_a' Q_target(s', a'), Adam (lr 1e-3, eps 1e-5 as burn's
default), batch 512 of random finite transitions. Prints one JSON line per thread count:

    {"framework": "torch", "torch": "2.x", "threads": 1, "batch": 512, "updates_per_sec": ...}

Not run by CI. To run it:

    pip install torch          # the CPU wheel is enough:
                               # pip install torch --index-url https://download.pytorch.org/whl/cpu
    OMP_WAIT_POLICY=PASSIVE python3 bench/dqn_torch.py [--seconds 10] [--threads 1 2] [--clip 10] [--compile]

OMP_WAIT_POLICY=PASSIVE keeps idle OpenMP threads from spinning, which otherwise steals the
core from whatever else runs on a 2-core machine and skews the 1-thread figure. For the
fairest comparison run each thread count in its own process (`--threads 1`, then
`--threads 2`), as the Rust bench does.
"""

import argparse
import json
import time

import torch
from torch import nn

LATENT = 64
HIDDEN = [100, 50, 25, 15, 8]


def q_network(num_actions: int) -> nn.Sequential:
    widths = [LATENT, *HIDDEN, num_actions]
    layers = []
    for i, (d_in, d_out) in enumerate(zip(widths, widths[1:])):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(widths) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def random_batch(n: int, num_actions: int, gen: torch.Generator):
    states = torch.rand(n, LATENT, generator=gen) * 2 - 1
    next_states = torch.rand(n, LATENT, generator=gen) * 2 - 1
    actions = torch.randint(0, num_actions, (n,), generator=gen)
    rewards = torch.rand(n, generator=gen) * 2 - 1
    dones = (torch.rand(n, generator=gen) < 0.05).float()
    steps = torch.ones(n)
    weights = torch.ones(n)
    return states, actions, rewards, next_states, dones, steps, weights


def bench(threads: int, batch: int, seconds: float, gamma: float, num_actions: int,
          clip: float = 0.0, compile_: bool = False) -> dict:
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(1)
    q_net = q_network(num_actions)
    target = q_network(num_actions)
    target.load_state_dict(q_net.state_dict())
    optimizer = torch.optim.Adam(q_net.parameters(), lr=1e-3, eps=1e-5)
    states, actions, rewards, next_states, dones, steps, weights = random_batch(batch, num_actions, gen)

    def loss_and_td():
        with torch.no_grad():
            target_max, _ = target(next_states).max(dim=1)
            td_target = rewards + gamma**steps * target_max * (1 - dones)
        old_val = q_net(states).gather(1, actions.unsqueeze(1)).squeeze(1)
        td = td_target - old_val
        return (weights * 0.5 * td.square()).mean(), td

    # torch.compile of the forward and loss (the backward through AOTAutograd); the
    # optimizer step stays eager.
    compute = torch.compile(loss_and_td) if compile_ else loss_and_td

    def update() -> float:
        loss, td = compute()
        optimizer.zero_grad()
        loss.backward()
        if clip > 0:
            # As the learner's `max_grad_norm`: each parameter's gradient clipped on its own.
            for p in q_net.parameters():
                torch.nn.utils.clip_grad_norm_([p], clip)
        optimizer.step()
        # The learner reads the loss and |td| back every update; so does this.
        _ = td.detach().abs().tolist()
        return loss.item()

    for _ in range(3):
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
        "threads": threads,
        "batch": batch,
        "seconds": round(elapsed, 3),
        "clip": clip,
        "compile": compile_,
        "updates_per_sec": n / elapsed,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--batch", type=int, default=512)
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--gamma", type=float, default=0.999)
    p.add_argument("--actions", type=int, default=3)
    p.add_argument("--clip", type=float, default=0.0,
                   help="clip each parameter's gradient to this norm (the learner's default is 10)")
    p.add_argument("--compile", action="store_true", help="torch.compile the forward and loss")
    args = p.parse_args()
    for threads in args.threads:
        result = bench(threads, args.batch, args.seconds, args.gamma, args.actions, args.clip, args.compile)
        print(json.dumps(result), flush=True)


if __name__ == "__main__":
    main()
