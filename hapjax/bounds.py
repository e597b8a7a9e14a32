"""Convergence bounds for every mechanism: the Theorem, the stylus's Lemmas, design rules,
tighter numerical bounds (``docs/theory.md``, ``docs/certified.md``).

Any mechanism (``docs/theory.md#generic-bounds``): ``sigma_e``, ``jacobian_error``,
``error_matrix``, ``error_norm``, ``error_weights``, ``worst_linear_direction``, ``sigma_jinv``,
``rho_theorem`` (``ρ = |1 - α| + α(δ + ε)`` from any valid constants), and from the
mechanism's Lipschitz data (host-side floats): ``jacobian_lipschitz``, ``metric_lipschitz``,
``delta_lipschitz`` (a Lemma 1 for any mechanism), ``second_order_constant`` and
``epsilon_lipschitz`` (the second-order term), ``epsilon_bound``, ``r_star_lipschitz``.
Numerical (host loops, seconds): ``delta_sampled`` (lower estimate), ``delta_certified``
(rigorous upper bound), ``rho_certified``, ``r_star_certified``. The workspace-wide refresh
rule (``docs/workspace.md``): ``RefreshRule``, ``workspace_refresh`` (a ``K`` certified for
every nominal of a workspace, ``WorkspaceRefresh``), ``k_certified`` (``K`` and ``K_cert`` at
one nominal) and ``tracking_check``.

The stylus's Lemma constants (``docs/theory.md#stylus-lemmas``; jit-able, differentiable;
``ValueError`` for a mechanism without them, see ``has_lemma_constants``): ``gamma``,
``delta`` (Lemma 1), ``epsilon`` (Lemma 2), ``rho`` (the Theorem), ``r_star`` (largest
radius with ``ρ <= ρ*``, implicit-function gradient), ``nominal_rod_lengths``. Design rules
for any rate: ``n_step_factor`` (``ρ^N``), ``time_constant`` (``τ = -T/(N ln ρ)``),
``initial_error`` (``d = 2vT``), ``refresh_intervals`` (``K = floor(r*/(vT))``).
"""

from .theory._bounds import delta as delta
from .theory._bounds import delta_lipschitz as delta_lipschitz
from .theory._bounds import epsilon as epsilon
from .theory._bounds import epsilon_bound as epsilon_bound
from .theory._bounds import epsilon_lipschitz as epsilon_lipschitz
from .theory._bounds import error_matrix as error_matrix
from .theory._bounds import error_norm as error_norm
from .theory._bounds import error_weights as error_weights
from .theory._bounds import gamma as gamma
from .theory._bounds import has_lemma_constants as has_lemma_constants
from .theory._bounds import initial_error as initial_error
from .theory._bounds import jacobian_error as jacobian_error
from .theory._bounds import jacobian_lipschitz as jacobian_lipschitz
from .theory._bounds import metric_lipschitz as metric_lipschitz
from .theory._bounds import n_step_factor as n_step_factor
from .theory._bounds import nominal_rod_lengths as nominal_rod_lengths
from .theory._bounds import r_star as r_star
from .theory._bounds import r_star_lipschitz as r_star_lipschitz
from .theory._bounds import refresh_intervals as refresh_intervals
from .theory._bounds import rho as rho
from .theory._bounds import rho_theorem as rho_theorem
from .theory._bounds import second_order_constant as second_order_constant
from .theory._bounds import sigma_e as sigma_e
from .theory._bounds import sigma_jinv as sigma_jinv
from .theory._bounds import sigma_weighted_jinv as sigma_weighted_jinv
from .theory._bounds import time_constant as time_constant
from .theory._bounds import worst_linear_direction as worst_linear_direction
from .theory._numerical_bounds import CertifiedBound as CertifiedBound
from .theory._numerical_bounds import cell_metric_radius as cell_metric_radius
from .theory._numerical_bounds import chart_box as chart_box
from .theory._numerical_bounds import delta_certified as delta_certified
from .theory._numerical_bounds import delta_sampled as delta_sampled
from .theory._numerical_bounds import project_to_ball as project_to_ball
from .theory._numerical_bounds import r_star_certified as r_star_certified
from .theory._numerical_bounds import retract_to_ball as retract_to_ball
from .theory._numerical_bounds import rho_certified as rho_certified
from .theory._workspace_rule import RefreshRule as RefreshRule
from .theory._workspace_rule import WorkspaceRefresh as WorkspaceRefresh
from .theory._workspace_rule import k_certified as k_certified
from .theory._workspace_rule import tracking_check as tracking_check
from .theory._workspace_rule import workspace_refresh as workspace_refresh
