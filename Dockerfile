# cbfd in a container, for the cluster runs of deploy/ (docs/scaling.md).
#
#   docker build -t cbfd .
#   docker run --rm cbfd evaluate --config /opt/cbfd/config/water_vehicle.toml --episodes 100
#
# `evaluate`, `simulate`, `falsify`, `certify` and `merge` run in process and need no
# shared memory. The daemon (`cbfd up`, `bench`, `dagger` without --inproc) keeps its
# iceoryx2 services in /dev/shm, which Docker limits to 64 MiB by default: give it
# `--shm-size=256m` (Kubernetes: an emptyDir with `medium: Memory` on /dev/shm).

# Build stage: the toolchain and the whole workspace.
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin cbfd

# Runtime stage: the binary and the scenarios, nothing else.
FROM debian:bookworm-slim
COPY --from=build /src/target/release/cbfd /usr/local/bin/cbfd
COPY config /opt/cbfd/config
WORKDIR /work
ENTRYPOINT ["cbfd"]
CMD ["--help"]
