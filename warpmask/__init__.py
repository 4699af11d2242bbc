"""warpmask: differentiable simulation kernels (NVIDIA Warp) that design custom-fit CPAP mask cushions.

Units everywhere: millimetres [mm], newtons [N], megapascals [MPa = N/mm^2].
The pipeline, in the order of the modules: geometry (swept surface -> tetrahedral shell), face input
(meshes, signed distance, landmarks), templates and scenes, the fit (model, solver, measures),
the design (objective, design map with its gradients, optimiser), export.  Rerun and USD writers are
imported lazily by the modules that need them, so ``import warpmask`` stays light.
"""

__version__ = "0.1.0"
