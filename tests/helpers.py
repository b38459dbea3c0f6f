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
