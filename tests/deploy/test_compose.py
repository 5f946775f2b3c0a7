"""deploy/compose.yaml and Prometheus: they parse, and the service, scrape target and GPU are wired."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from service.settings import Settings

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


class ComposeLoader(yaml.SafeLoader):
    """YAML with Compose's merge tag `!reset` (drop the key from the merged model)."""


RESET = object()
ComposeLoader.add_constructor("!reset", lambda loader, node: RESET)


def load(name: str) -> dict:
    return yaml.load((DEPLOY / name).read_text(), Loader=ComposeLoader)


def merge(base: dict, override: dict) -> dict:
    """Compose's merge of two files for mappings and `!reset` (sequences do not occur in our override)."""
    out = dict(base)
    for key, value in override.items():
        if value is RESET:
            out.pop(key, None)
        elif isinstance(value, dict) and isinstance(base.get(key), dict):
            out[key] = merge(base[key], value)
        else:
            out[key] = value
    return out


def gpu_devices(service: dict) -> list[dict]:
    devices = service.get("deploy", {}).get("resources", {}).get("reservations", {}).get("devices", [])
    return [d for d in devices if "gpu" in d.get("capabilities", [])]


def test_service_reserves_a_gpu_and_builds_the_top_level_dockerfile() -> None:
    plans = load("compose.yaml")["services"]["plans"]
    assert [d["driver"] for d in gpu_devices(plans)] == ["nvidia"]
    assert (DEPLOY / plans["build"]["context"] / plans["build"]["dockerfile"]).resolve() == (
        DEPLOY.parent / "Dockerfile"
    )
    assert plans["init"] is True  # a PID 1 that reaps and forwards SIGTERM to uvicorn
    assert "8000:8000" in plans["ports"]


def test_cpu_override_drops_the_gpu_and_selects_the_cpu_image() -> None:
    plans = merge(load("compose.yaml"), load("compose.cpu.yaml"))["services"]["plans"]
    assert gpu_devices(plans) == [] and "deploy" not in plans
    assert plans["build"]["args"]["PROVIDERS"] == plans["environment"]["PLANS_PROVIDERS"] == "CPUExecutionProvider"
    assert plans["build"]["context"] == ".."  # kept from the base file


def test_prometheus_scrapes_the_service_metrics_endpoint() -> None:
    compose = load("compose.yaml")
    prom = compose["services"]["prometheus"]
    config_mount = next(v for v in prom["volumes"] if v.split(":")[1] == "/etc/prometheus/prometheus.yml")
    config = yaml.safe_load((DEPLOY / config_mount.split(":")[0]).read_text())
    (job,) = config["scrape_configs"]
    (static,) = job["static_configs"]
    host, port = static["targets"][0].split(":")
    assert host in compose["services"] and job["metrics_path"] == "/metrics"
    assert f"{port}:{port}" in compose["services"][host]["ports"]


def test_grafana_provisioning_points_at_prometheus_and_the_dashboard_folder() -> None:
    compose = load("compose.yaml")
    mounts = dict(v.split(":")[:2] for v in compose["services"]["grafana"]["volumes"])
    assert mounts["./grafana/provisioning"] == "/etc/grafana/provisioning"
    (source,) = yaml.safe_load((DEPLOY / "grafana/provisioning/datasources/prometheus.yaml").read_text())["datasources"]
    host, port = source["url"].removeprefix("http://").split(":")
    assert host in compose["services"] and f"{port}:{port}" in compose["services"][host]["ports"]
    (provider,) = yaml.safe_load((DEPLOY / "grafana/provisioning/dashboards/plans.yaml").read_text())["providers"]
    dashboards = next(k for k, v in mounts.items() if v == provider["options"]["path"])
    assert (DEPLOY / dashboards / "plans.json").is_file()


def test_environment_is_accepted_by_the_service_settings(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Every PLANS_* variable names a Settings field; the unset token (null) stays unset."""
    for name in ("compose.yaml", "compose.cpu.yaml"):
        env = load(name)["services"]["plans"]["environment"]
        assert {k for k in env} <= {f"PLANS_{f.upper()}" for f in Settings.model_fields}
        for key, value in env.items():
            if value is not None:
                monkeypatch.setenv(key, str(value))
    assert load("compose.yaml")["services"]["plans"]["environment"]["PLANS_API_TOKEN"] is None
    assert Settings(model_dir=tmp_path).providers == ["CPUExecutionProvider"]
