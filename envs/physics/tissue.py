"""Tissue mechanics: the force a flat probe meets as it indents the phantom's back (analytic).

MuJoCo's soft-contact ``solref`` is not a stiffness in N/m, so the tissue is an explicit model
whose curve is tested, applied to the probe as an external force. Two springs in series:

- a **superficial layer** between the skin and the spinous process, of thickness ``h`` and
  modulus ``E``, compressed by the probe's footprint ``A``: ``F = E A e / (1 - e)`` with strain
  ``e = d_layer / h``. It is soft at first and stiffens as the tissue over the bone compresses
  (``e -> 1`` means tissue squeezed against bone); thin tissue is stiffer (``E A / h``). The
  rational form is the simplest hyperelastic-like law with that limit; ``F_half = E A`` is the
  force that halves the tissue over the spinous process.
- a **deep spring** ``k_deep``: the compliance of the torso and its support (the paper's phantom
  is soft: 195 N/m on average). It moves the spine down with the skin and does not change the
  depth from skin to bone.

Inverting both is closed form, so the force for an indentation costs one square root.
``indentation`` is measured at the first point of contact under the probe.

Examples:
    >>> m = TissueMechanics(thickness=0.03, deep_stiffness=300.0)
    >>> d = m.indentation(5.0)
    >>> round(float(m.force(d)), 9)
    5.0
    >>> bool(0 < m.layer_compression(5.0) < 0.03)
    True
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numba
import numpy as np

from capo_rl.envs.entities.probe import FOOTPRINT_AREA_M2

TISSUE_MODULUS_PA = 15e3
"""Young's modulus of the phantom's soft tissue: soft-tissue phantoms and relaxed muscle or fat lie
around 5-30 kPa (elastography literature); 15 kPa is a mid value, an assumption of this model."""
LAYER_HALF_FORCE_N = TISSUE_MODULUS_PA * FOOTPRINT_AREA_M2
"""F_half = E A: the probe force that halves the tissue over the spinous process (5.7 N here)."""
TISSUE_DAMPING_NS_PER_M = 5.0
"""Viscous (Kelvin-Voigt) damping of the indentation: a soft tissue's loss, which also damps the
probe-tissue mode; chosen, not measured, and small next to the controllers' own damping."""
MAX_LAYER_STRAIN = 0.92
"""Compression limit of the layer (tissue squeezed onto bone): beyond it the law continues linearly
at its tangent, so a wild state never divides by zero."""
STIFFNESS_FIT_RANGE_N = (0.5, 5.0)
"""Force range over which stiffness is quoted: the paper's Fig. 6-8 range."""
DEFAULT_MEAN_STIFFNESS = 195.0
"""Mean stiffness of the paper's phantom, N/m (Sec. VI-A)."""


@dataclass(frozen=True)
class TissueMechanics:
    """Force vs indentation at one place on the back: a stiffening layer in series with a deep spring."""

    thickness: float
    """Tissue over bone, m."""
    deep_stiffness: float
    """Deep spring, N/m."""
    half_force: float = LAYER_HALF_FORCE_N

    def layer_compression(self, force):
        """Compression of the layer (m) under ``force`` (N): ``h F / (F_half + F)``."""
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        return self.thickness * f / (self.half_force + f)

    def indentation(self, force):
        """Total indentation (m) under ``force`` (N): layer plus deep spring."""
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        return self.layer_compression(f) + f / self.deep_stiffness

    def force(self, indentation):
        """Elastic force (N) at ``indentation`` (m): the positive root of the series law, 0 out of contact.

        Solving ``d = h F / (F_h + F) + F / k`` for F gives ``F^2 + b F - k h F_h ... = 0``:
        ``F^2 + (F_h + k h - k d) F - k d F_h = 0``.
        """
        return series_law_force(indentation, self.deep_stiffness, self.thickness, self.half_force,
                                self._cap_indentation, self._cap_stiffness)

    @cached_property
    def law_params(self) -> np.ndarray:
        """``[deep_stiffness, thickness, half_force, cap_indentation, cap_stiffness]``: ``series_law_force``'s
        parameters after the indentation, for the compiled control cycle."""
        return np.array([self.deep_stiffness, self.thickness, self.half_force, self._cap_indentation,
                         self._cap_stiffness])

    @cached_property
    def _cap_indentation(self) -> float:
        return float(self.indentation(self._cap_force))

    @cached_property
    def _cap_force(self) -> float:
        e = MAX_LAYER_STRAIN
        return self.half_force * e / (1.0 - e)

    @cached_property
    def _cap_stiffness(self) -> float:
        return float(self.tangent_stiffness(self._cap_force))

    def tangent_stiffness(self, force):
        """dF/d(indentation) at ``force`` (N/m)."""
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        layer = (self.half_force + f) ** 2 / (self.thickness * self.half_force)
        return 1.0 / (1.0 / layer + 1.0 / self.deep_stiffness)

    def fitted_stiffness(self, force_range: tuple[float, float] = STIFFNESS_FIT_RANGE_N, n: int = 10) -> float:
        """Least-squares slope of force vs indentation over ``force_range`` (how a tester quotes N/m)."""
        f = np.linspace(*force_range, n)
        return fit_stiffness(self.indentation(f), f)


