# syntax=docker/dockerfile:1.7
# Container image of gpmpc-server (and the gpmpc CLI), with MuJoCo's shared library inside.
# Build from the repository root (the context must be the whole workspace):
#
#   docker build -f deploy/Dockerfile -t gpmpc-server:0.1.0 .
#   docker run --rm -p 50051:50051 -v gpmpc-data:/var/lib/gpmpc gpmpc-server:0.1.0
#
# NOT BUILT IN THIS REPOSITORY'S CHECKS: the development machines have no container engine.
# What is checked: the Kubernetes manifests that run it (tests/tests/deploy.rs).

ARG RUST_VERSION=1.95
ARG DEBIAN_RELEASE=bookworm
ARG MUJOCO_VERSION=3.17.0

# ---- 1. build the binaries -------------------------------------------------------------------
FROM rust:${RUST_VERSION}-slim-${DEBIAN_RELEASE} AS builder
WORKDIR /src
# protoc comes from crates.io (protoc-bin-vendored): no system packages needed.
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry \
    --mount=type=cache,target=/src/target \
    cargo build --release --locked -p gpmpc-server -p gpmpc-client --bins \
 && install -D -m 0755 target/release/gpmpc-server /out/bin/gpmpc-server \
 && install -D -m 0755 target/release/gpmpc /out/bin/gpmpc

# ---- 2. MuJoCo's library, from the PyPI wheel mujoco==3.17.0 ----------------------------------
# The wheel of the build platform (x86_64 or aarch64 manylinux) carries libmujoco.so.<version>;
# only that file is kept.
FROM python:3.11-slim-${DEBIAN_RELEASE} AS mujoco
ARG MUJOCO_VERSION
RUN pip download --no-cache-dir --no-deps --only-binary=:all: --dest /tmp/wheel "mujoco==${MUJOCO_VERSION}" \
 && python -c "import glob, zipfile; zipfile.ZipFile(glob.glob('/tmp/wheel/mujoco-*.whl')[0]).extract('mujoco/libmujoco.so.${MUJOCO_VERSION}', '/tmp/x')" \
 && install -D -m 0644 "/tmp/x/mujoco/libmujoco.so.${MUJOCO_VERSION}" "/out/lib/libmujoco.so.${MUJOCO_VERSION}"

# ---- 3. runtime: slim Debian, non-root ---------------------------------------------------------
FROM debian:${DEBIAN_RELEASE}-slim
ARG MUJOCO_VERSION
LABEL org.opencontainers.image.title="gpmpc-server" \
      org.opencontainers.image.description="GP-TD-MPC planning service over gRPC" \
      org.opencontainers.image.licenses="MIT"

RUN groupadd --system --gid 10001 gpmpc \
 && useradd --system --uid 10001 --gid gpmpc --home-dir /var/lib/gpmpc --no-create-home \
        --shell /usr/sbin/nologin gpmpc \
 && install -d -o gpmpc -g gpmpc -m 0700 /var/lib/gpmpc \
 && install -d -m 0755 /etc/gpmpc

# libmujoco needs only glibc (libc, libm, libdl, libpthread, librt).
COPY --from=mujoco /out/lib/ /usr/local/lib/
RUN ln -s "libmujoco.so.${MUJOCO_VERSION}" /usr/local/lib/libmujoco.so && ldconfig

COPY --from=builder /out/bin/ /usr/local/bin/
# The defaults; Kubernetes mounts its ConfigMap over /etc/gpmpc instead.
COPY deploy/server.toml /etc/gpmpc/server.toml

USER 10001:10001
WORKDIR /var/lib/gpmpc
VOLUME ["/var/lib/gpmpc"]
ENV RUST_LOG=info
EXPOSE 50051
STOPSIGNAL SIGTERM
ENTRYPOINT ["/usr/local/bin/gpmpc-server"]
# deploy/server.toml listens on loopback; inside a container it must listen on every address.
# Sessions are kept in the volume and restored when the container restarts.
CMD ["--config", "/etc/gpmpc/server.toml", "--listen", "0.0.0.0:50051", "--data-dir", "/var/lib/gpmpc"]
