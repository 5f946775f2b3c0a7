"""The serving image gets the fast event loop and HTTP parser the benchmarks measure (uvloop, httptools)."""

from __future__ import annotations

import subprocess
import sys
from importlib.metadata import requires

from packaging.requirements import Requirement

from tests.deploy import dockerfile as df

SCRIPT = df.ROOT / "deploy" / "runtime_requirements.py"


def image_requirements() -> dict[str, Requirement]:
    """What the Dockerfile installs: the script's output, run the way the image runs it."""
    out = subprocess.run(
        [sys.executable, str(SCRIPT), str(df.ROOT / "pyproject.toml")],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    )
    return {(r := Requirement(line)).name.lower(): r for line in out.stdout.splitlines() if line.strip()}


def test_image_requirements_pull_in_uvloop_and_httptools_through_uvicorn_standard():
    uvicorn = image_requirements()["uvicorn"]
    assert "standard" in uvicorn.extras and str(uvicorn.specifier).startswith("==")
    # uvicorn's own metadata (not ours) says what its standard extra installs
    extra = [Requirement(r) for r in requires("uvicorn") or [] if "standard" in r]
    assert {"uvloop", "httptools"} <= {r.name for r in extra}
