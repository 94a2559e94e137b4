"""One line about the machine a figure came from (every reported figure says it).

Examples:
    >>> "cores" in machine_summary()
    True
"""

from __future__ import annotations

import os
import platform

__all__ = ["cpu_model", "machine_summary"]


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or what ``platform`` knows."""
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_summary() -> str:
    """``"<cpu model> (<arch>), <n> cores[, <gpu>]"``."""
    text = f"{cpu_model()} ({platform.machine()}), {os.cpu_count()} cores"
    try:
        import torch  # noqa: PLC0415

        if torch.cuda.is_available():
            text += f", {torch.cuda.get_device_name(0)}"
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return text
