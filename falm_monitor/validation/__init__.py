"""Reproduce the paper's Monte Carlo table (``tab:mc_results``): ``falm validate-mc``.

System ``eq:mc_system``: ``x1' = -x1 + 2 x2 - x1 x2``, ``x2' = -2 x2 + x1^3 - x1^2 x2``;
initial conditions uniform in [-1, 1]^2 (seeded), ``dx0 = 1e-2 [1, 0]``, t in [0, 20].
Per realisation the true growth rate ``d/dt ln(||dx|| / ||dx0||)`` (``eq:true_growth_mc``)
is compared with the Jacobian prediction ``mu_2(J(x_n(t)))`` and the
finite-amplitude prediction ``m_2(f; x_n(t), dx(t))`` on a uniform grid.

Two protocols (theory.md section 5):

* ``paper``: as the paper, nominal and perturbed trajectories integrated
  separately with an embedded Runge-Kutta 4(5) (scipy's RK45, the ode45 method)
  at rtol 1e-10, atol 1e-12, sampled on the grid; ``dx = x_p - x_n``; the true
  rate by numerical differentiation (``numpy.gradient``, MATLAB's ``gradient``).
  ``||dx||`` decays to about 1e-11, near atol, so the late ``dx`` -- and the true
  rate made from it -- carry integration noise: the "proposed" error of the paper.
* ``exact``: the pair integrated jointly as ``(x_n, dx)`` with the perturbation's
  own right-hand side ``f(x_n + dx) - f(x_n)`` expanded algebraically (no
  cancellation), all realisations at once with a fixed-step 8th-order Runge-Kutta
  (the DOP853 tableau) that keeps relative accuracy however small dx gets; true
  rate by 4th-order central differences. For p = 2 the finite-amplitude measure
  *is* the growth rate, and its remaining error is that of the differentiation.

Escape: about 5 % of the initial conditions leave to infinity in finite time
(near the saddle at (-1, -1/3)). A realisation escapes when ``||x_n||`` or
``||x_n + dx||`` exceeds ``bound`` (a terminal event in both protocols, so
nothing hangs); by default it enters the table truncated at the event (metrics
over the grid before it), with ``--escaped exclude`` it is left out; the count is
printed either way.

Layout: :mod:`.system` (the system and the integrators), :mod:`.metrics` (errors
per realisation and the table's aggregates), :mod:`.study` (the study, its
outputs and the command line).
"""

from .metrics import Realisation, aggregate, evaluate
from .study import Study, add_arguments, format_table, initial_conditions, run, run_study
from .system import (
    DX0,
    LABELS,
    PAPER,
    Trajectories,
    fa_rate,
    integrate_fixed,
    integrate_loop,
    integrate_paper,
    jacobian_mu2,
    mc_field,
    mc_increment,
)

__all__ = ["DX0", "LABELS", "PAPER", "Realisation", "Study", "Trajectories", "add_arguments",
           "aggregate", "evaluate", "fa_rate", "format_table", "initial_conditions",
           "integrate_fixed", "integrate_loop", "integrate_paper", "jacobian_mu2", "mc_field",
           "mc_increment", "run", "run_study"]
