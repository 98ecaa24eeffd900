"""Validates the Kubernetes and KServe manifests in deploy/kubernetes/, offline.

Run by scripts/test-deploy (which installs deploy/requirements.lock into .venv-deploy):

1. every core object (Deployment, Service, PodDisruptionBudget) against the Kubernetes JSON
   schemas that ship inside the pinned kubernetes-validate package, strict (unknown fields
   are errors), for each Kubernetes version in KUBERNETES_VERSIONS;
2. the KServe objects (ServingRuntime, InferenceService) against the openAPIV3Schema of
   KServe's own CRDs, vendored in deploy/schemas/kserve-v0.20.0/ (their git blob ids checked),
   made strict the same way, and their metadata against the core ObjectMeta schema;
3. that the manifests agree with the project: kustomization.yaml lists every core manifest,
   selectors match the pods' labels, Service ports name container ports, probes are /readyz
   and /healthz on the HTTP port, the SDR_GAIN_* variables are flags of the server
   (src/config.rs) and their listen ports the declared ports, the Prometheus annotations name
   the metrics port, the pods run as the Dockerfile's user, non-root, read-only root
   filesystem with a writable /tmp (the image's HOME), no capabilities, and the grace period
   outlasts the drain timeout; the InferenceService names the ServingRuntime, a protocol it
   declares (v2, grpc-v2: what the server speaks) and a model format it supports.

Exits 1 with every problem listed; prints one line per object validated.
    python deploy/validate.py [FOLDER]      # FOLDER: laid out as deploy/kubernetes/ (the default)
"""

from __future__ import annotations

import copy
import gzip
import hashlib
import re
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import kubernetes_validate
import yaml
from kubernetes_validate.utils import schema_contents
from referencing import Registry, Resource

ROOT = Path(__file__).resolve().parent.parent
MANIFESTS = ROOT / "deploy" / "kubernetes"
CRD_DIR = ROOT / "deploy" / "schemas" / "kserve-v0.20.0"
# The oldest Kubernetes minor still widely offered, and the newest the package ships.
KUBERNETES_VERSIONS = ("1.30", kubernetes_validate.utils.major_minor(kubernetes_validate.utils.latest_version()))
CRDS = {
    "ServingRuntime": (
        "serving.kserve.io_servingruntimes.yaml.gz",
        "59deb0d14aed7be7edfd32ca0577f9ba789fa747",
    ),
    "InferenceService": (
        "serving.kserve.io_inferenceservices.yaml.gz",
        "1e37d05b7a741eb40b9eb01c378dc9dc80eab3d9",
    ),
}
KSERVE_GROUP = "serving.kserve.io"

problems: list[str] = []


# The KServe protocols the server speaks: the Open Inference Protocol over REST and gRPC.
SPOKEN = {"v2", "grpc-v2"}


def problem(where: str, what: str) -> None:
    problems.append(f"{where}: {what}")


def shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def documents() -> Iterator[tuple[str, dict[str, Any]]]:
    for path in sorted(MANIFESTS.rglob("*.yaml")):
        rel = shown(path)
        for i, doc in enumerate(yaml.safe_load_all(path.read_text())):
            if doc is None:
                continue
            if not isinstance(doc, dict) or not {"apiVersion", "kind"} <= doc.keys():
                problem(f"{rel}[{i}]", "not a Kubernetes object (apiVersion, kind)")
                continue
            yield rel, doc


# --- KServe: the vendored CRDs


def strict(schema: Any) -> Any:
    """The schema with unknown fields rejected wherever the CRD lists the fields (as the API
    server's strict field validation does), except where it preserves unknown fields."""
    if isinstance(schema, list):
        return [strict(s) for s in schema]
    if not isinstance(schema, dict):
        return schema
    out = {k: strict(v) for k, v in schema.items()}
    if (
        "properties" in out
        and "additionalProperties" not in out
        and not out.get("x-kubernetes-preserve-unknown-fields")
    ):
        out["additionalProperties"] = False
    return out


