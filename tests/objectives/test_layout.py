"""One loss per module: importing a loss loads only it and the shared modules, never another loss."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import capo_rl.objectives
from capo_rl.modules import GaussianPolicy
from capo_rl.objectives import base, cpo, trpo, trust_region

LOSS_MODULES = ("capo", "pg", "trpo", "cpo", "ppo_lag")
"""The submodules of capo_rl.objectives that each define one loss."""
IMPORT_TIMEOUT_S = 120


def _loaded_after_import(module: str) -> set[str]:
    """The capo_rl.objectives submodules a fresh interpreter holds after ``import capo_rl.objectives.<module>``."""
    code = (f"import json, sys; import capo_rl.objectives.{module}; "
            "print(json.dumps(sorted(m for m in sys.modules if m.startswith('capo_rl.objectives.'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         timeout=IMPORT_TIMEOUT_S)
    return {name.rpartition(".")[2] for name in json.loads(out.stdout.strip().splitlines()[-1])}


def test_importing_capo_loads_no_baseline():
    loaded = _loaded_after_import("capo")
    assert "capo" in loaded and not loaded & {"pg", "trpo", "cpo", "ppo_lag"}


@pytest.mark.parametrize("module", ["pg", "trpo", "cpo", "ppo_lag"])
def test_importing_a_baseline_loads_no_other_loss(module):
    assert _loaded_after_import(module) & set(LOSS_MODULES) == {module}


def test_the_package_exports_the_same_names_from_their_own_modules():
    assert capo_rl.objectives.__all__ == ["ActionQuantileBound", "CAPOLoss", "CPOCase", "CPOLoss", "PGLoss", "PPOLagLoss",
                                          "PolicyGradientLoss", "TRPOLoss"]
    modules = {name: getattr(capo_rl.objectives, name).__module__ for name in capo_rl.objectives.__all__}
    assert modules["PGLoss"] == "capo_rl.objectives.pg" and modules["CAPOLoss"] == "capo_rl.objectives.capo"
    with pytest.raises(AttributeError, match="no attribute 'Nope'"):
        capo_rl.objectives.Nope  # noqa: B018


def test_trpo_and_cpo_share_one_constructor():
    """TRPO uses TrustRegionLoss's constructor as it is; CPO adds only its cost_limit; the defaults are base's."""
    assert "__init__" not in vars(trpo.TRPOLoss)
    policy = GaussianPolicy(obs_dim=1, action_dim=1, hidden=())
    t, c = trpo.TRPOLoss(policy, damping=0.2, cg_iters=3), cpo.CPOLoss(policy, cost_limit=1.0, damping=0.2, cg_iters=3)
    for loss in (t, c):
        assert isinstance(loss, trust_region.TrustRegionLoss)
        assert (loss.delta, loss.gamma, loss.damping, loss.cg_iters) == (base.PAPER_DELTA, base.PAPER_GAMMA, 0.2, 3)
    with pytest.raises(TypeError):
        trpo.TRPOLoss(policy, cost_limit=1.0)  # TRPO ignores costs: no cost_limit to take
