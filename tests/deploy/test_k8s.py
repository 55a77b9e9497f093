"""deploy/k8s: rendered by kustomize, every object valid against the Kubernetes schemas (offline), the
probes, security and sizing the service needs, and checkov's policy scan clean on it and the Dockerfile.

kubectl is on the project's machines (Debian's archive has no package for it); missing, the test fails
under CI (``CI`` set) and skips elsewhere, naming it.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from service.settings import Settings
from testsupport.ci import skip_or_fail

REPO = Path(__file__).resolve().parents[2]
K8S = REPO / "deploy" / "k8s"
FLEET = K8S / "overlays" / "fleet"
SCHEMA_VERSION = "1.32.0"
# Peak RSS of grasp-serve on the bundled model under load (docs/deployment.md, "Kubernetes"), MiB.
MEASURED_PEAK_MIB = 425  # the 1500 s soak on jemalloc, 2026-12-22


def _kubectl() -> str:
    exe = shutil.which("kubectl")
    if exe is None:
        skip_or_fail("kubectl is not installed: tests/deploy/test_k8s.py renders deploy/k8s with kubectl kustomize")
    return exe


def render(path: Path) -> list[dict[str, Any]]:
    out = subprocess.run([_kubectl(), "kustomize", str(path)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return [d for d in yaml.safe_load_all(out.stdout) if d]


def by_kind(objs: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    kinds: dict[str, list[dict[str, Any]]] = {}
    for o in objs:
        kinds.setdefault(o["kind"], []).append(o)
    return kinds


def _mib(q: str) -> float:
    m = re.fullmatch(r"(\d+)(Mi|Gi)", q)
    assert m, q
    return int(m[1]) * (1024 if m[2] == "Gi" else 1)


@pytest.mark.parametrize("path", [K8S, FLEET], ids=["base", "fleet"])
def test_every_rendered_object_is_valid_against_the_kubernetes_schemas(path: Path) -> None:
    objs = render(path)
    assert {o["kind"] for o in objs} >= {
        *("Namespace", "Deployment", "Service", "HorizontalPodAutoscaler", "PodDisruptionBudget", "ServiceAccount")
    }
    for o in objs:
        # strict: an unknown (misspelt) field is an error, not silently dropped by the API server.
        kubernetes_validate.validate(o, SCHEMA_VERSION, strict=True)
        assert o["metadata"].get("namespace", "grasp") == "grasp"


def test_deployment_probes_security_and_sizing() -> None:
    kinds = by_kind(render(K8S))
    (dep,) = kinds["Deployment"]
    pod = dep["spec"]["template"]
    (c,) = pod["spec"]["containers"]
    assert c["livenessProbe"]["httpGet"]["path"] == "/healthz"
    assert c["readinessProbe"]["httpGet"]["path"] == "/readyz"
    startup = c["startupProbe"]
    assert startup["httpGet"]["path"] == "/readyz" and startup["periodSeconds"] * startup["failureThreshold"] >= 60
    sec = c["securityContext"]
    assert sec["readOnlyRootFilesystem"] is True and sec["runAsNonRoot"] is True
    assert sec["allowPrivilegeEscalation"] is False and sec["capabilities"]["drop"] == ["ALL"]
    # The image's own user (Dockerfile) so that files it owns stay readable.
    assert f"--uid {sec['runAsUser']}" in (REPO / "Dockerfile").read_text()
    env = {e["name"]: e["value"] for e in c["env"]}
    grace = float(env.get("GRASP_SHUTDOWN_GRACE_S", Settings().shutdown_grace_s))
    pre_stop = int(c["lifecycle"]["preStop"]["exec"]["command"][-1])
    assert pod["spec"]["terminationGracePeriodSeconds"] > pre_stop + grace
    ports = {p["name"]: p["containerPort"] for p in c["ports"]}
    assert ports == {"http": int(env["GRASP_HTTP_PORT"]), "grpc": int(env["GRASP_GRPC_PORT"])}
    res = c["resources"]
    assert _mib(res["requests"]["memory"]) >= MEASURED_PEAK_MIB
    assert _mib(res["limits"]["memory"]) >= 2 * MEASURED_PEAK_MIB
    assert int(env["GRASP_INTRA_OP_THREADS"]) <= int(res["limits"]["cpu"])
    notes = pod["metadata"]["annotations"]
    assert notes["prometheus.io/scrape"] == "true" and notes["prometheus.io/port"] == str(ports["http"])
    assert notes["prometheus.io/path"] == "/metrics"
    assert "replicas" not in dep["spec"]  # the HPA owns it


def test_services_autoscaler_and_disruption_budget() -> None:
    kinds = by_kind(render(K8S))
    services = {s["metadata"]["name"]: s["spec"] for s in kinds["Service"]}
    assert services["grasp-http"]["ports"][0]["port"] == 8000
    # gRPC: headless, so clients see every pod and balance per request.
    assert services["grasp-grpc"]["clusterIP"] == "None" and services["grasp-grpc"]["ports"][0]["port"] == 50051
    labels = kinds["Deployment"][0]["spec"]["template"]["metadata"]["labels"]
    for spec in services.values():
        assert spec["selector"].items() <= labels.items()
    (hpa,) = kinds["HorizontalPodAutoscaler"]
    assert hpa["spec"]["scaleTargetRef"]["name"] == kinds["Deployment"][0]["metadata"]["name"]
    assert hpa["spec"]["metrics"][0]["resource"]["name"] == "cpu"
    (pdb,) = kinds["PodDisruptionBudget"]
    assert pdb["spec"]["selector"]["matchLabels"].items() <= labels.items()
    (fleet_hpa,) = by_kind(render(FLEET))["HorizontalPodAutoscaler"]
    assert fleet_hpa["spec"]["minReplicas"] >= 2 and fleet_hpa["spec"]["maxReplicas"] > fleet_hpa["spec"]["minReplicas"]


def test_checkov_passes_on_the_manifests_and_the_dockerfile(tmp_path: Path) -> None:
    files = []
    for name, path in (("base", K8S), ("fleet", FLEET)):
        f = tmp_path / f"{name}.yaml"
        f.write_text(yaml.safe_dump_all(render(path)))
        files += ["-f", str(f)]
    checkov = Path(sys.executable).with_name("checkov")
    cmd = [str(checkov), *files, "-f", str(REPO / "Dockerfile"), "--framework", "kubernetes", "dockerfile"]
    # --skip-download: no policy metadata from the vendor's servers (offline). Parallelism off: the forked
    # runner hung here on a 2-core machine; serial takes about 2 s.
    cmd += ["--skip-download", "--quiet", "-o", "json"]
    env = {**os.environ, "CHECKOV_PARALLELIZATION_TYPE": "none"}
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env)
    reports = json.loads(out.stdout)
    reports = reports if isinstance(reports, list) else [reports]
    assert {r["check_type"] for r in reports} == {"kubernetes", "dockerfile"}, out.stderr[-2000:]
    for r in reports:
        failed = r["results"].get("failed_checks", [])
        assert not failed, [(f["check_id"], f["check_name"], f["resource"]) for f in failed]
        assert r["summary"]["passed"] > 0
        for s in r["results"].get("skipped_checks", []):
            assert len(s["check_result"].get("suppress_comment", "")) > 20, s["check_id"]  # a reason, in the file
    assert out.returncode == 0, out.stderr[-2000:]
