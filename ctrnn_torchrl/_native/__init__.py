"""Native kernels (plain C through :mod:`ctypes`): the CTRNN scan and its BPTT, the pendulum, a fused rollout.

The kernels are compiled from ``kernels.c`` with the machine's C compiler the
first time they are needed (about a second) and cached under
``$CTRNN_TORCHRL_CACHE`` (default ``~/.cache/ctrnn_torchrl``) by a hash of the
source, the compiler and the flags, so later runs load them at once. They hold
no torch headers and no Python objects: tensors go in and out as pointers to
contiguous CPU memory.

Why native code: for a network of 16 units and a pendulum the arithmetic is
tiny, and what costs is per-op dispatch (a few microseconds for each of tens of
thousands of small ops an update). And batch invariance: every learner and
trial is computed by the same loop in the same order whatever shares its
batch, where ATen's vectorised kernels compute the tail of a tensor with scalar
code (``torch.sigmoid`` of an element depends on where it lies).

Where no compiler is found or the build fails, :func:`library` returns ``None``
after one warning and every caller falls back to its torch path. Set
``CTRNN_TORCHRL_NATIVE=0`` to switch the kernels off.
"""
from __future__ import annotations

import ctypes
import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import torch

__all__ = ["library", "available", "ptr", "SOURCE"]

SOURCE = Path(__file__).with_name("kernels.c")
_FLAGS = ["-O2", "-ffp-contract=off", "-fno-trapping-math", "-march=native", "-mprefer-vector-width=512", "-shared", "-fPIC"]
_lib = None
_tried = False

_P = ctypes.c_void_p


def _cache_dir() -> Path:
    root = os.environ.get("CTRNN_TORCHRL_CACHE")
    if root:
        return Path(root)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ctrnn_torchrl"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _build(cc: str) -> Path:
    source = SOURCE.read_bytes()
    version = subprocess.run([cc, "--version"], capture_output=True, text=True).stdout.splitlines()[:1]
    key = hashlib.sha256(source + repr((cc, version, _FLAGS, sys.platform)).encode()).hexdigest()[:16]
    target = _cache_dir() / f"kernels-{key}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        proc = subprocess.run([cc, *_FLAGS, "-o", tmp, str(SOURCE), "-lm"], capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}")
        os.replace(tmp, target)  # atomic: two processes building at once both end with a whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def _declare(lib) -> None:
    i64, f64 = ctypes.c_int64, ctypes.c_double
    for suffix in ("f32", "f64"):
        getattr(lib, f"scan_forward_{suffix}").argtypes = [_P] * 13
        getattr(lib, f"scan_backward_{suffix}").argtypes = [_P] * 14
        getattr(lib, f"sigmoid_{suffix}").argtypes = [i64, _P, _P]
        getattr(lib, f"train_epochs_{suffix}").argtypes = [_P] * 15
        real = ctypes.c_float if suffix == "f32" else ctypes.c_double
        getattr(lib, f"ou_filter_{suffix}").argtypes = [i64, i64, _P, real, real, _P]
    lib.pendulum_advance.argtypes = [i64, _P, _P, _P, f64, f64, f64, i64, i64]
    lib.rollout.argtypes = [_P] * 6
    lib.train_epochs_lanes_f32.argtypes = [_P] * 15
    for name in ("scan_forward_f32", "scan_forward_f64", "scan_backward_f32", "scan_backward_f64",
                 "sigmoid_f32", "sigmoid_f64",
                 "train_epochs_f32", "train_epochs_f64", "ou_filter_f32", "ou_filter_f64",
                 "pendulum_advance", "rollout", "train_epochs_lanes_f32"):
        getattr(lib, name).restype = None


def library():
    """The loaded kernels, or ``None`` (no compiler, a failed build, or ``CTRNN_TORCHRL_NATIVE=0``)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("CTRNN_TORCHRL_NATIVE", "1") == "0":
        return None
    cc = _compiler()
    if cc is None:
        warnings.warn("ctrnn_torchrl: no C compiler found (cc, gcc, clang): using the slower torch paths.",
                      stacklevel=2)
        return None
    try:
        lib = ctypes.CDLL(str(_build(cc)))
        _declare(lib)
    except Exception as err:  # noqa: BLE001 - any failure means the torch paths
        warnings.warn(f"ctrnn_torchrl: the native kernels did not build ({err}): using the slower torch paths.",
                      stacklevel=2)
        return None
    _lib = lib
    return _lib


def available() -> bool:
    """Whether the native kernels are in use."""
    return library() is not None


def ptr(t: torch.Tensor | None):
    """The address of a contiguous CPU tensor's data (``None`` for ``None``)."""
    if t is None:
        return None
    if not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError("native kernels take contiguous CPU tensors.")
    return ctypes.c_void_p(t.data_ptr())


def ptr_array(tensors) -> ctypes.Array:
    """A C array of the tensors' addresses (``None`` entries stay null)."""
    return (ctypes.c_void_p * len(tensors))(*[None if t is None else t.data_ptr() for t in tensors])


def int_array(values) -> torch.Tensor:
    """An int64 tensor of ``values`` (keep a reference while the kernel runs)."""
    return torch.tensor(list(values), dtype=torch.int64)
