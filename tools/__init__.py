"""Studies of warpmask: what its fit and its design measure and cost, each regenerating a file of docs/.

Run any of them as ``python tools/bench.py STUDY [ARGS...]`` (or ``python -m tools.bench``); ``all``
runs every CPU study, ``all --quick --out DIR`` at tiny settings (tests/test_tools.py).  Units: mm, N, MPa, s.

Studies (module: what it measures, and the ``bench.py`` name):

* ``bench_fit``: the fit's speed against its error, tolerance and fixed-iteration solves (``fit``);
  ``fit_speed_error`` tabulates and plots their JSON files (``speed-error``)
* ``fit_baseline``: SciPy L-BFGS on the same energy, the time ratio at equal error (``baseline``)
* ``gradient_study``: tape and adjoint design gradients against central differences (``gradients``)
* ``scaling``: fit and design time against the tet count (``scaling``)
* ``part_costs``: what each optional part of a fit and a design costs (``parts``)
* ``tissue_study``: what a soft-tissue layer changes in the fit and costs (``tissue``)
* ``contact_weight_study``: the penalty weight, penetration against cost and measures (``contact-weight``)
* ``fit_faces``: the fit on the shipped scenes and every shared face (``faces``)
* ``batch_throughput``: faces designed per hour against the batch size (``batch``)
* ``ray_throughput``: the batch through Ray against the plain batch (``ray``)
* ``design_results``: Table-1-style designs beside the baselines (``design-results``)
* ``mould_study``: the casting mould of designed cushions, its checks and time (``mould``)
* ``hertz_study``: Hertz contact of a sphere on a block against the analytic solution (``hertz``)

Shared by them: ``common`` (run headers, provenance, atomic writes, docs/benchmarks.md, the face lists) and
``hertz`` (the Hertz case and its analytic reference, also used by tests/test_hertz.py).
"""
