"""Therapy conditions beyond the paper: the CPAP pressure and strap force, a soft-tissue layer, the seal check."""
