"""The quasi-static fit (paper Sec. 4): builder, model and state, material, contact, the Newton solver and its linear
solvers, and the measures (Eq. 10-13)."""
