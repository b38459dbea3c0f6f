"""Native kernels (plain C through :mod:`ctypes`): the CTRNN scan and its BPTT, the training, the pendulum, a rollout.

The kernels are compiled from ``kernels.c`` with the machine's C compiler the
first time they are needed (a few seconds) and cached under
``$CTRNN_TORCHRL_CACHE`` (default ``~/.cache/ctrnn_torchrl``) by a hash of the
source, the compiler, the flags and what ``-march=native`` resolves to on this
CPU, so later runs load them at once and a cache shared by machines of other
CPUs never loads a build for another one. They hold no torch headers and no
Python objects: tensors go in and out as pointers to contiguous CPU memory,
in the named structs declared below as ``kernels.c`` declares them.

Why native code: for a network of 16 units and a pendulum the arithmetic is
tiny, and what costs is per-op dispatch (a few microseconds for each of tens of
thousands of small ops an update). And batch invariance: every learner and
trial is computed by the same loop in the same order whatever shares its
batch, where ATen's vectorised kernels compute the tail of a tensor with scalar
code (``torch.sigmoid`` of an element depends on where it lies).

Where no compiler is found or the build fails, :func:`library` returns ``None``
after one warning and every caller falls back to its torch path; so it does,
with one warning too, under ``CTRNN_TORCHRL_NATIVE=0``.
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

__all__ = ["library", "available", "kernel", "ptr", "net", "SOURCE", "Shape", "Net", "Scan", "Train", "Rollout"]

SOURCE = Path(__file__).with_name("kernels.c")
_FLAGS = ["-O3", "-ffp-contract=off", "-fno-trapping-math", "-march=native", "-mprefer-vector-width=512", "-shared",
          "-fPIC"]
_lib = None
_tried = False

_P, _I, _D = ctypes.c_void_p, ctypes.c_int64, ctypes.c_double


def _fields(kind, names: str) -> list:
    return [(name, kind) for name in names.split()]


# The kernels' arguments, field for field as kernels.c declares them (tests/test_native.py reads both).
class Shape(ctypes.Structure):
    """The networks' sizes: ``learners`` E, ``trials`` B, ``steps`` T, ``inputs``, ``hidden``, ``units``, ``recurrent``."""

    _fields_ = _fields(_I, "learners trials steps inputs hidden units recurrent") + [("rec", _P)]


class Net(ctypes.Structure):
    """A network's parameters ``[E, ...]``: the five weights, then Eq. 10's ``decay``, ``gain``, ``offset``."""

    _fields_ = _fields(_P, "w_in w_rec b_hidden w_out b_out decay gain offset")


class Scan(ctypes.Structure):
    """The arrays of ``scan_forward`` and ``scan_backward``."""

    _fields_ = _fields(_P, "x u0 reset active states act saved_r saved_h saved_y saved_prev g_states g_act g_x g_u0") + [
        ("grad", Net)]


class Train(ctypes.Structure):
    """The settings and arrays of ``train_epochs``."""

    _fields_ = (_fields(_I, "epochs predicted prediction_unit value_unit action_unit")
                + _fields(_D, "prediction_coeff value_coeff action_coeff dt td_lambda")
                + _fields(_P, "phi tau_value obs next_obs u_real reward value0 mask")
                + [("moment1", Net), ("moment2", Net)] + _fields(_D, "lr beta1 beta2 eps step0") + [("out", _P)])


class Rollout(ctypes.Structure):
    """The settings and arrays of ``rollout``."""

    _fields_ = (_fields(_I, "value_unit action_unit noise_steps max_steps substeps integrator mapping")
                + _fields(_D, "gravity damping h inertia max_torque velocity_scale action_low action_high over_rotation")
                + _fields(_P, "noise obs theta theta_dot state episode_reward act next_state action next_obs next_theta "
                              "next_theta_dot reward next_episode_reward step_count next_step_count is_init terminated "
                              "truncated"))


#: The kernels that return an error code, and their argument structs (passed by pointer).
_KERNELS = {
    "scan_forward": (Shape, Net, Scan), "scan_backward": (Shape, Net, Scan), "train_epochs": (Shape, Net, Train, _I),
}
_ERRORS = {1: (MemoryError, "could not allocate its work memory")}  # kernels.c's KERNEL_NO_MEMORY


