"""The trainer's A3C update in PyTorch-Python, for the ratio in
docs/performance.md (run by trainer/benches/a3c_update.sh beside
`lkmrl-train bench --update-only`).

Same network (actor 12->64->32->3, critic 12->64->32->1, ReLU, inputs
normalised), same loss (policy gradient on detached advantages, entropy
bonus 0.01, value loss 0.5 * squared error, both divided by n = 10), same
update (global-norm clipping at 5 per network, Adam lr 1e-4, betas 0.9 /
0.999, eps 1e-8), one thread. Batches of observations drawn uniformly in
the scenario's ranges (the cost does not depend on the values). Prints one
JSON line per batch size: the median µs of 7 runs of 500 updates, for the
gradient alone and for the whole update.
"""

from __future__ import annotations

import argparse
import json
import time

import torch
from torch import nn


def mlp(outputs: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(12, 64), nn.ReLU(), nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, outputs))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", default="10,40,640", help="batch sizes, comma separated")
    ap.add_argument("--iters", type=int, default=500)
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(1)
    actor, critic = mlp(3), mlp(1)
    opt_a = torch.optim.Adam(actor.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8)
    opt_c = torch.optim.Adam(critic.parameters(), lr=1e-4, betas=(0.9, 0.999), eps=1e-8)
    mean = torch.tensor([30.0, 5.0, 8.0, 0.8, 0.0, 0.0] * 2)
    std = torch.tensor([17.0, 3.0, 4.0, 0.8, 0.8, 0.8] * 2)
    entropy_coef, value_coef, n_steps, max_norm = 0.01, 0.5, 10, 5.0

    for rows in (int(r) for r in args.rows.split(",")):
        obs = torch.rand(rows, 12) * std * 2 + mean - std
        actions = torch.tensor([i % 3 for i in range(rows)]).unsqueeze(1)
        returns = torch.rand(rows)

        def gradient() -> None:
            actor.zero_grad(set_to_none=True)
            critic.zero_grad(set_to_none=True)
            x = (obs - mean) / std
            logp = actor(x).log_softmax(-1)
            entropy = -(logp.exp() * logp).sum(-1)
            logp_a = logp.gather(1, actions).squeeze(1)
            values = critic(x).squeeze(-1)
            advantage = (returns - values).detach()
            actor_loss = (-(logp_a * advantage) - entropy * entropy_coef).sum() / n_steps
            critic_loss = (returns - values).square().sum() * (0.5 * value_coef / n_steps)
            (actor_loss + critic_loss).backward()

        def update() -> None:
            gradient()
            nn.utils.clip_grad_norm_(actor.parameters(), max_norm)
            nn.utils.clip_grad_norm_(critic.parameters(), max_norm)
            opt_a.step()
            opt_c.step()

        def median_us(f) -> float:
            samples = []
            for _ in range(args.runs):
                t = time.perf_counter()
                for _ in range(args.iters):
                    f()
                samples.append((time.perf_counter() - t) * 1e6 / args.iters)
            return sorted(samples)[len(samples) // 2]

        median_us(update)  # warm-up
        print(json.dumps({"rows": rows, "gradient_us": median_us(gradient), "update_us": median_us(update)}))


if __name__ == "__main__":
    main()
