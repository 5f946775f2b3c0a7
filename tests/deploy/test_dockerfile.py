"""The Dockerfile: hadolint finds nothing unexplained, and its stages, ports, user and context agree."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import yaml

from service.settings import Settings
from tests.deploy import dockerfile as df

ROOT = df.ROOT

HADOLINT = shutil.which("hadolint", path=str(Path(sys.executable).parent)) or shutil.which("hadolint")


def hadolint(*flags: str) -> list[dict]:
    """Findings of every severity (style and info included) as hadolint's JSON."""
    out = subprocess.run(
        [HADOLINT, "--no-fail", "-t", "style", "-f", "json", *flags, str(df.DOCKERFILE)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout or "[]")


def test_hadolint_reports_nothing() -> None:
    assert hadolint() == []


def test_every_ignore_pragma_is_explained_and_still_needed() -> None:
    """With pragmas off, each finding sits under a pragma naming it, and each pragma has a reason above it."""
    lines = df.DOCKERFILE.read_text().splitlines()
    findings = {(f["line"], f["code"]) for f in hadolint("--disable-ignore-pragma")}
    pragmas = {}
    for n, line in enumerate(lines, 1):
        if m := re.match(r"#\s*hadolint ignore=([\w,]+)$", line.strip()):
            assert lines[n - 2].startswith("#") and "hadolint" not in lines[n - 2], (
                f"line {n}: say why above the pragma"
            )
            pragmas[n + 1] = set(m[1].split(","))  # a pragma covers the next line
    assert findings == {(line, code) for line, codes in pragmas.items() for code in codes}


def test_runtime_stage_installs_no_torch_and_ships_the_exported_models() -> None:
    runtime = df.stage("runtime")
    assert not any("torch" in i.args for i in runtime if i.keyword == "RUN")
    (models,) = [i for i in runtime if i.keyword == "COPY" and "--from=export" in i.args]
    assert models.args.split()[-1].rstrip("/") == df.env("runtime")["PLANS_MODEL_DIR"]
    assert any(i.keyword == "RUN" and "plans-export" in i.args for i in df.stage("export"))


def test_port_healthcheck_user_and_stop_signal_agree() -> None:
    final = {i.keyword: i for i in df.stage("runtime")}
    cmd = final["CMD"].exec_form()
    port = cmd[cmd.index("--port") + 1]
    assert final["EXPOSE"].args.split() == [port, str(Settings.model_fields["grpc_port"].default)]  # HTTP, then gRPC
    probe = " ".join(final["HEALTHCHECK"].exec_form())
    assert f"http://127.0.0.1:{port}/v2/health/ready" in probe
    user, group = final["USER"].args.split(":")
    assert int(user) > 0 and int(group) > 0  # numeric, so runAsNonRoot can verify it
    assert final["STOPSIGNAL"].args == "SIGTERM"
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert final["ENTRYPOINT"].exec_form()[0] in scripts


def test_base_images_are_cuda13_cudnn9_and_the_same_ubuntu_for_cpu() -> None:
    base = df.build_args()["BASE_IMAGE"]
    m = re.fullmatch(r"nvidia/cuda:13\.\d+\.\d+-cudnn-runtime-ubuntu(\d+\.\d+)", base)
    assert m, base
    cpu = yaml.safe_load((ROOT / "deploy/compose.cpu.yaml").read_text().replace("!reset", ""))
    assert cpu["services"]["plans"]["build"]["args"]["BASE_IMAGE"] == f"ubuntu:{m[1]}"
    assert f"--build-arg BASE_IMAGE=ubuntu:{m[1]}" in df.DOCKERFILE.read_text()


def dockerignore_regex(pattern: str) -> re.Pattern:
    """Docker's pattern syntax: `**/` any directories, `*` and `?` within one path component."""
    text = re.escape(pattern.strip("/")).replace(r"\*\*/", "(.*/)?").replace(r"\*\*", ".*")
    return re.compile(text.replace(r"\*", "[^/]*").replace(r"\?", "[^/]"))


def sent_to_docker(path: str, rules: list[str]) -> bool:
    """Whether .dockerignore keeps `path` in the build context: the last rule matching it or a parent wins."""
    parts = path.split("/")
    keep = True
    for rule in rules:
        negate, pattern = rule.startswith("!"), dockerignore_regex(rule.lstrip("!"))
        if any(pattern.fullmatch("/".join(parts[:k])) for k in range(1, len(parts) + 1)):
            keep = negate
    return keep


def test_dockerignore_sends_every_copied_file_and_nothing_else() -> None:
    rules = [
        r.strip() for r in (ROOT / ".dockerignore").read_text().splitlines() if r.strip() and not r.startswith("#")
    ]
    tracked = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    for src in df.copy_sources():
        files = [f for f in tracked if f == src or f.startswith(src)]
        assert files, f"COPY {src}: nothing of it is committed"
        assert all(sent_to_docker(f, rules) for f in files), src
    assert not sent_to_docker("service/__pycache__/app.cpython-312.pyc", rules)
    for outside in (
        ".venv/bin/python",
        "tests/deploy/test_dockerfile.py",
        ".git/HEAD",
        "deploy/k8s/deployment.yaml",
        "bench/__main__.py",
    ):
        assert not sent_to_docker(outside, rules)


def test_no_syntax_directive_so_an_offline_build_needs_no_frontend_from_a_registry() -> None:
    """`# syntax=...` makes BuildKit pull that frontend image before building; the built-in one needs nothing."""
    directives = [line for line in df.DOCKERFILE.read_text().splitlines() if re.match(r"#\s*syntax\s*=", line, re.I)]
    assert directives == []


def test_home_is_the_volume_the_pod_can_write_under_its_read_only_root() -> None:
    """The image's user has no home directory: HOME must name one that exists in every base and is writable in
    the pod (the one emptyDir under readOnlyRootFilesystem)."""
    home = df.env("runtime")["HOME"]
    pod = yaml.safe_load((ROOT / "deploy/k8s/deployment.yaml").read_text())["spec"]["template"]["spec"]
    (container,) = pod["containers"]
    assert container["securityContext"]["readOnlyRootFilesystem"] is True
    writable = {m["mountPath"] for m in container["volumeMounts"] if not m.get("readOnly")}
    assert home in writable, (home, writable)


def test_every_build_arg_is_documented_with_its_default() -> None:
    text = (ROOT / "deploy/README.md").read_text()
    for name, default in df.build_args().items():
        assert f"`{name}`" in text and default in text, name


def test_only_the_export_stage_takes_a_torch_index() -> None:
    """torch is in [train] alone, which only the export stage installs; the runtime's pip never sees its index."""
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert not any(d.startswith("torch") for d in extras["dependencies"])
    assert any(d.startswith("torch==") for d in extras["optional-dependencies"]["train"])
    uses = {i.stage for i in df.instructions() if "TORCH_INDEX" in i.args}
    assert uses == {"export"}
