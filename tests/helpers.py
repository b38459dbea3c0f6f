"""Small helpers the test files share."""


def flags(base: list[str], **changes) -> list[str]:
    """``base`` with each ``--name value`` of ``changes`` replaced (or appended)."""
    out = list(base)
    for name, value in changes.items():
        flag = "--" + name.replace("_", "-")
        if flag in out:
            out[out.index(flag) + 1] = str(value)
        else:
            out += [flag, str(value)]
    return out


def benchmark(name: str):
    """``benchmarks/<name>.py`` as a module (the benchmarks are scripts, not a package), imported once."""
    import importlib
    import sys
    from pathlib import Path

    if name in sys.modules:
        return sys.modules[name]
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    try:
        return importlib.import_module(name)
    finally:
        sys.path.pop(0)
