"""First light: seconds from starting ``fwm-gym demo`` on an empty cache to its first imagined step.

What a new user waits for right after ``pip install``: each run gets a fresh ``FWM_GYM_CACHE`` and
``HF_HOME`` (so the embedded GGUF is assembled and dequantised again), and this script stamps every
line the demo prints with the seconds since the process started. Usage::

    python benchmarks/bench_first_light.py [--runs 2] [--steps 2] [-- extra demo arguments]

It prints the CPU, the load average before and after each run, and per run: the reset, the LLM's
model load (the demo's own log line) and the first imagined step of each predictor, as seconds
since process start. The process's files are in the OS page cache after the first run (as they are
after an install); the model caches are not.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_step import cpu_flags, cpu_name

_MARKS = {
    "reset": re.compile(r"^reset from"),
    "llm loaded": re.compile(r"Loaded the embedded"),
    "first step": re.compile(r"^\s*(\S+): first imagined step"),
}


def one_run(steps: int, extra: list[str]) -> dict[str, float]:
    """One fresh-cache demo; the seconds since its start at which each mark's line came."""
    with tempfile.TemporaryDirectory() as cache, tempfile.TemporaryDirectory() as hf, tempfile.TemporaryDirectory() as out:
        env = dict(os.environ, FWM_GYM_CACHE=cache, HF_HOME=hf, PYTHONUNBUFFERED="1", HF_HUB_DISABLE_PROGRESS_BARS="1")
        cmd = ["fwm-gym", "demo", "--steps", str(steps), "--out", out, *extra]
        start = time.perf_counter()
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=out)
        marks: dict[str, float] = {}
        assert proc.stdout is not None
        for line in proc.stdout:
            now = time.perf_counter() - start
            for name, pattern in _MARKS.items():
                m = pattern.search(line)
                if m:
                    marks[f"first step ({m.group(1)})" if name == "first step" else name] = now
        if proc.wait() != 0:
            raise SystemExit(f"{' '.join(cmd)} exited with {proc.returncode}")
        marks["exit"] = time.perf_counter() - start
        return marks


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=2)
    parser.add_argument("--steps", type=int, default=2)
    args, extra = parser.parse_known_args()
    extra = [a for a in extra if a != "--"]
    print(f"CPU: {cpu_name()} ({cpu_flags()}); {os.cpu_count()} cores")
    for i in range(args.runs):
        before = os.getloadavg()[0]
        marks = one_run(args.steps, extra)
        row = ", ".join(f"{name} {t:.1f} s" for name, t in marks.items())
        print(f"run {i + 1} (load {before:.2f} -> {os.getloadavg()[0]:.2f}): {row}")


if __name__ == "__main__":
    main()