def fit_stiffness(indentation, force) -> float:
    """Slope (N/m) of the least-squares line through measured ``(indentation, force)`` pairs.

    >>> fit_stiffness([0.001, 0.002, 0.003], [0.2, 0.4, 0.6])
    200.0
    """
    d, f = np.asarray(indentation, dtype=float), np.asarray(force, dtype=float)
    if d.size < 2 or np.ptp(d) <= 0:
        raise ValueError(f"need two or more distinct indentations to fit a stiffness, got {d.tolist()}")
    return float(round(np.polyfit(d, f, 1)[0], 9))


def calibrate_deep_stiffness(thicknesses, mean_stiffness: float = DEFAULT_MEAN_STIFFNESS) -> float:
    """The deep stiffness at which the fitted stiffness, averaged over ``thicknesses``, is ``mean_stiffness``.

    The mean is monotone in the deep stiffness, so bisection on a log scale finds it.

    >>> k = calibrate_deep_stiffness([0.03, 0.014])
    >>> round(float(np.mean([TissueMechanics(h, k).fitted_stiffness() for h in (0.03, 0.014)])), 6)
    195.0
    """
    if not (math.isfinite(mean_stiffness) and mean_stiffness > 0):
        raise ValueError(f"mean_stiffness={mean_stiffness} must be a positive finite N/m")
    thicknesses = [float(h) for h in thicknesses]

    def mean(k):
        return float(np.mean([TissueMechanics(h, k).fitted_stiffness() for h in thicknesses]))

    layer_only = mean(1e12)
    if mean_stiffness >= layer_only:
        raise ValueError(f"mean_stiffness={mean_stiffness} N/m is above what the tissue layer alone gives "
                         f"({layer_only:.0f} N/m at E={TISSUE_MODULUS_PA:.0f} Pa); lower it")
    lo, hi = math.log(1e-3), math.log(1e12)
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if mean(math.exp(mid)) < mean_stiffness else (lo, mid)
    return math.exp(0.5 * (lo + hi))


def calibrate_for_phantom(phantom, mean_stiffness: float = DEFAULT_MEAN_STIFFNESS) -> float:
    """The deep stiffness that gives ``phantom`` its mean stiffness over the six key locations."""
    from capo_rl.envs.physics.phantom import KEY_LOCATIONS

    return calibrate_deep_stiffness([float(phantom.tissue_thickness(phantom.key_location(k)[1])) for k in KEY_LOCATIONS],
                                    mean_stiffness)


@numba.vectorize(["float64(float64, float64, float64, float64, float64, float64)"], cache=True)
def series_law_force(indentation, deep_stiffness, thickness, half_force, cap_indentation, cap_stiffness):
    """``TissueMechanics.force`` from its parameters: a ufunc, for scalars, arrays and the compiled control cycle.

    Beyond ``cap_indentation`` (the layer at ``MAX_LAYER_STRAIN``) the law goes on linearly at ``cap_stiffness``.
    """
    k, h, fh = deep_stiffness, thickness, half_force
    d = max(indentation, 0.0)
    dd, beyond = min(d, cap_indentation), max(d - cap_indentation, 0.0)
    b = fh + k * h - k * dd
    return 0.5 * (-b + math.sqrt(b * b + 4.0 * k * dd * fh)) + beyond * cap_stiffness
