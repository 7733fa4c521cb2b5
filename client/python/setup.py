"""Build step of the gpmpc Python client: generates the gRPC stubs from the proto.

`build_py` runs grpcio-tools' protoc on gpmpc/v1/planner.proto and writes
gpmpc/v1/{planner_pb2.py, planner_pb2.pyi, planner_pb2_grpc.py} into the build (or, for an
editable install, into src/gpmpc/v1/, which git ignores). The generated modules import each
other as `gpmpc.v1.*`, which is exactly where they land inside this package.

Where the proto is found, first match wins:
  1. $GPMPC_PROTO_DIR (a folder holding gpmpc/v1/planner.proto);
  2. ./proto/ beside this file: an sdist carries its own copy there (see `sdist` below);
  3. ../../proto/ : the repository's proto/ when building from a checkout, which is what
     `pip install client/python` does (pip builds a local folder in place).
"""

import importlib.metadata
import os
import shutil
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
PROTO_FILE = Path("gpmpc") / "v1" / "planner.proto"


def proto_root() -> Path:
    candidates = []
    env = os.environ.get("GPMPC_PROTO_DIR")
    if env:
        candidates.append(Path(env))
    candidates += [HERE / "proto", HERE.parent.parent / "proto"]
    for c in candidates:
        if (c / PROTO_FILE).is_file():
            return c.resolve()
    raise SystemExit(
        "gpmpc: cannot find gpmpc/v1/planner.proto; looked in "
        + ", ".join(str(c) for c in candidates)
        + ". Build from the gpmpc repository (pip install client/python), from an sdist, "
        "or set GPMPC_PROTO_DIR to the folder that holds gpmpc/v1/planner.proto."
    )


def generate_stubs(out_dir: Path) -> None:
    from grpc_tools import protoc  # build-time requirement (pyproject.toml)
    import grpc_tools

    root = proto_root()
    well_known = Path(grpc_tools.__file__).resolve().parent / "_proto"
    pkg = out_dir / "gpmpc" / "v1"
    pkg.mkdir(parents=True, exist_ok=True)
    args = [
        "grpc_tools.protoc",
        f"-I{root}",
        f"-I{well_known}",
        f"--python_out={out_dir}",
        f"--pyi_out={out_dir}",
        f"--grpc_python_out={out_dir}",
        str(PROTO_FILE),
    ]
    print(f"gpmpc: generating stubs from {root / PROTO_FILE} into {pkg}", file=sys.stderr)
    rc = protoc.main(args)
    if rc != 0:
        raise SystemExit(f"gpmpc: grpc_tools.protoc failed with exit code {rc}: {' '.join(args)}")
    (pkg / "__init__.py").write_text(
        '"""gpmpc.v1: stubs generated from proto/gpmpc/v1/planner.proto at build time."""\n'
    )
    for name in ("planner_pb2.py", "planner_pb2_grpc.py", "planner_pb2.pyi"):
        if not (pkg / name).is_file():
            raise SystemExit(f"gpmpc: protoc did not write {pkg / name}")


class BuildPyWithStubs(build_py):
    def run(self):
        super().run()
        if getattr(self, "editable_mode", False):
            generate_stubs(HERE / "src")
        else:
            generate_stubs(Path(self.build_lib))


class SdistWithProto(sdist):
    """Puts the proto into the sdist (as proto/gpmpc/v1/planner.proto), so that a wheel can be
    built from the sdist alone (python -m build, pip wheel of the tarball)."""

    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        dst = Path(base_dir) / "proto" / PROTO_FILE
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(proto_root() / PROTO_FILE, dst)


def runtime_requirements():
    """grpcio and protobuf at least as new as the grpcio-tools that generates the stubs needs:
    its gencode checks both at import time (GRPC_GENERATED_VERSION, ValidateProtobufRuntimeVersion)."""
    try:
        reqs = importlib.metadata.requires("grpcio-tools") or []
        tools_version = importlib.metadata.version("grpcio-tools")
    except importlib.metadata.PackageNotFoundError:
        return ["grpcio>=1.85.1", "protobuf>=7.35.1,<8"]
    out = [f"grpcio>={tools_version}"]
    for r in reqs:
        name = r.split(";")[0].strip()
        if name.lower().startswith("protobuf"):
            out.append(name)
    if len(out) == 1:
        out.append("protobuf")
    return out


setup(
    install_requires=runtime_requirements(),
    cmdclass={"build_py": BuildPyWithStubs, "sdist": SdistWithProto},
)
