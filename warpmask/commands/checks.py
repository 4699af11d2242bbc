"""Command-line values checked before any work: numbers in range, a device that exists, an output
folder that can be written.  Each failure is a :class:`FlagError` whose message names the flag,
the value and the fix; the command line prints it as one line and exits 2.

The ``*_value`` functions are ``argparse`` types (they raise ``argparse.ArgumentTypeError``, which
argparse reports with the flag's name).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import warp as wp


class FlagError(ValueError):
    """A command-line value that cannot be used; the message names the flag and the fix."""


def _number(text: str, kind):
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if value != value or value in (float("inf"), float("-inf")):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _at_least(kind, low, want: str, *, strict: bool = False):
    """An argparse type: a ``kind`` number >= ``low`` (> ``low`` if ``strict``), else "must be ``want``"."""

    def parse(text: str):
        value = _number(text, kind)
        if value < low or (strict and value == low):
            raise argparse.ArgumentTypeError(f"must be {want}, got {text}")
        return value

    return parse


positive_int_value = _at_least(int, 1, "an integer >= 1")
non_negative_int_value = _at_least(int, 0, "an integer >= 0")
positive_value = _at_least(float, 0.0, "a positive number", strict=True)
non_negative_value = _at_least(float, 0.0, "a number >= 0")


def fraction_value(text: str) -> float:
    """A relative tolerance: in (0, 1)."""
    value = _number(text, float)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must lie between 0 and 1 (a relative tolerance), got {text}")
    return value


def gpu_arch_value(text: str) -> int:
    """A GPU architecture as NVIDIA names it, ``sm_90`` (or ``90``): the integer 90."""
    digits = text.removeprefix("sm_")
    if not digits.isdigit() or not 50 <= int(digits) <= 200:
        raise argparse.ArgumentTypeError(f"{text!r} is not a GPU architecture such as sm_90 (H100, H200), sm_80 (A100)")
    return int(digits)


def default_device() -> str:
    """``cuda:0`` where Warp sees a CUDA device, else ``cpu``."""
    return "cuda:0" if wp.get_cuda_device_count() > 0 else "cpu"


def check_device(device: str) -> str:
    """``device`` if Warp can run on it; else a :class:`FlagError` naming the devices there are."""
    if device == "cpu":
        return device
    head, _, index = device.partition(":")
    if head != "cuda" or (index and not index.isdigit()):
        raise FlagError(f"--device {device}: not a Warp device; use cpu, cuda or cuda:N")
    count = wp.get_cuda_device_count()
    if count == 0:
        raise FlagError(
            f"--device {device}: this machine has no CUDA device Warp can use (no NVIDIA GPU or driver); use --device "
            "cpu"
        )
    if int(index or 0) >= count:
        raise FlagError(f"--device {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    return device


def check_out(out: str) -> Path:
    """The output folder, made if missing, after a test that a file can be written in it."""
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise FlagError(f"--out {out}: is a file, not a folder; give a folder for the results")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".warpmask-write-test-"):
            pass
    except OSError as exc:
        raise FlagError(f"--out {out}: cannot write there ({exc.strerror}); give a folder you can write to") from None
    return path