def crd_schema(kind: str, api_version: str) -> dict[str, Any]:
    name, blob_id = CRDS[kind]
    raw = gzip.decompress((CRD_DIR / name).read_bytes())
    got = hashlib.sha1(b"blob %d\0" % len(raw) + raw).hexdigest()
    if got != blob_id:
        raise SystemExit(f"{CRD_DIR / name}: git blob id {got}, expected {blob_id} (README there)")
    crd = yaml.safe_load(raw)
    version = api_version.split("/", 1)[1]
    for v in crd["spec"]["versions"]:
        if v["name"] == version:
            schema = copy.deepcopy(v["schema"]["openAPIV3Schema"])
            schema["properties"]["apiVersion"]["enum"] = [api_version]
            schema["properties"]["kind"]["enum"] = [kind]
            schema["required"] = sorted({*schema.get("required", []), "apiVersion", "kind", "spec"})
            return strict(schema)
    raise SystemExit(f"{name}: no version {version}")


def object_meta_validator(k8s_version: str) -> jsonschema.protocols.Validator:
    full = [v for v in kubernetes_validate.utils.all_versions() if v.startswith(f"{k8s_version}.")][-1]
    directory = f"kubernetes-json-schema/v{full}-local-strict"
    meta = schema_contents(f"{directory}/objectmeta-meta-v1.json", k8s_version)
    defs = schema_contents(f"{directory}/_definitions.json", k8s_version)
    registry = Resource.from_contents(defs) @ (Resource.from_contents(meta) @ Registry())
    return jsonschema.Draft202012Validator(meta, registry=registry)


def validate_kserve(where: str, doc: dict[str, Any]) -> None:
    kind = doc["kind"]
    if kind not in CRDS:
        problem(where, f"no vendored CRD for {doc['apiVersion']} {kind}")
        return
    validator = jsonschema.Draft7Validator(crd_schema(kind, doc["apiVersion"]))
    for e in sorted(validator.iter_errors(doc), key=lambda e: list(e.absolute_path)):
        problem(where, f"KServe CRD: {'.'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}")
    meta = object_meta_validator(KUBERNETES_VERSIONS[-1])
    for e in meta.iter_errors(doc.get("metadata", {})):
        problem(where, f"metadata: {e.message}")


# --- the project's own rules


def flags() -> set[str]:
    return set(re.findall(r'"(SDR_GAIN_[A-Z0-9_]+)"', (ROOT / "src/config.rs").read_text()))


def dockerfile_user() -> int:
    users = re.findall(r"^USER (\d+)", (ROOT / "Dockerfile").read_text(), re.M)
    return int(users[-1].split(":")[0])


def port_of(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1])


def check_container(
    where: str, c: dict[str, Any], pod_security: dict[str, Any], volumes: list[dict[str, Any]]
) -> dict[str, int]:
    """Checks one server container; returns its ports by name (and by role)."""
    known = flags()
    env = {e["name"]: e.get("value", "") for e in c.get("env", [])}
    for name in env:
        if name.startswith("SDR_GAIN_") and name not in known:
            problem(where, f"env {name} is not a flag of sdr-gain serve (src/config.rs)")
    if env.get("SDR_GAIN_AUTH_HEALTH", "false").lower() in ("1", "true", "yes"):
        problem(where, "SDR_GAIN_AUTH_HEALTH is on: the kubelet's probes send no token")
    if c.get("args") != ["serve"]:
        problem(where, f"args {c.get('args')}: the image's entrypoint needs ['serve']")
    ports = {p.get("name", str(p["containerPort"])): p["containerPort"] for p in c.get("ports", [])}
    declared = set(ports.values())
    http = port_of(env.get("SDR_GAIN_HTTP_ADDR", "0.0.0.0:8080"))
    roles = {"http": http, "grpc": port_of(env.get("SDR_GAIN_GRPC_ADDR", "0.0.0.0:50051"))}
    if "SDR_GAIN_METRICS_ADDR" in env:
        roles["metrics"] = port_of(env["SDR_GAIN_METRICS_ADDR"])
    for role, port in roles.items():
        if port not in declared:
            problem(where, f"the {role} listener's port {port} is not a container port")
    exposed = {int(p) for p in re.findall(r"^EXPOSE (.+)$", (ROOT / "Dockerfile").read_text(), re.M)[0].split()}
    if not {http, roles["grpc"]} <= exposed:
        problem(where, f"HTTP/gRPC ports {http}/{roles['grpc']} are not the image's EXPOSE {sorted(exposed)}")
    for probe, path in (("readinessProbe", "/readyz"), ("livenessProbe", "/healthz")):
        get = c.get(probe, {}).get("httpGet")
        if not get:
            problem(where, f"no {probe} httpGet")
            continue
        port = get["port"] if isinstance(get["port"], int) else ports.get(get["port"])
        if get.get("path") != path or port != http:
            problem(where, f"{probe} is {get.get('path')} on {get['port']}, wanted {path} on the HTTP port {http}")
    sc = {**pod_security, **c.get("securityContext", {})}
    want = {"runAsNonRoot": True, "allowPrivilegeEscalation": False, "readOnlyRootFilesystem": True}
    for key, value in want.items():
        if sc.get(key) != value:
            problem(where, f"securityContext.{key} must be {value}")
    if sc.get("runAsUser") != dockerfile_user():
        problem(where, f"runAsUser {sc.get('runAsUser')}, the Dockerfile's USER is {dockerfile_user()}")
    if "ALL" not in sc.get("capabilities", {}).get("drop", []):
        problem(where, "capabilities are not all dropped")
    tmp = [m for m in c.get("volumeMounts", []) if m["mountPath"] == "/tmp"]
    if not tmp or not any(v["name"] == tmp[0]["name"] and "emptyDir" in v for v in volumes):
        problem(where, "no writable emptyDir at /tmp (HOME=/tmp in the image; the root is read-only)")
    limits = c.get("resources", {}).get("limits", {})
    if (
        not {"cpu", "memory"} <= limits.keys()
        or not {"cpu", "memory"} <= c.get("resources", {}).get("requests", {}).keys()
    ):
        problem(where, "cpu and memory requests and limits must be set")
    roles["drain_s"] = int(env.get("SDR_GAIN_DRAIN_TIMEOUT_MS", "10000")) // 1000
    return {**ports, **roles}


