"""What the benchmark scripts record about the machine they ran on, and how they print and write their results."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path


def first_processor_fields(cpuinfo: str | None = None) -> dict[str, str]:
    """
    :param cpuinfo: the text of ``/proc/cpuinfo`` (read from the machine when ``None``)
    :return: the fields of its first processor's block (``model name``, ``cpu family``, ...), empty where the OS has
        no ``/proc/cpuinfo``
    """
    if cpuinfo is None:
        path = Path("/proc/cpuinfo")
        if not path.exists():
            return {}
        cpuinfo = path.read_text()
    fields: dict[str, str] = {}
    for line in cpuinfo.splitlines():
        if not line.strip():
            break  # the first processor's block ends
        key, _, value = line.partition(":")
        fields.setdefault(key.strip(), value.strip())
    return fields


def cpu_model() -> str:
    """The CPU's model name from ``/proc/cpuinfo`` (``platform.processor()`` elsewhere)."""
    return first_processor_fields().get("model name") or platform.processor() or "unknown"


def cpu_family_model(cpuinfo: str | None = None) -> str | None:
    """The CPU's family and model numbers, as ``family 26 model 2``: CPUs that share a model name (``AMD EPYC``
    on a virtual machine) can be different generations, and so differ in speed.

    :param cpuinfo: the text of ``/proc/cpuinfo`` (read from the machine when ``None``)
    :return: the numbers of its first processor, None where ``/proc/cpuinfo`` does not give both (not Linux, not x86)
    """
    fields = first_processor_fields(cpuinfo)
    family, model = fields.get("cpu family"), fields.get("model")
    return f"family {family} model {model}" if family and model else None


def load_average() -> list[float] | None:
    """The 1, 5 and 15 minute load averages, where the OS gives them."""
    return list(os.getloadavg()) if hasattr(os, "getloadavg") else None


def report(results: dict, path: Path | None) -> None:
    """Print ``results`` as indented JSON and, when ``path`` is given, write it there (parent folders created)."""
    text = json.dumps(results, indent=2)
    print(text)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text + "\n")
