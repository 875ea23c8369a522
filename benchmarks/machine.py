"""Describe the machine a benchmark ran on, for its results file."""

from __future__ import annotations

import os
import platform
import sys
from datetime import datetime, timezone


def machine_facts() -> dict:
    """Date, platform, CPU model, cores, memory, load average and library versions."""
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
    facts = {
        "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "memory": memory,
        "load_average": [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None,
        "python": sys.version.split()[0],
    }
    for name in ("numpy", "scipy", "numba"):
        try:
            facts[name] = __import__(name).__version__
        except ImportError:
            pass
    return facts


def describe() -> str:
    """:func:`machine_facts`, one ``key: value`` per line."""
    return "\n".join(f"{key}: {value}" for key, value in machine_facts().items())


def load_average() -> str:
    """The 1-, 5- and 15-minute load averages, for lines written during a run."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "unknown"


def append_results(path, lines: list[str]) -> str:
    """Close ``lines`` with the load average, print them and append them to ``path``; returns the text."""
    text = "\n".join(lines + [f"load average at the end: {load_average()} (machine shared with other work)"]) + "\n"
    print(text)
    with open(path, "a") as fh:
        fh.write(("\n" if fh.tell() else "") + text)
    return text


def write_results(path, lines: list[str]) -> str:
    """Write ``lines`` to ``path`` (its folder made if needed) and print them; returns the text."""
    from pathlib import Path

    text = "\n".join(lines) + "\n"
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(text)
    print(text, end="")
    return text
