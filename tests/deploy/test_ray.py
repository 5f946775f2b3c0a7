"""deploy/ray: the serve config validates against Ray's schema; the app runs as two replicas behind Ray's proxy."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[2]
pytest.importorskip("ray", reason="Ray is the [ray] extra (make installs it): pip install -e '.[ray]'")
from ray.serve.schema import ServeDeploySchema  # noqa: E402

from deploy.ray.serve_app import build  # noqa: E402

CHECK_TIMEOUT_S = 300


def test_serve_config_is_valid_for_ray_and_its_args_build_the_app() -> None:
    config = yaml.safe_load((ROOT / "deploy/ray/serve_config.yaml").read_text())
    schema = ServeDeploySchema.model_validate(config)
    (app,) = schema.applications
    assert app.import_path == "deploy.ray.serve_app:build" and app.route_prefix == "/"
    assert schema.http_options.port == 8000
    (dep,) = app.deployments
    assert dep.name == "plans" and dep.ray_actor_options.num_gpus == 1
    assert dep.autoscaling_config["min_replicas"] < dep.autoscaling_config["max_replicas"]
    built = build(dict(app.args))  # the builder accepts the file's args (settings validated on the driver)
    assert built is not None


def test_build_rejects_bad_settings_before_any_replica_starts() -> None:
    with pytest.raises(ValueError, match="PLANS_MODELS"):
        build({"models": "nope"})


# New network and PID namespaces: only loopback exists, so Ray's servers (Serve's replica gRPC
# server binds every interface) are reachable from nowhere else, and when the check ends or is
# killed every Ray process in the namespace dies with it.
UNSHARE = ["unshare", "--net", "--pid", "--fork", "--kill-child", "--mount-proc"]


def namespaced(argv: list[str]) -> list[str]:
    """`argv` inside fresh namespaces with loopback up (skip where this machine cannot make them)."""
    probe = subprocess.run([*UNSHARE, "ip", "link", "set", "lo", "up"], capture_output=True, timeout=10)
    if probe.returncode != 0:
        pytest.skip(f"cannot make network and PID namespaces here: {probe.stderr.decode().strip()}")
    return [*UNSHARE, "sh", "-c", 'ip link set lo up && exec "$@"', "netns", *argv]


def test_two_replicas_answer_through_the_ray_http_proxy(tiny_model_dir: Path) -> None:
    check = [sys.executable, str(ROOT / "tests/deploy/ray_serve_check.py"), str(tiny_model_dir)]
    out = subprocess.run(namespaced(check), capture_output=True, text=True, timeout=CHECK_TIMEOUT_S)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-6000:]
    assert "ok: 8 requests answered by {'RUNNING': 2}" in out.stdout
