"""The manifest: every file with its sha256; missing, truncated and altered files named; staleness."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys

import pytest

from model.manifest import MANIFEST, IntegrityError, is_current, read_manifest, sha256_file, verify
from tests.helpers.checkpoints import write_checkpoint


def test_manifest_lists_every_graph_file_with_its_sha256(exported):
    for preset in ("wote", "resworld"):
        d = exported.preset_dir(preset)
        manifest = verify(d)
        on_disk = sorted(p.name for p in d.glob("*.onnx"))
        assert sorted(manifest["files"]) == on_disk
        for name, entry in manifest["files"].items():
            assert entry["sha256"] == hashlib.sha256((d / name).read_bytes()).hexdigest()
            assert entry["bytes"] == (d / name).stat().st_size
        assert manifest["checkpoint_sha256"] == hashlib.sha256(exported.checkpoints[preset].read_bytes()).hexdigest()
        assert {"torch", "onnx", "onnxruntime", "opset"} <= set(manifest["versions"])


@pytest.fixture
def copy_of_wote(exported, tmp_path):
    d = tmp_path / "wote"
    shutil.copytree(exported.preset_dir("wote"), d)
    return d


def test_missing_file_is_named(copy_of_wote):
    (copy_of_wote / "rule.fp16.onnx").unlink()
    with pytest.raises(IntegrityError, match=r"rule\.fp16\.onnx.*missing"):
        verify(copy_of_wote)


def test_truncated_file_is_named(copy_of_wote):
    path = copy_of_wote / "learned.onnx"
    path.write_bytes(path.read_bytes()[:1000])
    with pytest.raises(IntegrityError, match=r"learned\.onnx.*truncated"):
        verify(copy_of_wote)


def test_altered_file_of_the_same_size_is_named(copy_of_wote):
    path = copy_of_wote / "residual.opt.onnx"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(IntegrityError, match=r"residual\.opt\.onnx.*sha256"):
        verify(copy_of_wote)


def test_missing_or_broken_manifest_is_named(copy_of_wote):
    (copy_of_wote / MANIFEST).write_text("{not json")
    with pytest.raises(IntegrityError, match="manifest.json.*JSON"):
        read_manifest(copy_of_wote)
    (copy_of_wote / MANIFEST).unlink()
    with pytest.raises(IntegrityError, match="manifest.json.*missing"):
        verify(copy_of_wote)


def test_is_current_only_for_the_same_checkpoint_and_intact_files(exported, copy_of_wote, tmp_path):
    assert is_current(exported.out, exported.checkpoints["wote"])
    assert is_current(exported.out, exported.checkpoints["resworld"])
    retrained = write_checkpoint("wote", tmp_path / "retrained.safetensors", seed=7)
    assert sha256_file(retrained) != sha256_file(exported.checkpoints["wote"])
    assert not is_current(exported.out, retrained)
    (copy_of_wote / "style.onnx").write_bytes(b"")
    assert not is_current(tmp_path, exported.checkpoints["wote"])  # tmp_path/wote is the tampered copy
    assert not is_current(tmp_path / "nowhere", exported.checkpoints["wote"])


def test_contract_and_manifest_import_with_torch_onnx_and_onnxruntime_blocked():
    """The service reads both at startup and has none of these: a None entry in sys.modules makes `import` fail."""
    code = (
        "import sys; sys.modules.update(torch=None, onnx=None, onnxruntime=None); import model.contract, model.manifest"
    )
    subprocess.run([sys.executable, "-c", code], check=True)
