"""`plans-export`: checkpoints -> verified ONNX graphs (fp32, ORT-optimised, optional fp16), a manifest,
and optionally a Triton model repository."""

from __future__ import annotations

import argparse
import contextlib
import logging
import time
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from tqdm import tqdm
from tqdm.contrib.logging import logging_redirect_tqdm

from export.onnx_export import export_graph, preset_metadata, tool_versions
from export.triton import write_repository
from export.variants import FP32_OPS, fused_ops, optimize, to_fp16
from export.verify import check_onnx, parity
from model.checkpoint import load_checkpoint
from model.cli import HelpFormatter
from model.contract import CONTRACT_VERSION, DIM_RANGES, PARITY_TOLERANCE
from model.manifest import is_current, sha256_file, write_manifest

log = logging.getLogger("plans.export")
NOISY_LOGGERS = ("torch.onnx", "torch.export", "torch._dynamo", "torch.fx", "onnxscript", "onnx_ir")


@contextlib.contextmanager
def quiet() -> Iterator[None]:
    """Silence the exporter's warnings and info logs (torchvision ops, deprecations, constant folding)."""
    levels = {name: logging.getLogger(name).level for name in NOISY_LOGGERS}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in NOISY_LOGGERS:
            logging.getLogger(name).setLevel(logging.ERROR)
        try:
            yield
        finally:
            for name, level in levels.items():
                logging.getLogger(name).setLevel(level)


def export_graph_files(model, graph: str, root: Path, meta: dict[str, str], fp16: bool) -> dict[str, Any]:
    """One graph: export, check, optimise, convert, verify each file; returns its manifest entry."""
    t0 = time.perf_counter()
    fp32 = export_graph(model, graph, root / f"{graph}.onnx", meta)
    seconds = time.perf_counter() - t0
    check_onnx(fp32)
    files = {"fp32": fp32, "opt": optimize(fp32, root / f"{graph}.opt.onnx")}
    if fp16:
        files["fp16"] = to_fp16(fp32, root / f"{graph}.fp16.onnx")
        check_onnx(files["fp16"])
    checks = {variant: parity(model, graph, path, variant).as_dict() for variant, path in files.items()}
    entry = {
        "files": {v: p.name for v, p in files.items()},
        "fused_ops": fused_ops(fp32, files["opt"]),
        "parity": checks,
        "export_seconds": round(seconds, 2),
    }
    log.info(
        "%s/%s: exported in %.1f s, worst rel. error %s, fused %s",
        meta["preset"],
        graph,
        seconds,
        {v: f"{max(c['rel_error'].values()):.1e}" for v, c in checks.items()},
        entry["fused_ops"],
    )
    return entry


def export_checkpoint(
    checkpoint: str | Path,
    out_dir: str | Path,
    fp16: bool = False,
    triton_repo: str | Path | None = None,
    dim_ranges: dict[str, tuple[int, int]] = DIM_RANGES,
) -> dict[str, Any]:
    """Export every graph of one checkpoint to out_dir/<preset>/ with manifest.json; returns the manifest."""
    model = load_checkpoint(checkpoint)
    digest = sha256_file(checkpoint)
    meta = preset_metadata(model, digest, dim_ranges)
    root = Path(out_dir) / model.cfg.name
    root.mkdir(parents=True, exist_ok=True)
    with quiet():
        bar = tqdm(model.graph_names, desc=f"export {model.cfg.name}", unit="graph", disable=None)  # off if no TTY
        graphs = {g: export_graph_files(model, g, root, meta, fp16) for g in bar}
    manifest = {
        "preset": model.cfg.name,
        "config": model.cfg.to_dict(),
        "contract_version": CONTRACT_VERSION,
        "checkpoint": Path(checkpoint).name,
        "checkpoint_sha256": digest,
        "versions": tool_versions(),
        "tolerance": {v: PARITY_TOLERANCE[v] for v in ("fp32", "opt", "fp16") if v != "fp16" or fp16},
        "fp16_kept_fp32_ops": list(FP32_OPS),
        "graphs": graphs,
        "files": [name for g in graphs.values() for name in g["files"].values()],
    }
    write_manifest(root, manifest)
    if triton_repo is not None:
        write_repository(triton_repo, model.cfg.name, {g: root / f"{g}.onnx" for g in graphs})
    return manifest


def checkpoints(args: argparse.Namespace) -> list[Path]:
    """The --checkpoint files plus every *.safetensors in --weights-dir, in a stable order."""
    found = [Path(c) for c in args.checkpoint or []]
    if args.weights_dir:
        found += sorted(Path(args.weights_dir).glob("*.safetensors"))
    if not found:
        raise SystemExit("plans-export: give --checkpoint CKPT (repeatable) or --weights-dir DIR")
    missing = [str(c) for c in found if not c.is_file()]
    if missing:
        raise SystemExit(f"plans-export: checkpoint not found: {', '.join(missing)}")
    return found


def dim_range(text: str) -> tuple[str, tuple[int, int]]:
    """`anchors=1:512` -> ("anchors", (1, 512)), for --dim-range."""
    name, _, bounds = text.partition("=")
    lo, _, hi = bounds.partition(":")
    if name not in DIM_RANGES or not (lo.isdigit() and hi.isdigit()) or not 1 <= int(lo) <= int(hi):
        names = ", ".join(DIM_RANGES)
        raise argparse.ArgumentTypeError(f"expected NAME=MIN:MAX with 1 <= MIN <= MAX, NAME one of {names}")
    return name, (int(lo), int(hi))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="plans-export", description=__doc__, formatter_class=HelpFormatter)
    parser.add_argument("--checkpoint", action="append", help="a .safetensors checkpoint (repeat for several presets)")
    parser.add_argument("--weights-dir", help="export every *.safetensors checkpoint in this dir")
    parser.add_argument(
        "--out", required=True, help="output dir: <out>/<preset>/<graph>[.opt|.fp16].onnx + manifest.json"
    )
    parser.add_argument("--fp16", action="store_true", help="also write <graph>.fp16.onnx (fp32 on the wire)")
    parser.add_argument("--triton-repo", help="also lay out a Triton model repository here")
    parser.add_argument(
        "--if-stale", action="store_true", help="skip a checkpoint whose export in --out is intact and current"
    )
    parser.add_argument(
        "--dim-range",
        type=dim_range,
        action="append",
        default=[],
        metavar="NAME=MIN:MAX",
        help=f"narrow or widen one dynamic dim (the service enforces it); defaults: {DIM_RANGES}",
    )
    args = parser.parse_args(argv)
    ranges = DIM_RANGES | dict(args.dim_range)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    written = []
    with logging_redirect_tqdm():  # log lines above the progress bar, not through it
        for ckpt in checkpoints(args):
            if args.if_stale and is_current(args.out, ckpt):
                log.info("%s: export in %s is current, skipped", ckpt, args.out)
                continue
            manifest = export_checkpoint(
                ckpt, args.out, fp16=args.fp16, triton_repo=args.triton_repo, dim_ranges=ranges
            )
            written.append(f"{Path(args.out) / manifest['preset']} ({len(manifest['files'])} files + manifest.json)")
            log.info("%s -> %s", ckpt, written[-1])
    log.info("wrote %s", ", ".join(written) if written else f"nothing: every export in {args.out} is current")
    if args.triton_repo and written:
        log.info("wrote the Triton model repository %s", args.triton_repo)


if __name__ == "__main__":
    main()
