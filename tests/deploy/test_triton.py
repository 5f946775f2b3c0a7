"""deploy/triton/README.md agrees with the repository that `plans-export --triton-repo` writes."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from export.triton import write_repository

GUIDE = Path(__file__).resolve().parents[2] / "deploy" / "triton" / "README.md"


@pytest.fixture(scope="module")
def repo(tiny_model_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The export's Triton writer (what --triton-repo calls) over the tiny fp32 graphs of both presets."""
    out = tmp_path_factory.mktemp("triton-repo")
    for preset_dir in sorted(p for p in tiny_model_dir.iterdir() if p.is_dir()):
        write_repository(out, preset_dir.name, {f.stem: f for f in preset_dir.glob("*.onnx") if "." not in f.stem})
    return out


def config_names(config: str, block: str) -> list[str]:
    """Tensor names of the `input [...]` or `output [...]` block of a config.pbtxt."""
    body = re.search(rf"^{block} \[(.*?)^\]", config, re.S | re.M)[1]
    return re.findall(r'name: "(\w+)"', body)


def test_guide_mounts_the_directory_the_export_writes() -> None:
    text = GUIDE.read_text()
    (written,) = re.findall(r"plans-export .*--triton-repo (\S+)", text)
    (host, target) = re.findall(r'-v "\$PWD/([^:]+):([^:"]+)', text)[0]
    assert host == written and f"--model-repository={target}" in text


def test_guide_lists_exactly_the_models_written(repo: Path) -> None:
    written = {p.name for p in repo.iterdir()}
    listed = set(re.findall(r"^  (\w+)/ +config\.pbtxt +1/model\.onnx", GUIDE.read_text(), re.M))
    assert listed == written
    for name in written:
        assert (repo / name / "config.pbtxt").is_file() and (repo / name / "1" / "model.onnx").is_file()


def test_client_example_uses_the_inputs_and_outputs_of_its_model(repo: Path) -> None:
    code = GUIDE.read_text().split("```python")[1].split("```")[0]
    (model,) = re.findall(r'client\.infer\("(\w+)"', code)
    config = (repo / model / "config.pbtxt").read_text()
    assert re.findall(r'tensor\("(\w+)"', code) == config_names(config, "input")
    (outputs,) = re.findall(r"for n in \(([^)]*)\)", code)
    assert set(re.findall(r'"(\w+)"', outputs)) <= set(config_names(config, "output"))
    assert (
        "reshape: { shape: [ ] }" in config and 'tensor("lam", np.ones((B, 1)' in code
    )  # (B,) graph input sent as (B, 1)
