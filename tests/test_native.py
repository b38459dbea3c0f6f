"""The native kernels' interface: the structs Python and C share, failed allocations, the cache keyed by the CPU."""
import ctypes
import re
import subprocess

import pytest
import torch

from ctrnn_torchrl import _native

needs_kernels = pytest.mark.skipif(not _native.available(), reason="the native kernels are not built")


def _c_structs() -> dict:
    """``{name: [(field, kind)]}`` of the ``typedef struct { ... } Name;`` of kernels.c (kinds: int64, double,
    pointer, or a struct's name)."""
    source = re.sub(r"/\*.*?\*/", "", _native.SOURCE.read_text(), flags=re.S)
    out = {}
    for body, name in re.findall(r"typedef struct \{(.*?)\} (\w+);", source, flags=re.S):
        fields = []
        for decl in filter(None, (d.strip() for d in body.split(";"))):
            ctype, names = re.match(r"((?:const )?\w+)\s+(.*)", decl, flags=re.S).groups()
            for part in (p.strip() for p in names.split(",")):
                pointer = part.startswith("*")
                kind = "pointer" if pointer else {"int64_t": "int64", "double": "double"}.get(ctype, ctype)
                fields.append((part.lstrip("*").strip(), kind))
        out[name] = fields
    return out


def _py_struct(cls) -> list:
    kinds = {ctypes.c_int64: "int64", ctypes.c_double: "double", ctypes.c_void_p: "pointer"}
    return [(name, kinds.get(kind, kind.__name__)) for name, kind in cls._fields_]


@pytest.mark.parametrize("name", ["Shape", "Net", "Scan", "Train", "Rollout"])
def test_python_declares_each_struct_as_kernels_c_does(name):
    assert _py_struct(getattr(_native, name)) == _c_structs()[name]


@needs_kernels
def test_a_failed_allocation_raises_and_touches_nothing():
    out = torch.full((1, 6), 7.0, dtype=torch.float64)
    shape = _native.Shape(1, 1 << 40, 120, 1, 10, 6, 5, None)  # 2^40 trials: petabytes of work memory
    train = _native.Train(epochs=1, predicted=1, out=_native.ptr(out))
    with pytest.raises(MemoryError, match="train_epochs_f32 could not allocate its work memory"):
        _native.library().train_epochs_f32(shape, _native.Net(), train, 1)
    assert bool((out == 7.0).all())


def test_the_kernel_cache_is_keyed_by_what_march_native_means_on_this_cpu(tmp_path, monkeypatch):
    cc = _native._compiler()
    if cc is None:
        pytest.skip("no C compiler")
    here = _native._target(cc)
    # gcc names this CPU's -march and its -m flags, clang its target CPU: never just "native"
    assert re.search(r"-march=(?!native)\w|-target-cpu \w", here), here[-400:]
    assert _native._target(cc) == here  # the same every time (no temporary file names)
    builds = []

    def fake_compiler(cmd, **kwargs):  # writes the "build" at once and counts the builds
        with open(cmd[cmd.index("-o") + 1], "w") as f:
            f.write(cpu[0])
        builds.append(cpu[0])
        return subprocess.CompletedProcess(cmd, 0, "", "")

    monkeypatch.setenv("CTRNN_TORCHRL_CACHE", str(tmp_path))  # a home directory shared by two machines
    monkeypatch.setattr(_native.subprocess, "run", fake_compiler)
    cpu = ["this CPU"]
    monkeypatch.setattr(_native, "_target", lambda cc: cpu[0])
    mine = _native._build(cc)
    assert _native._build(cc) == mine and builds == ["this CPU"]  # built once, then loaded from the cache
    cpu[0] = "another CPU: -march=znver4 -mno-avx512bf16"  # the other machine, faked
    theirs = _native._build(cc)
    assert theirs != mine and builds == ["this CPU", "another CPU: -march=znver4 -mno-avx512bf16"]
    assert theirs.read_text() == cpu[0] and mine.read_text() == "this CPU"  # neither loads the other's build


def test_native_off_says_so_once(monkeypatch):
    monkeypatch.setenv("CTRNN_TORCHRL_NATIVE", "0")
    monkeypatch.setattr(_native, "_tried", False)
    monkeypatch.setattr(_native, "_lib", None)
    with pytest.warns(UserWarning, match="CTRNN_TORCHRL_NATIVE=0: the native kernels are off") as record:
        assert _native.library() is None
        assert not _native.available() and _native.library() is None
    assert len(record) == 1
