"""Constrained optimization on torch tensors: the engine of CAPO's update (paper eq. 20-26).

Examples:
    >>> import torch
    >>> from capo_rl.optim import InteriorPointSolver
    >>> res = InteriorPointSolver().solve_qp(1.0, torch.tensor([-1.0]), torch.tensor([[1.0]]), torch.tensor([0.5]))
    >>> res.success, round(float(res.x[0]), 6), round(float(res.lam[0]), 6)
    (True, 0.5, 0.5)
"""

from capo_rl.optim.cg import CGResult, conjugate_gradient
from capo_rl.optim.interior_point import SCHEDULES, InteriorPointSolver
from capo_rl.optim.result import QPResult, SolverStatus

__all__ = ["CGResult", "InteriorPointSolver", "QPResult", "SCHEDULES", "SolverStatus", "conjugate_gradient"]
