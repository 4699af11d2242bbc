"""Building warpmask's kernels ahead of their first use (``warpmask kernels``).

Warp builds a module's kernels the first time one of them launches on a device and keeps them in
its kernel cache (``wp.config.kernel_cache_dir``).  What a first fit builds takes about 25 s on
2 CPU cores and, for a GPU, about 2.5 minutes of NVRTC, most of it for the band's tile kernels
(``docs/bench/kernel_build.json``); a GPU machine that starts bare pays it again.  Building
ahead of time moves that wait out of the first fit: on the GPU machine itself (``device``), or on
any machine for a GPU architecture (``arch``, e.g. 90 for an H100 or H200; no GPU needed), into a
cache folder that is then copied to or shared with the machines that run the fits.

Warp loads a CUDA module as a cubin where the driver is older than Warp's CUDA toolkit and as PTX
otherwise (``warp.config.cuda_output`` can force one): a build for an architecture chooses its
format with ``ptx``.
"""

from __future__ import annotations

import importlib
import pkgutil
import time
from dataclasses import dataclass

import warp as wp


def default_band_unknowns() -> int:
    """The unknowns a t-slice of the default shell's band (ShellResolution's defaults, every shipped
    scene's): the size of the tile kernels a fit builds (one build per size, warpmask.sim.band)."""
    from warpmask.geometry.sweep import ShellResolution
    from warpmask.geometry.tetmesh import build_topology
    from warpmask.sim.band import slice_unknowns

    return slice_unknowns(build_topology(ShellResolution()))


@dataclass(frozen=True, kw_only=True)
class KernelModule:
    """One Warp module of warpmask: ``label`` as reported, ``module`` Warp's, and the block size
    its kernels launch with where it is fixed (the tile kernels')."""

    label: str
    module: wp.Module
    block_dim: int | None = None

    @property
    def kernel_count(self) -> int:
        return len(self.module.kernels)

    @property
    def backward_count(self) -> int:
        """How many of its kernels also build a backward (adjoint) kernel (those a tape records)."""
        options = self.module.options
        return sum(bool((options | k.options).get("enable_backward", True)) for k in self.module.kernels.values())


def kernel_modules(band_unknowns: int | None = None, *, gpu: bool | None = None) -> list[KernelModule]:
    """Every Warp module of ``warpmask.kernels`` in name order, then the band's tile kernels for
    slices of ``band_unknowns`` (default: :func:`default_band_unknowns`): the serial walk's and
    the cyclic reduction's modules, or with ``gpu`` only the one ``BandMethod.AUTO`` runs there
    (the cyclic reduction on a GPU, the serial walk on the CPU)."""
    import warpmask.kernels as kernels
    from warpmask.kernels import band_solve
    from warpmask.sim.band import BLOCK_DIM

    band_unknowns = band_unknowns or default_band_unknowns()
    found = []
    for name in sorted(m.name for m in pkgutil.iter_modules(kernels.__path__)):
        importlib.import_module(f"warpmask.kernels.{name}")  # its kernels register with its Warp module
        module = wp.get_module(f"warpmask.kernels.{name}")
        if module.kernels:
            found.append(KernelModule(label=name, module=module))
    taped = band_solve.band_stiffness_taped_kernel.module  # a module of its own: tape gradients only
    found.append(KernelModule(label="band stiffness on a tape", module=taped))
    tiles = {False: ("serial", band_solve.serial_kernels), True: ("reduction", band_solve.reduction_kernels)}
    for on_gpu in (False, True) if gpu is None else (gpu,):
        label, kernels_of = tiles[on_gpu]
        module = kernels_of(band_unknowns)[0].module
        found.append(
            KernelModule(label=f"band {label} tiles (B = {band_unknowns})", module=module, block_dim=BLOCK_DIM)
        )
    return found


def build(entry: KernelModule, *, device: str | None = None, arch: int | None = None, ptx: bool = False) -> float:
    """Build ``entry``'s module into Warp's kernel cache for ``device`` (a Warp device name: built
    and loaded there, with the block size its launches use) or for a GPU architecture ``arch``
    (PTX with ``ptx``, else a cubin; no GPU needed); the seconds it took (next to none where the
    cache already holds it)."""
    if (device is None) == (arch is None):
        raise ValueError("build for a device or for a GPU architecture, one of the two")
    start = time.perf_counter()
    if device is not None:
        # Loading is what a launch does (on the CPU its block size is Warp's CPU default, which
        # names the cache entry): the entry a later launch looks for.
        wp.load_module(entry.module, device=device, block_dim=entry.block_dim)
    else:
        if entry.block_dim is not None:
            entry.module.options["block_dim"] = entry.block_dim  # a GPU launch's block size
        wp.compile_aot_module(entry.module, arch=arch, use_ptx=ptx)
    return time.perf_counter() - start
