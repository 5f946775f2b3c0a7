"""Every Python and shell block of README.md, docs/api.md and deploy/README.md runs against a real plans-serve
(the shipped wote weights, exported once), and prints what the text says it prints.

A block that cannot run here says why on the line above its fence (`<!-- not run: docker ... -->`); it is then no
test at all, not a skipped one. What a block prints is the plain fence right after it, or the comment after a
`print(...)` (`# [171]`); `...` in either stands for anything (timings).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from bench import server as bench_server

ROOT = Path(__file__).resolve().parents[1]
DOCS = ("README.md", "docs/api.md", "deploy/README.md")
RUNNABLE = {"python", "sh", "bash"}
NOT_RUN = re.compile(r"<!-- not run: (.+) -->")
PRINTS = re.compile(r"^\s*print\(.*\)\s*# (.+)$")  # a print whose comment is its output
HTTP, GRPC = "127.0.0.1:8000", "127.0.0.1:8001"  # the addresses the docs use (make run's)


@dataclass(frozen=True)
class Block:
    doc: str
    line: int  # of the opening fence
    lang: str
    code: str
    not_run: str | None  # why, when it cannot run here
    shown: str | None  # the output the text shows, if any

    @property
    def name(self) -> str:
        return f"{self.doc}:{self.line}"


def fences(lines: list[str]) -> Iterator[tuple[int, int, str]]:
    """(opening line index, closing line index, language) of each fenced block."""
    start, lang = None, ""
    for n, line in enumerate(lines):
        if not line.startswith("```"):
            continue
        if start is None:
            start, lang = n, line[3:].strip()
        else:
            yield start, n, lang
            start = None


def blocks(doc: str) -> list[Block]:
    lines = (ROOT / doc).read_text().splitlines()
    found = list(fences(lines))
    out = []
    for i, (start, end, lang) in enumerate(found):
        if lang not in RUNNABLE:
            continue
        above = next((line for line in reversed(lines[:start]) if line.strip()), "")
        reason = NOT_RUN.fullmatch(above.strip())
        shown = None
        if (
            i + 1 < len(found)
            and found[i + 1][2] == ""
            and not any(s.strip() for s in lines[end + 1 : found[i + 1][0]])
        ):
            shown = "\n".join(lines[found[i + 1][0] + 1 : found[i + 1][1]])
        code = "\n".join(lines[start + 1 : end])
        out.append(Block(doc, start + 1, lang, code, reason[1] if reason else None, shown))
    return out


ALL = [b for doc in DOCS for b in blocks(doc)]


def expected_lines(block: Block) -> list[str] | None:
    """What the block must print, line by line: the output fence, else the comments of its prints."""
    if block.shown is not None:
        return block.shown.splitlines()
    comments = [m[1].strip() for line in block.code.splitlines() if (m := PRINTS.match(line))]
    return comments or None


def matches(expected: str, got: str) -> bool:
    pattern = ".*".join(re.escape(part) for part in expected.split("..."))
    return re.fullmatch(pattern, got.strip()) is not None


def test_the_extractor_finds_the_quick_start_and_its_output():
    (quick,) = [b for b in ALL if b.doc == "README.md" and "best anchor" in b.code]
    assert quick.not_run is None and quick.shown is not None and quick.shown.startswith("best anchor ")


@pytest.fixture(scope="module")
def shipped_models(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped wote weights exported as `make run` exports them (kept in pytest's cache; --if-stale)."""
    store = getattr(request.config, "cache", None)
    out = store.mkdir("plans-docs-models") if store else tmp_path_factory.mktemp("plans-docs-models")
    argv = [sys.executable, "-m", "export.cli", "--checkpoint", str(ROOT / "weights/wote.safetensors")]
    subprocess.run([*argv, "--out", str(out), "--if-stale"], cwd=ROOT, check=True, capture_output=True, timeout=600)
    return out


@pytest.fixture(scope="module")
def docs_server(shipped_models: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    """plans-serve over the shipped wote graphs, shared memory on (api.md's example uses it): (HTTP, gRPC)."""
    log = tmp_path_factory.mktemp("docs-server") / "serve.log"
    env = {"PLANS_SHARED_MEMORY": "true", "PLANS_THREADS": "1"}
    with bench_server.service(shipped_models, ["wote"], log, env, workers=1) as srv:
        yield f"127.0.0.1:{srv.port}", f"127.0.0.1:{srv.env['PLANS_GRPC_PORT']}"


def run(block: Block, http: str, grpc: str, cwd: Path) -> subprocess.CompletedProcess:
    """The block as a user runs it from the repository, against the test's server; `cwd` is a scratch copy of
    the repository's entrance (examples/ and .venv/ linked) so that files a block writes land there."""
    code = block.code.replace(HTTP, http).replace(GRPC, grpc)
    for name in ("examples", ".venv"):
        (cwd / name).symlink_to(ROOT / name)
    argv = [sys.executable, "-c", code] if block.lang == "python" else ["bash", "-euo", "pipefail", "-c", code]
    env = os.environ | {"PYTHONPATH": str(ROOT)}
    return subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize("block", [b for b in ALL if b.not_run is None], ids=lambda b: b.name)
def test_the_block_runs_and_prints_what_the_text_shows(block, docs_server, tmp_path):
    done = run(block, *docs_server, tmp_path)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-3000:]
    want = expected_lines(block)
    if want is None:
        return
    got = done.stdout.strip().splitlines()
    assert len(got) == len(want) and all(matches(w, g) for w, g in zip(want, got, strict=True)), (want, got)


def test_the_ready_line_the_readme_quotes_is_the_one_plans_serve_logs_for_make_run():
    """tests/service/test_logs.py checks that a real two-worker server logs this line once, after both are warm."""
    from service.workers import ready_message

    quoted = re.search(r"`(ready on http://[^`]+)`", (ROOT / "README.md").read_text())
    assert quoted is not None
    assert quoted[1] == ready_message("127.0.0.1", 8000, 2, ["wote", "resworld"], 8001)  # make run's, on 2 cores
