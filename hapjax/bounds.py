"""Convergence bounds: the paper's Theorem and Lemmas, design rules, tighter bounds.

Analytic (MATH.md §4-5; jit-able, differentiable): ``gamma``, ``delta`` (Lemma 1),
``epsilon`` (Lemma 2), ``rho`` (the Theorem), ``n_step_factor`` (``ρ^N``),
``time_constant`` (``τ = -T/(N ln ρ)``), ``initial_error`` (``d = 2vT``), ``r_star``
(largest radius with ``ρ <= ρ*``, implicit-function gradient), ``refresh_intervals``
(``K = floor(r*/(vT))``). Numerical (MATH.md §6; host loops, seconds): ``delta_sampled``
(lower estimate), ``delta_certified`` (rigorous upper bound), ``rho_certified``,
``r_star_certified``. Measured side: ``sigma_e``, ``jacobian_error``,
``worst_linear_direction``.
"""

from .theory._bounds import delta as delta
from .theory._bounds import epsilon as epsilon
from .theory._bounds import gamma as gamma
from .theory._bounds import initial_error as initial_error
from .theory._bounds import jacobian_error as jacobian_error
from .theory._bounds import n_step_factor as n_step_factor
from .theory._bounds import nominal_rod_lengths as nominal_rod_lengths
from .theory._bounds import r_star as r_star
from .theory._bounds import refresh_intervals as refresh_intervals
from .theory._bounds import rho as rho
from .theory._bounds import sigma_e as sigma_e
from .theory._bounds import sigma_jinv as sigma_jinv
from .theory._bounds import time_constant as time_constant
from .theory._bounds import worst_linear_direction as worst_linear_direction
from .theory._numerical_bounds import CertifiedBound as CertifiedBound
from .theory._numerical_bounds import delta_certified as delta_certified
from .theory._numerical_bounds import delta_sampled as delta_sampled
from .theory._numerical_bounds import project_to_ball as project_to_ball
from .theory._numerical_bounds import r_star_certified as r_star_certified
from .theory._numerical_bounds import rho_certified as rho_certified
