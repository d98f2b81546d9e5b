"""How well a run's critics fit the transitions that end an episode, by outcome.

    python -m experiments.sac.critic_fit RUN_DIR [--recent 100000]
    python -m experiments.sac.critic_fit RUN_DIR --oversample 0.125 --updates 2000

The first form reads the checkpoint's agent replay and prints, for its newest ``--recent``
transitions that end in a collision (reward about -10) or in arrival (+10), the n-step
target and min(Q1, Q2). The second runs critic-only SAC updates from the checkpoint (the
actor frozen; DWA's replay at 64 of each batch of 128, as in rlpd.yaml), drawing
``--oversample`` of each batch from 80 % of the replay's collision-ending transitions,
and prints Q on the other 20 % (held out) as it goes: can the critics fit them at all?
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from services.policy.sac import SAC, SACConfig, soft_update

COLUMNS = ("obs", "act", "rew", "next_obs", "done", "discount")


def load(run: str) -> tuple[SAC, dict, dict | None]:
    cfg = json.load(open(f"{run}/config.json"))["sac"]
    d = torch.load(f"{run}/checkpoint.pt", weights_only=False)
    sac = SAC(d["buffer"]["obs"].shape[1], 3, SACConfig(**{k: v for k, v in cfg.items() if k in SACConfig.__dataclass_fields__}))
    sac.load_state_dict(d["agent"])
    return sac, d["buffer"], d.get("demo_buffer")


def q_of(sac: SAC, buf: dict, idx: torch.Tensor) -> torch.Tensor:
    sac.q1.eval(), sac.q2.eval()
    with torch.no_grad():
        q = torch.min(sac.q1(buf["obs"][idx], buf["act"][idx]), sac.q2(buf["obs"][idx], buf["act"][idx])).ravel()
    sac.q1.train(), sac.q2.train()
    return q


def ending(buf: dict, outcome: str) -> torch.Tensor:
    """Indices of the transitions that end an episode in ``outcome`` (collision or arrival)."""
    sign = buf["rew"] < -5 if outcome == "collision" else buf["rew"] > 5
    return torch.nonzero((buf["done"] > 0.5) & sign)[:, 0]


def fit(run: str, recent: int) -> None:
    sac, buf, _ = load(run)
    n, pos = len(buf["rew"]), int(buf["pos"])
    newest = torch.zeros(n, dtype=torch.bool)
    newest[torch.arange(pos - min(recent, n), pos) % n] = True
    for outcome in ("collision", "arrival"):
        idx = ending(buf, outcome)
        idx = idx[newest[idx]]
        if len(idx) == 0:
            print(f"{outcome}: none")
            continue
        q = q_of(sac, buf, idx).numpy()
        print(f"ending in {outcome}: {len(idx)} transitions, target {buf['rew'][idx].mean():.2f}, Q mean {q.mean():.2f}, "
              f"quartiles {np.percentile(q, [25, 50, 75]).round(2)}")


def oversample(run: str, share: float, updates: int) -> None:
    torch.manual_seed(0)
    sac, buf, demo = load(run)
    g = torch.Generator().manual_seed(0)
    col = ending(buf, "collision")
    col = col[torch.randperm(len(col), generator=g)]
    held, train = col[:len(col) // 5], col[len(col) // 5:]
    print(f"{len(col)} collision-ending transitions ({len(held)} held out): Q {q_of(sac, buf, held).mean():.2f}")
    b, kd, kf = 128, 64 if demo is not None else 0, int(round(share * 128))
    def rows(replay: dict, idx: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(replay[c][idx] for c in COLUMNS)  # one index for every column: whole transitions

    for u in range(1, updates + 1):
        parts = [rows(buf, torch.randint(0, len(buf["rew"]), (b - kd - kf,), generator=g))]
        if kd:
            parts.append(rows(demo, torch.randint(0, len(demo["rew"]), (kd,), generator=g)))
        if kf:
            parts.append(rows(buf, train[torch.randint(0, len(train), (kf,), generator=g)]))
        loss, _ = sac.critic_loss(tuple(torch.cat(cols) for cols in zip(*parts)))
        sac.opt_critic.zero_grad(set_to_none=True)
        loss.backward()
        sac.opt_critic.step()
        soft_update(sac.q1_t, sac.q1, sac.cfg.tau)
        soft_update(sac.q2_t, sac.q2, sac.cfg.tau)
        if u % max(updates // 4, 1) == 0:
            print(f"after {u} updates: held-out Q {q_of(sac, buf, held).mean():.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="a training run's directory (its checkpoint.pt)")
    ap.add_argument("--recent", type=int, default=100_000, help="the newest transitions to read")
    ap.add_argument("--oversample", type=float, default=None, metavar="SHARE",
                    help="run critic-only updates with this share of each batch from collision-ending transitions")
    ap.add_argument("--updates", type=int, default=2000)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    if args.oversample is None:
        fit(args.run, args.recent)
    else:
        oversample(args.run, args.oversample, args.updates)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
