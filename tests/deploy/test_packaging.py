"""Packaging: `pip install .` is the service without torch, `[train]` adds what model/ and export/ need, and the
image and `make test` install from these extras, not from lists of their own."""

from __future__ import annotations

import re
import shlex

from packaging.utils import canonicalize_name

from tests.deploy import dockerfile as df
from tests.deploy import project_deps as pk

SERVING = {"onnxruntime-gpu", "fastapi", "uvicorn", "uvloop", "httptools", "grpcio", "onnx", "safetensors"}


def test_the_base_install_reaches_no_training_package_and_train_reaches_them_all() -> None:
    """Followed through every dependency's own metadata: nothing of the base pulls torch in by the back door."""
    base = pk.closure(pk.requirements())
    assert not base & set(pk.TRAINING), sorted(base & set(pk.TRAINING))
    assert SERVING <= base
    assert set(pk.TRAINING) <= pk.closure(pk.requirements("train"))


def test_the_test_extra_pulls_no_ray() -> None:
    assert "ray" not in pk.closure(pk.requirements("test"))
    assert "ray" in pk.closure(pk.requirements("ray"))  # the check itself can fail


def test_every_requirement_is_pinned_exactly_and_torch_is_the_local_build() -> None:
    extras = pk.project()["optional-dependencies"]
    for req in pk.requirements() + [r for name in extras for r in pk.requirements(name)]:
        assert req.name == "plans" or (len(req.specifier) == 1 and next(iter(req.specifier)).operator == "=="), req
    (torch,) = [r for r in pk.requirements("train") if r.name == "torch"]
    assert str(torch.specifier) == "==2.13.0"  # what lies on disk here; a plain torch pulls a CUDA build


def pip_targets(stage: str) -> list[str]:
    """What each `pip install` of a Dockerfile stage installs (its non-option arguments)."""
    targets = []
    for i in df.stage(stage):
        for command in i.args.split("&&") if i.keyword == "RUN" else []:
            words = shlex.split(command)
            while words and "=" in words[0] and not words[0].startswith("-"):  # VAR=value before the command
                words = words[1:]
            if words[:2] != ["pip", "install"]:
                continue
            rest = iter(words[2:])
            for word in rest:
                if word in ("--extra-index-url", "--index-url", "-r", "--requirement", "-c"):
                    targets.append(f"{word} {next(rest)}")
                elif not word.startswith("-"):
                    targets.append(word)
    return targets


def test_the_image_installs_the_project_from_its_own_metadata() -> None:
    """runtime: only the project, with no extra (its dependencies, then its code); export: the train extra."""
    assert pip_targets("runtime") == ["/tmp/src", "/tmp/src"]
    export = pip_targets("export")
    assert "./[train]" in export and all(t in ("./[train]", ".") or t.startswith("--extra-index-url") for t in export)


def test_make_installs_extras_that_exist_and_what_make_test_needs() -> None:
    """pip only warns about an extra a project lacks, and installs the rest: a typo would go unseen."""
    makefile = (df.ROOT / "Makefile").read_text()
    (extras,) = re.findall(r"^EXTRAS := (.+)$", makefile, re.M)
    names = {canonicalize_name(e) for e in extras.split(",")}
    assert names <= set(pk.project()["optional-dependencies"]) and {"train", "test", "ray"} <= names
    assert "pip install --quiet -e '.[$(EXTRAS)]'" in makefile
