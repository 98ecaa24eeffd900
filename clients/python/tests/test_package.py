"""The client as a user installs it: the committed gRPC stubs are what the pinned generator
makes from proto/ (generate_stubs.py --check), and the installed wheel (scripts/test-client
builds and installs it) is the one imported, typed (py.typed), with its stubs and the
version of pyproject.toml."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from importlib import metadata, resources
from pathlib import Path

import sdrgain_client

HERE = Path(__file__).resolve().parents[1]


def test_committed_stubs_are_what_the_proto_generates() -> None:
    out = subprocess.run(
        [sys.executable, str(HERE / "generate_stubs.py"), "--check"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr


def test_the_installed_wheel_is_imported_typed_with_its_stubs() -> None:
    package = Path(sdrgain_client.__file__).resolve().parent
    assert HERE / "src" not in package.parents, f"imported from the source tree: {package}"
    files = resources.files("sdrgain_client")
    assert files.joinpath("py.typed").is_file()
    for stub in ("sdrgain_pb2.py", "sdrgain_pb2.pyi", "sdrgain_pb2_grpc.py"):
        assert files.joinpath("_pb", "sdrgain", "v1", stub).is_file(), stub
    project = tomllib.loads((HERE / "pyproject.toml").read_text())["project"]
    assert metadata.version("sdr-gain-client") == project["version"] == sdrgain_client.__version__
