"""The compiled (numba) driving world, the planner's objective and its L-BFGS-B.

- ``world``: both cars' dynamics and the environment car's law, the per-state features and
  feasibility terms (``simulate_segments``, ``simulate_plan``, ``env_segment``,
  ``segment_plans``, ``RATING_ACCEL``, ``accel_map``, ``physical_controls``, ``parameters_of``);
- ``objective``: the planner's objective J(u) and its exact gradient by the reverse-mode
  adjoint (and forward-mode tangents, the cross-check): ``objective_and_gradient``;
- ``lbfgsb``: the compiled L-BFGS-B (Cauchy point, subspace step, Moré–Thuente search);
- ``batch``: ``BatchObjective``, J and ∂J/∂u of a batch of runs and their whole minimisation
  in one compiled call (above ``objective`` and ``lbfgsb``);
- ``contacts``: the clips' collision flags and footprint gap.

Each module imports only those listed before it (no module imports one that imports it back).
numba caches every function beside its source (``compiled/__pycache__``) and invalidates a
cache entry only when that function's own file changes: a kernel that inlines or calls one of
another module (``objective`` → ``world``, ``lbfgsb`` → ``objective``) keeps machine code of
the other's old version, so after editing ``world.py`` or ``objective.py`` delete
``app/driving/compiled/__pycache__`` (constants read from ``dynamics``, ``scenarios``,
``features`` and ``quality`` were always frozen the same way).
"""