def matches(selector: dict[str, str], labels: dict[str, str]) -> bool:
    return selector.items() <= labels.items()


def check_project(objects: list[tuple[str, dict[str, Any]]]) -> None:
    by_kind: dict[str, list[tuple[str, dict[str, Any]]]] = {}
    for where, doc in objects:
        by_kind.setdefault(doc["kind"], []).append((where, doc))

    kustomization = MANIFESTS / "kustomization.yaml"
    listed = set(yaml.safe_load(kustomization.read_text()).get("resources", []))
    core = {p.name for p in MANIFESTS.glob("*.yaml") if p.name != "kustomization.yaml"}
    if listed != core:
        problem(shown(kustomization), f"resources {sorted(listed)}, the folder has {sorted(core)}")

    pods = []
    for where, d in by_kind.get("Deployment", []):
        spec, template = d["spec"], d["spec"]["template"]
        labels = template["metadata"].get("labels", {})
        if not matches(d["spec"]["selector"]["matchLabels"], labels):
            problem(where, "the selector does not match the pod template's labels")
        pod = template["spec"]
        [c] = pod["containers"]
        ports = check_container(where, c, pod.get("securityContext", {}), pod.get("volumes", []))
        ann = template["metadata"].get("annotations", {})
        if ann.get("prometheus.io/scrape") != "true" or int(ann.get("prometheus.io/port", 0)) != ports.get("metrics"):
            problem(
                where, f"prometheus.io/scrape and prometheus.io/port must name the metrics port {ports.get('metrics')}"
            )
        pre_stop = c.get("lifecycle", {}).get("preStop", {}).get("exec", {}).get("command", [])
        pause = int(pre_stop[-1]) if pre_stop[:1] == ["/bin/sleep"] else 0
        if pod.get("terminationGracePeriodSeconds", 30) <= pause + ports["drain_s"]:
            problem(
                where,
                f"terminationGracePeriodSeconds must exceed the preStop pause + drain ({pause} + {ports['drain_s']} s)",
            )
        if spec.get("strategy", {}).get("rollingUpdate", {}).get("maxUnavailable") != 0:
            problem(where, "rolling updates should keep every replica serving (maxUnavailable 0)")
        pods.append((labels, c))

    for kind in ("Service", "PodDisruptionBudget"):
        for where, d in by_kind.get(kind, []):
            selector = d["spec"]["selector"]
            selector = selector.get("matchLabels", selector) if kind == "PodDisruptionBudget" else selector
            chosen = [c for labels, c in pods if matches(selector, labels)]
            if not chosen:
                problem(where, "the selector matches no Deployment's pods")
            for c in chosen if kind == "Service" else []:
                names = {p.get("name") for p in c.get("ports", [])}
                numbers = {p["containerPort"] for p in c.get("ports", [])}
                for p in d["spec"]["ports"]:
                    target = p.get("targetPort", p["port"])
                    if target not in names and target not in numbers:
                        problem(where, f"port {p['name']}: targetPort {target} is not a container port")

    runtimes = {}
    for where, d in by_kind.get("ServingRuntime", []):
        [c] = d["spec"]["containers"]
        if c["name"] != "kserve-container":
            problem(where, "KServe merges the InferenceService's model into the container named kserve-container")
        ports = check_container(where, c, {}, d["spec"].get("volumes", []))
        ann = d["spec"].get("annotations", {})
        if (
            int(ann.get("prometheus.kserve.io/port", 0)) != ports["http"]
            or ann.get("prometheus.kserve.io/path") != "/metrics"
        ):
            problem(where, "prometheus.kserve.io/port and /path must name /metrics on the HTTP port")
        if c["ports"][0]["containerPort"] != ports["http"]:
            problem(where, "KServe routes to the first container port: it must be HTTP")
        spoken = set(d["spec"].get("protocolVersions", []))
        if spoken != SPOKEN:
            problem(where, f"protocolVersions {sorted(spoken)}: the server speaks {sorted(SPOKEN)} (and no KServe v1)")
        runtimes[d["metadata"]["name"]] = d["spec"]
    for where, d in by_kind.get("InferenceService", []):
        model = d["spec"]["predictor"].get("model", {})
        runtime = runtimes.get(model.get("runtime", ""))
        if runtime is None:
            problem(where, f"runtime {model.get('runtime')!r} is none of the ServingRuntimes {sorted(runtimes)}")
            continue
        if model.get("protocolVersion", "v1") not in runtime.get("protocolVersions", []):
            problem(where, f"protocolVersion {model.get('protocolVersion', 'v1')!r} is not one the runtime declares")
        fmt = model.get("modelFormat", {})
        if not any(
            f["name"] == fmt.get("name") and f.get("version") == fmt.get("version")
            for f in runtime["supportedModelFormats"]
        ):
            problem(where, f"modelFormat {fmt} is not supported by runtime {model['runtime']}")
        if d["metadata"].get("annotations", {}).get("serving.kserve.io/deploymentMode") not in (
            "Standard",
            "RawDeployment",
        ):
            problem(where, "two listeners (HTTP, gRPC) need KServe's Standard (raw Deployment) mode")
        grace = d["spec"]["predictor"].get("terminationGracePeriodSeconds", 30)
        drain = next(
            (
                int(e["value"]) // 1000
                for e in runtime["containers"][0].get("env", [])
                if e["name"] == "SDR_GAIN_DRAIN_TIMEOUT_MS"
            ),
            10,
        )
        if grace <= drain:
            problem(where, f"terminationGracePeriodSeconds {grace} must exceed the drain timeout ({drain} s)")


