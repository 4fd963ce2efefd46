"""Per-update wall time of CAPO vs CPO vs TRPO (and PG, PPO-Lag) on the same batch and policy.

CAPO's step (paper Algorithm 1) needs the gradients ``g``, ``p``, one Fisher-vector product for
``g^T F g`` (eq. 17) and a small QP (eq. 20); CPO needs two conjugate-gradient solves (``H^{-1} g``,
``H^{-1} b``, ~10 Fisher-vector products each) and a line search; TRPO one CG solve and a line search.
Every algorithm updates the same policy from the same parameters on the same batch, repeated;
the median counts. Writes ``update_cost.md`` and ``update_cost.json``.

Examples:
    >>> from capo_rl.benchmarks.speed.update_cost_bench import make_policy, parameter_count
    >>> parameter_count(make_policy(obs_dim=16, hidden=(96, 96)))
    11140
"""

from __future__ import annotations

import argparse
import copy
import json
import statistics
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict

from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import CAPOLoss, CPOLoss, PGLoss, PPOLagLoss, TRPOLoss

OBS_DIM = 16  # observation size of the synthetic task
ACTION_DIM = 2  # action size
HIDDEN = (96, 96)  # two hidden layers: 11,140 parameters, the d ~ 1e4 of the issue
TRAJECTORIES = 5  # I, paper Sec. VI-B
HORIZON = 100  # T steps per trajectory
REPEATS = 7  # timed updates per algorithm (median reported)
COST_LIMIT = 0.5  # binding for the synthetic cost below, so CAPO and CPO both use the constraint


def make_policy(obs_dim: int = OBS_DIM, hidden: Sequence[int] = HIDDEN) -> GaussianPolicy:
    """The benchmark's policy: a ReLU MLP mean and a learned log-std."""
    return GaussianPolicy(obs_dim=obs_dim, action_dim=ACTION_DIM, hidden=hidden, init_mean=0.0, init_std=0.5)


def parameter_count(policy: torch.nn.Module) -> int:
    """Trainable parameters ``d``."""
    return sum(p.numel() for p in policy.parameters() if p.requires_grad)


def make_batch(policy: GaussianPolicy, seed: int = 0) -> TensorDict:
    """An ``[I, T]`` batch: random observations, actions from the policy, reward and cost from the actions."""
    gen = torch.Generator().manual_seed(seed)
    obs = torch.randn(TRAJECTORIES, HORIZON, OBS_DIM, generator=gen)
    torch.manual_seed(seed)
    with torch.no_grad():
        td = policy(TensorDict({"observation": obs}, batch_size=[TRAJECTORIES, HORIZON]))
    a = td["action"]
    reward = -(a - 1.0).pow(2).sum(-1, keepdim=True)  # best action 1 per dimension
    cost = a.abs().mean(-1, keepdim=True)  # effort
    td["next"] = TensorDict({"reward": reward, "cost": cost}, batch_size=[TRAJECTORIES, HORIZON])
    return td


def algorithms(policy: GaussianPolicy) -> dict[str, Callable[[], torch.nn.Module]]:
    """Each algorithm's loss on (a copy of) the same policy, at its defaults."""
    return {
        "capo (paper schedule)": lambda p: CAPOLoss(p, cost_limit=COST_LIMIT, schedule="paper"),
        "capo (converged)": lambda p: CAPOLoss(p, cost_limit=COST_LIMIT, schedule="converged"),
        "cpo": lambda p: CPOLoss(p, cost_limit=COST_LIMIT),
        "trpo": lambda p: TRPOLoss(p),
        "pg": lambda p: PGLoss(p),
        "ppo_lag (10 Adam epochs)": lambda p: PPOLagLoss(p, cost_limit=COST_LIMIT),
    }


def time_update(make_loss, policy: GaussianPolicy, batch: TensorDict) -> float:
    """Wall time of one update from ``policy``'s parameters (on a copy, so every run starts alike)."""
    loss = make_loss(copy.deepcopy(policy))
    start = time.perf_counter()
    loss.step(batch)
    return time.perf_counter() - start


def run(out: str | Path, repeats: int = REPEATS, threads: int | None = None) -> dict:
    """Time every algorithm and write the Markdown table and the JSON."""
    if threads:
        torch.set_num_threads(threads)
    policy = make_policy()
    batch = make_batch(policy)
    algos = algorithms(policy)
    for make in algos.values():  # warm-up: first calls pay for allocations and autograd set-up
        time_update(make, policy, batch)
    times: dict[str, list[float]] = {name: [] for name in algos}
    for _ in range(repeats):  # round-robin, so a burst of machine load hits every algorithm alike
        for name, make in algos.items():
            times[name].append(time_update(make, policy, batch))
    rows = {name: {"median_s": statistics.median(t), "times_s": t} for name, t in times.items()}
    capo, cpo = rows["capo (paper schedule)"]["median_s"], rows["cpo"]["median_s"]
    report = {"d": parameter_count(policy), "trajectories": TRAJECTORIES, "horizon": HORIZON,
              "torch_threads": torch.get_num_threads(), "rows": rows,
              "capo_over_cpo": capo / cpo, "capo_converged_over_cpo": rows["capo (converged)"]["median_s"] / cpo,
              "target": "CAPO <= 0.5x CPO", "target_met": capo / cpo <= 0.5}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "update_cost.json").write_text(json.dumps(report, indent=2))
    lines = [f"# Per-update wall time, d = {report['d']:,} parameters, I = {TRAJECTORIES} x T = {HORIZON} steps", "",
             f"torch {torch.__version__}, {report['torch_threads']} threads; median of {repeats} updates "
             "from the same parameters on the same batch (after one warm-up each, timed round-robin).", "",
             "| algorithm | median ms | x CPO |", "|---|---:|---:|"]
    lines += [f"| {n} | {r['median_s'] * 1e3:.1f} | {r['median_s'] / cpo:.2f} |" for n, r in rows.items()]
    lines += ["", f"CAPO (paper schedule) / CPO = {report['capo_over_cpo']:.2f} "
              f"(target <= 0.5: {'met' if report['target_met'] else 'NOT met'}).", ""]
    (out / "update_cost.md").write_text("\n".join(lines))
    return report


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m capo_rl.benchmarks.speed.update_cost_bench --out DIR``."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/update_cost", help="output folder (default: %(default)s)")
    parser.add_argument("--repeats", type=int, default=REPEATS, help="timed updates per algorithm")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats={args.repeats} must be >= 1")
    report = run(args.out, args.repeats, args.threads)
    print((Path(args.out) / "update_cost.md").read_text())
    return 0 if report else 1


if __name__ == "__main__":
    raise SystemExit(main())
