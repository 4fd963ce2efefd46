"""Episode bookkeeping for fixed-size batches that cut episodes: the returns and costs of the episodes that ended.

With ``steps_per_iteration`` an episode may start in one batch and end in a later one (OmniSafe's
``steps_per_epoch`` works the same way). :class:`EpisodeTracker` carries each environment's running sums
from batch to batch and reports every episode when it ends, whole.

Examples:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> tracker = EpisodeTracker(num_envs=1, num_costs=1, gamma=0.5)
    >>> def batch(rewards, dones):  # one env, T steps, cost 1 on every step
    ...     T = len(rewards)
    ...     nxt = TensorDict({"reward": torch.tensor(rewards).reshape(T, 1), "cost": torch.ones(T, 1),
    ...                       "done": torch.tensor(dones).reshape(T, 1), "terminated": torch.tensor(dones).reshape(T, 1)},
    ...                      batch_size=[T])
    ...     return TensorDict({"next": nxt}, batch_size=[T])
    >>> tracker.update(batch([1.0, 2.0, 3.0], [False, False, False])).count  # nothing ended yet
    0
    >>> ended = tracker.update(batch([4.0, 5.0, 6.0], [True, False, True]))
    >>> ended.returns, ended.costs, ended.lengths  # 1+2+3+4 across the two batches, then 5+6
    ([10.0, 11.0], [[4.0], [2.0]], [4, 2])
    >>> ended.discounted_costs  # 1 + 0.5 + 0.25 + 0.125, each episode discounted from its own start
    [[1.875], [1.5]]
"""

from __future__ import annotations

import math
import statistics
from dataclasses import dataclass, field

import torch
from tensordict import TensorDictBase

from capo_rl.algos.env_factory import COST_KEY


def standard_error(values: list[float]) -> float | None:
    """The standard error of ``values``' mean, ``s / sqrt(n)`` with the sample standard deviation; ``None`` for n < 2.

    >>> standard_error([1.0, 3.0])  # s = sqrt(2), n = 2
    1.0
    >>> standard_error([4.0]) is None
    True
    """
    if len(values) < 2:
        return None
    return statistics.stdev(values) / math.sqrt(len(values))


def cost_column(name: str, key: str, cost_keys: tuple[str, ...]) -> str:
    """A metric row's column of cost ``key``: ``name`` with one cost key, ``name/key`` with several.

    >>> cost_column("cost_mean", "cost", ("cost",)), cost_column("cost_mean", "force", ("force", "speed"))
    ('cost_mean', 'cost_mean/force')
    """
    return name if len(cost_keys) == 1 else f"{name}/{key}"


def cost_columns(name: str, cost_keys: tuple[str, ...], report_keys: tuple[str, ...] = ()) -> list[str]:
    """``name``'s column for each constrained key (:func:`cost_column`), then ``name/key`` for each key that is
    only reported (``report_cost_keys``: always suffixed, so it never takes a constraint's column).

    >>> cost_columns("cost_mean", ("cost",), ("cost_hazards",))
    ['cost_mean', 'cost_mean/cost_hazards']
    """
    return [cost_column(name, key, cost_keys) for key in cost_keys] + [f"{name}/{key}" for key in report_keys]


@dataclass
class EndedEpisodes:
    """The episodes that ended in one batch: undiscounted returns, cost sums and discounted cost sums (one
    list per episode, one entry per cost key), lengths and whether each terminated (rather than hit the
    time limit)."""

    returns: list[float] = field(default_factory=list)
    costs: list[list[float]] = field(default_factory=list)
    discounted_costs: list[list[float]] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.returns)

    def stats(self, cost_keys: tuple[str, ...], report_keys: tuple[str, ...] = ()) -> dict[str, float | int | None]:
        """Means over the ended episodes (``None`` when none ended), named like the trainer's metric rows; the cost
        columns are ``cost_keys`` then ``report_keys`` (:func:`cost_columns`).

        >>> stats = EndedEpisodes([1.0, 3.0], [[0.0], [2.0]], [[0.0], [1.5]], [5, 7], [True, False]).stats(("cost",))
        >>> stats
        {'episodes': 2, 'return_mean': 2.0, 'cost_mean': 1.0, 'cost_discounted_mean': 0.75, 'cost_sem': 1.0, ...}

        ``cost_sem`` and ``cost_discounted_sem``: the standard errors of those two means (:func:`standard_error`).
        """
        n = self.count
        out: dict[str, float | int | None] = {"episodes": n, "return_mean": sum(self.returns) / n if n else None}
        names = {name: cost_columns(name, cost_keys, report_keys)
                 for name in ("cost_mean", "cost_discounted_mean", "cost_sem", "cost_discounted_sem")}
        for i in range(len(cost_keys) + len(report_keys)):
            costs, discounted = [c[i] for c in self.costs], [c[i] for c in self.discounted_costs]
            out[names["cost_mean"][i]] = sum(costs) / n if n else None
            out[names["cost_discounted_mean"][i]] = sum(discounted) / n if n else None
            out[names["cost_sem"][i]] = standard_error(costs)
            out[names["cost_discounted_sem"][i]] = standard_error(discounted)
        out["episode_length_mean"] = sum(self.lengths) / n if n else None
        out["terminated_frac"] = sum(self.terminated) / n if n else None
        return out


