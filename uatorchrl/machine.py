"""One line about the machine a figure came from (every reported figure says it).

Examples:
    >>> "cores" in machine_summary()
    True
"""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_generation", "cpu_model", "machine_summary"]


CPUINFO = "/proc/cpuinfo"


def _first_cpu(path: str) -> dict[str, str]:
    """The first processor's ``key: value`` lines of a cpuinfo file ({} if it cannot be read)."""
    fields: dict[str, str] = {}
    try:
        with open(path) as fh:
            for line in fh:
                if not line.strip():
                    if fields:
                        break  # the first processor's block ends at a blank line
                    continue
                key, _, value = line.partition(":")
                fields.setdefault(key.strip(), value.strip())
    except OSError:
        pass
    return fields


def cpu_model(path: str = CPUINFO) -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    return _first_cpu(path).get("model name") or platform.processor() or platform.machine()


def cpu_generation(path: str = CPUINFO) -> str:
    r"""``"family F model M, G.G GHz"`` from cpuinfo, or ``""``: it tells apart CPUs that a
    virtual machine names alike (two "AMD EPYC" VMs here trained 2.7x apart, Zen 1 the slower).

    Examples:
        >>> import tempfile
        >>> with tempfile.NamedTemporaryFile("w", suffix=".txt", delete=False) as f:
        ...     _ = f.write("processor\t: 0\ncpu family\t: 23\nmodel\t\t: 1\ncpu MHz\t\t: 1996.249\n")
        >>> cpu_generation(f.name)
        'family 23 model 1, 2.0 GHz'
        >>> os.unlink(f.name)
    """
    cpu = _first_cpu(path)
    if "cpu family" not in cpu or "model" not in cpu:
        return ""
    text = f"family {cpu['cpu family']} model {cpu['model']}"
    try:
        text += f", {float(cpu['cpu MHz']) / 1000:.1f} GHz"
    except (KeyError, ValueError):
        pass
    return text


def machine_summary() -> str:
    """``"<cpu model> (<arch>[, <cpu family, model, clock>]), <n> cores[, <gpu>]"``."""
    generation = cpu_generation()
    arch = f"{platform.machine()}, {generation}" if generation else platform.machine()
    text = f"{cpu_model()} ({arch}), {os.cpu_count()} cores"
    try:
        import torch  # noqa: PLC0415

        if torch.cuda.is_available():
            text += f", {torch.cuda.get_device_name(0)}"
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return text
