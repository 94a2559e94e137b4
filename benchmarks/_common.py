"""What every benchmark prints about the machine it ran on."""

from __future__ import annotations

import os
import platform

import torch

from uatorchrl.machine import cpu_model


def machine_line() -> str:
    """One line: CPU model, architecture, cores, torch version and threads, load average."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"machine: {cpu_model()} ({platform.machine()}), {os.cpu_count()} CPUs, "
        f"torch {torch.__version__} with {torch.get_num_threads()} threads, load avg {load:.2f}"
    )
