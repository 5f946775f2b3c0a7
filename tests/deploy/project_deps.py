"""What `pip install .` puts in the serving image: pyproject.toml's requirements, followed through the installed
distributions' own metadata (their Requires-Dist, markers evaluated on this machine). Not named packaging.py:
ray_serve_check.py runs with this folder first on sys.path, and would import it for the `packaging` distribution."""

from __future__ import annotations

import tomllib
from importlib import metadata

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from tests.deploy.dockerfile import ROOT

TRAINING = ("torch", "matplotlib", "onnxscript", "tqdm")  # model/ and export/ only: never in the image
VENV_BOOTSTRAP = {"pip"}  # what `python3 -m venv` (the image's base stage) installs by itself


def project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def requirements(extra: str | None = None) -> list[Requirement]:
    """pyproject's base dependencies (None: what `pip install .` installs), or those of one extra."""
    spec = project()
    return [Requirement(r) for r in (spec["dependencies"] if extra is None else spec["optional-dependencies"][extra])]


def closure(roots: list[Requirement]) -> set[str]:
    """The distributions `roots` install: each one, then what its installed metadata requires (with the extras
    asked of it), transitively; normalised names."""
    names: set[str] = set()
    seen: set[tuple[str, str]] = set()
    todo = list(roots)
    while todo:
        req = todo.pop()
        name = canonicalize_name(req.name)
        names.add(name)
        for extra in ("", *sorted(req.extras)):
            if (name, extra) in seen:
                continue
            seen.add((name, extra))
            for dep in map(Requirement, metadata.requires(name) or []):
                if dep.marker is None or dep.marker.evaluate({"extra": extra}):
                    todo.append(dep)
    return names


def image_distributions() -> set[str]:
    """The distributions of the runtime image: the venv's own, ours (its modules: see test_entrypoint), the base."""
    return VENV_BOOTSTRAP | {canonicalize_name(project()["name"])} | closure(requirements())


def modules_outside(distributions: set[str]) -> set[str]:
    """Top-level modules installed here that none of `distributions` provides."""
    return {
        module
        for module, owners in metadata.packages_distributions().items()
        if not {canonicalize_name(d) for d in owners} & distributions
    }