def main() -> int:
    global MANIFESTS
    if len(sys.argv) > 1:  # another folder laid out as deploy/kubernetes/ (scripts/test-deploy's broken copy)
        MANIFESTS = Path(sys.argv[1]).resolve()
    objects = list(documents())
    kinds = {d["kind"] for _, d in objects}
    for required in ("Deployment", "Service", "PodDisruptionBudget", "ServingRuntime", "InferenceService"):
        if required not in kinds:
            problem(shown(MANIFESTS), f"no {required}")
    checked = []
    for where, doc in objects:
        name = f"{where} {doc['kind']}/{doc.get('metadata', {}).get('name')}"
        if doc["kind"] == "Kustomization":
            continue
        if doc["apiVersion"].split("/")[0] == KSERVE_GROUP:
            validate_kserve(name, doc)
            checked.append(f"{name}: KServe v0.20.0 CRD schema (strict) + ObjectMeta")
            continue
        for version in KUBERNETES_VERSIONS:
            try:
                kubernetes_validate.validate(doc, version, strict=True)
            except kubernetes_validate.ValidationError as e:
                path = ".".join(map(str, e.absolute_path)) or "<root>"
                problem(name, f"Kubernetes {version} schema: {path}: {e.message}")
            except kubernetes_validate.SchemaNotFoundError as e:
                problem(name, str(e))
        checked.append(f"{name}: Kubernetes {' and '.join(KUBERNETES_VERSIONS)} schemas (strict)")
    check_project(objects)
    for line in checked:
        print(line)
    if problems:
        print(f"{len(problems)} problem(s):", file=sys.stderr)
        for p in problems:
            print(f"  {p}", file=sys.stderr)
        return 1
    print(f"{shown(MANIFESTS)}: {len(checked)} objects valid, project checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
