"""Convergence bounds: the paper's Theorem and Lemmas, design rules, tighter bounds.

``hapjax.bounds.gamma``, ``delta``, ``epsilon``, ``rho`` implement MATH.md §4 (restated in
each docstring); ``sigma_e`` and ``worst_linear_direction`` the measured-side quantities.
"""

from ._bounds import delta as delta
from ._bounds import epsilon as epsilon
from ._bounds import gamma as gamma
from ._bounds import jacobian_error as jacobian_error
from ._bounds import nominal_rod_lengths as nominal_rod_lengths
from ._bounds import rho as rho
from ._bounds import sigma_e as sigma_e
from ._bounds import sigma_jinv as sigma_jinv
from ._bounds import worst_linear_direction as worst_linear_direction
