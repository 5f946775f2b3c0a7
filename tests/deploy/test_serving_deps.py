"""The serving image gets the fast event loop and HTTP parser the benchmarks measure (uvloop, httptools)."""

from __future__ import annotations

from importlib.metadata import requires

from packaging.requirements import Requirement

from tests.deploy import project_deps as pk


def image_requirements() -> dict[str, Requirement]:
    """What the Dockerfile installs: `pip install .`, pyproject's base dependencies (test_packaging.py)."""
    return {r.name.lower(): r for r in pk.requirements()}


def test_image_requirements_pull_in_uvloop_and_httptools_through_uvicorn_standard():
    uvicorn = image_requirements()["uvicorn"]
    assert "standard" in uvicorn.extras and str(uvicorn.specifier).startswith("==")
    # uvicorn's own metadata (not ours) says what its standard extra installs
    extra = [Requirement(r) for r in requires("uvicorn") or [] if "standard" in r]
    assert {"uvloop", "httptools"} <= {r.name for r in extra}
