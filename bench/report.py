"""What every result file carries: the machine, the command, the time; and markdown tables."""

from __future__ import annotations

import json
import os
import platform
import sys
from collections.abc import Sequence
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path

import onnxruntime as ort


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine() -> dict[str, object]:
    """Cores, CPU model, memory, load, versions: enough to tell two result files' machines apart."""
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {
        "cpu": cpu_model(),
        "cores": os.cpu_count(),
        "memory_gib": round(mem, 1),
        "load_average_1_5_15": [round(x, 2) for x in os.getloadavg()],
        "os": platform.platform(),
        "python": platform.python_version(),
        "onnxruntime": ort.__version__,
        "torch": version("torch"),
        "providers": ort.get_available_providers(),
    }


def header(command: Sequence[str] | None = None) -> dict[str, object]:
    """The common head of a result JSON."""
    return {
        "command": " ".join(["plans-bench", *(command if command is not None else sys.argv[1:])]),
        "utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "machine": machine(),
    }


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    """A markdown table: columns are (title, key, format); a missing value prints as '-'."""

    def cell(row: dict, key: str, fmt: str) -> str:
        value = row.get(key)
        return "-" if value is None else format(value, fmt)

    lines = ["| " + " | ".join(c[0] for c in columns) + " |", "|" + "|".join("---" for _ in columns) + "|"]
    lines += ["| " + " | ".join(cell(r, k, f) for _, k, f in columns) + " |" for r in rows]
    return "\n".join(lines)


def write(out: Path, name: str, result: dict, markdown: str) -> None:
    """out/<name>.json and out/<name>.md (the machine and command on top of the table)."""
    out.mkdir(parents=True, exist_ok=True)
    result["machine"]["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    (out / f"{name}.json").write_text(json.dumps(result, indent=2) + "\n")
    m = result["machine"]
    head = (
        f"`{result['command']}` at {result['utc']} on {m['cores']} x {m['cpu']}, {m['memory_gib']} GiB, "
        f"load average {m['load_average_1_5_15']} at the start, {m['load_average_end']} at the end (1/5/15 min)\n\n"
    )
    (out / f"{name}.md").write_text(head + markdown + "\n")
