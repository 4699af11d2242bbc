"""The design problem (paper Sec. 5): objective terms and constraints, the design map with its gradients, the
optimiser."""
