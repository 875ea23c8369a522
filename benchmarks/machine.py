"""Describe the machine a benchmark ran on, for its results file."""

from __future__ import annotations

import os
import platform
import sys
from datetime import datetime, timezone


def describe() -> str:
    """Platform, CPU model, core count, memory and library versions, one per line."""
    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    memory = "unknown"
    try:
        with open("/proc/meminfo") as fh:
            kib = int(fh.readline().split()[1])
            memory = f"{kib / 2**20:.1f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    import numpy

    versions = [f"python {sys.version.split()[0]}", f"numpy {numpy.__version__}"]
    for name in ("scipy", "numba"):
        try:
            versions.append(f"{name} {__import__(name).__version__}")
        except ImportError:
            pass
    return "\n".join([
        f"date: {datetime.now(timezone.utc).isoformat(timespec='seconds')}",
        f"platform: {platform.platform()}",
        f"cpu: {cpu}",
        f"cores: {os.cpu_count()}",
        f"memory: {memory}",
        "versions: " + ", ".join(versions),
    ])