def _check(result, func, args):
    """ctypes' errcheck: a kernel's nonzero code raised as the error it names."""
    if result:
        error, what = _ERRORS.get(result, (RuntimeError, f"failed with code {result}"))
        raise error(f"ctrnn_torchrl: the native kernel {func.__name__} {what}.")
    return result


def _declare(lib) -> None:
    def returns_code(fn, argtypes) -> None:
        fn.argtypes = [ctypes.POINTER(t) if isinstance(t, type) and issubclass(t, ctypes.Structure) else t
                       for t in argtypes]
        fn.restype = ctypes.c_int
        fn.errcheck = _check

    for suffix, real in (("f32", ctypes.c_float), ("f64", ctypes.c_double)):
        for name, argtypes in _KERNELS.items():
            returns_code(getattr(lib, f"{name}_{suffix}"), argtypes)
        getattr(lib, f"sigmoid_{suffix}").argtypes = [_I, _P, _P]
        getattr(lib, f"ou_filter_{suffix}").argtypes = [_I, _I, _P, real, real, _P]
        getattr(lib, f"sigmoid_{suffix}").restype = getattr(lib, f"ou_filter_{suffix}").restype = None
    returns_code(lib.rollout, (Shape, Net, Rollout))
    lib.pendulum_advance.argtypes = [_I, _P, _P, _P, _D, _D, _D, _I, _I]
    lib.pendulum_advance.restype = None
    lib.train_lanes = _I.in_dll(lib, "train_lanes").value


def kernel(name: str, dtype: torch.dtype):
    """The loaded kernel ``name`` for ``dtype`` (``scan_forward_f32``, ``train_epochs_f64``, ...)."""
    return getattr(library(), f"{name}_{'f64' if dtype == torch.float64 else 'f32'}")


def ptr(t: torch.Tensor | None):
    """The address of a contiguous CPU tensor's data (``None`` for ``None``)."""
    if t is None:
        return None
    if not t.is_contiguous() or t.device.type != "cpu":
        raise ValueError("native kernels take contiguous CPU tensors.")
    return t.data_ptr()


def net(tensors) -> Net:
    """A :class:`Net` of eight tensors (``None`` for a null pointer), or fewer: the rest null."""
    return Net(*[ptr(t) for t in tensors])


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


def _target(cc: str) -> str:
    """The compiler's version and what ``_FLAGS`` (``-march=native``) resolve to on this CPU.

    ``cc -### -S`` prints the command a compile would run, without running it:
    gcc spells out ``-march=<this CPU>`` with every ``-m`` flag and cache size
    it implies, clang the target CPU and its features. Two machines share a
    build only if these agree.
    """
    proc = subprocess.run([cc, *_FLAGS, "-###", "-x", "c", "-S", os.devnull, "-o", os.devnull],
                          capture_output=True, text=True)
    return proc.stdout + proc.stderr


def _cache_key(cc: str) -> str:
    return hashlib.sha256(SOURCE.read_bytes() + repr((cc, _target(cc), _FLAGS, sys.platform)).encode()).hexdigest()[:16]


def _build(cc: str) -> Path:
    target = _cache_dir() / f"kernels-{_cache_key(cc)}.so"
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    # the first use on this CPU pays the build (6-17 s): say so, once, rather than sit silent in a constructor
    print(f"ctrnn_torchrl: building the native kernels for this CPU with {cc} (once; cached in {target.parent})",
          file=sys.stderr, flush=True)
    try:
        proc = subprocess.run([cc, *_FLAGS, "-o", tmp, str(SOURCE), "-lm"], capture_output=True, text=True)
        if proc.returncode:
            raise RuntimeError(proc.stderr.strip().splitlines()[-1] if proc.stderr.strip() else f"exit {proc.returncode}")
        os.replace(tmp, target)  # atomic: two processes building at once both end with a whole file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def library():
    """The loaded kernels, or ``None`` (no compiler, a failed build, or ``CTRNN_TORCHRL_NATIVE=0``)."""
    global _lib, _tried
    if _tried:
        return _lib
    _tried = True
    if os.environ.get("CTRNN_TORCHRL_NATIVE", "1") == "0":
        warnings.warn("ctrnn_torchrl: CTRNN_TORCHRL_NATIVE=0: the native kernels are off, the torch paths in use.",
                      stacklevel=2)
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
