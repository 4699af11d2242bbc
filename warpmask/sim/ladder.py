"""The contact-weight ladder: how a tolerance solve starts far from balance.

From rest the cushion sits up to several millimetres inside the skin, the penalty's forces are
all there is (the relative residual is 1) and Newton's method with the full weight spends most
of its steps finding the contact set, half of them cut short by the line search.  A solve that
starts at rest (every node of a design at its rest position) first solves with its contact
weights scaled by each of :data:`FACTORS` in turn, each level to a relative residual of
:data:`LEVEL_TOLERANCE` only, then with its own weights to its tolerance: the soft levels find
the contact set in a few steps and each raise is a small correction (about half the Newton steps
in all on the shipped scenes and the shared faces, ``tools/bench.py ladder``).  A warm-started
solve (a design step's, the strap's next frame position) starts at its last equilibrium, whose
contact set is nearly right, and solves directly.  The ladder is per design: in a batch only the
designs that start at rest climb it (``SolverSettings.ladder``; off, every solve starts at the
full weight).

Where the contact problem has more than one equilibrium, the ladder may end in another one than
the direct solve; it is the path the library defines for a solve from rest.  A solve that stalls
even so starts again from rest along the same factors (``SolverQuasiStatic._continuation``), each
to the full tolerance.
"""

FACTORS = (1.0 / 30.0, 1.0 / 10.0, 1.0 / 3.0)  # the levels' contact weights, as fractions of the solve's own
LEVEL_TOLERANCE = 0.3  # the relative residual each level is solved to


def level_tolerance(tolerance: float) -> float:
    """The relative residual a level is solved to in a solve to ``tolerance``: never tighter than
    the solve's own."""
    return max(tolerance, LEVEL_TOLERANCE)
