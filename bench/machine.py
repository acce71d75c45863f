"""The machine a benchmark ran on, for its printed header, and the JSON line a benchmark ends
with (imported by the scripts beside it)."""

from __future__ import annotations

import json
import platform
from pathlib import Path


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (Linux), else what ``platform`` says."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def emit_json(out: dict, path: Path | None = None) -> int:
    """Print ``out`` as the benchmark's closing JSON line, write it indented to ``path`` when
    one is given, and return 0 (the script's exit status)."""
    print(json.dumps(out))
    if path is not None:
        Path(path).write_text(json.dumps(out, indent=1))
    return 0