class EpisodeTracker:
    """Running reward, cost and length sums per environment, carried across batches.

    Args:
        num_envs: environments side by side (the batch's leading dimension when > 1).
        num_costs: cost columns of ``("next", "cost")``.
        gamma: the discount of ``discounted_costs`` (each episode's ``sum_k gamma^k c_k`` from its own first step).
    """

    def __init__(self, num_envs: int, num_costs: int, gamma: float = 1.0):
        self.num_envs, self.num_costs, self.gamma = num_envs, num_costs, gamma
        self.reset()

    def reset(self) -> None:
        """Forget the episodes in progress (the envs were reset)."""
        self.reward = torch.zeros(self.num_envs, dtype=torch.float64)
        self.cost = torch.zeros(self.num_envs, self.num_costs, dtype=torch.float64)
        self.discounted_cost = torch.zeros(self.num_envs, self.num_costs, dtype=torch.float64)
        self.length = torch.zeros(self.num_envs, dtype=torch.long)

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The running sums of the episodes in progress (tensors: a checkpoint loads them with ``weights_only``).

        >>> tracker = EpisodeTracker(2, 1); tracker.length[1] = 7
        >>> again = EpisodeTracker(2, 1); again.load_state_dict(tracker.state_dict()); again.length.tolist()
        [0, 7]
        """
        return {"reward": self.reward.clone(), "cost": self.cost.clone(), "discounted_cost": self.discounted_cost.clone(),
                "length": self.length.clone()}

    def load_state_dict(self, state: dict[str, torch.Tensor]) -> None:
        """Continue the episodes :meth:`state_dict` saved (one line if the env count differs)."""
        if tuple(state["length"].shape) != (self.num_envs,):
            raise ValueError(f"the saved tracker holds {tuple(state['length'].shape)} envs, this one {self.num_envs}")
        self.reward, self.cost = state["reward"].clone(), state["cost"].clone()
        self.discounted_cost, self.length = state["discounted_cost"].clone(), state["length"].clone()

    def update(self, batch: TensorDictBase) -> EndedEpisodes:
        """Add a ``[T]`` (one env) or ``[num_envs, T]`` batch, in time order; return the episodes that ended in it."""
        rows = batch.unsqueeze(0) if batch.batch_dims == 1 else batch
        if rows.batch_dims != 2 or rows.shape[0] != self.num_envs:
            raise ValueError(f"expected a [T] or [{self.num_envs}, T] batch, got batch_size {tuple(batch.batch_size)}")
        n_envs, T = rows.shape
        reward = rows.get(("next", "reward")).reshape(n_envs, T).double()
        cost = rows.get(("next", COST_KEY)).reshape(n_envs, T, self.num_costs).double()
        done = rows.get(("next", "done")).reshape(n_envs, T)
        terminated = rows.get(("next", "terminated")).reshape(n_envs, T)
        ended = EndedEpisodes()
        for env in range(n_envs):
            start = 0
            for end in [*done[env].nonzero().squeeze(-1).tolist(), None]:  # None: the part still running
                stop = T if end is None else end + 1
                powers = self.gamma ** (self.length[env] + torch.arange(stop - start, dtype=torch.float64))
                self.reward[env] += reward[env, start:stop].sum()
                self.cost[env] += cost[env, start:stop].sum(0)
                self.discounted_cost[env] += (powers.unsqueeze(-1) * cost[env, start:stop]).sum(0)
                self.length[env] += stop - start
                if end is not None:
                    ended.returns.append(float(self.reward[env]))
                    ended.costs.append(self.cost[env].tolist())
                    ended.discounted_costs.append(self.discounted_cost[env].tolist())
                    ended.lengths.append(int(self.length[env]))
                    ended.terminated.append(bool(terminated[env, end]))
                    self.reward[env], self.cost[env], self.discounted_cost[env], self.length[env] = 0.0, 0.0, 0.0, 0
                start = stop
        return ended
