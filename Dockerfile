# syntax=docker/dockerfile:1
# gpcr inference server image.
#   CPU (default):  docker build -t gpcr .
#   CUDA:           docker build -t gpcr:cuda --build-arg VARIANT=cuda .
#   Run:            docker run -p 8080:8080 -v /path/to/models:/models:ro \
#                     -e GPCR_MODELS__SD=/models/stable-diffusion-v1-5 \
#                     -e GPCR_MODELS__CONTROLNET=/models/sd-controlnet-depth gpcr
# Without models mounted it serves geometric (and colour) registration and says generation is off.
ARG VARIANT=cpu
ARG RUST_VERSION=1.95.0

FROM rust:${RUST_VERSION}-bookworm AS build-cpu
WORKDIR /src
COPY . .
# The workspace (crates/ + the top package); only the binary is built.
RUN cargo build --release --locked -p gpcr && strip target/release/gpcr

# CUDA 13.0, as tools/cuda/build.sh pins: driver 580 and newer run it (PTX from a newer nvcc is
# refused by an older driver). No GPU at build time: the kernels' architecture is given.
FROM nvidia/cuda:13.0.0-devel-ubuntu24.04 AS build-cuda
ARG RUST_VERSION
ARG CUDA_COMPUTE_CAP=90
ENV CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP}
RUN apt-get update && apt-get install -y --no-install-recommends curl ca-certificates build-essential pkg-config \
    && rm -rf /var/lib/apt/lists/* \
    && curl -sSf https://sh.rustup.rs | sh -s -- -y --profile minimal --default-toolchain ${RUST_VERSION}
ENV PATH=/root/.cargo/bin:$PATH
WORKDIR /src
COPY . .
RUN cargo build --release --locked -p gpcr --features cuda && strip target/release/gpcr

FROM build-${VARIANT} AS build

FROM debian:bookworm-slim AS runtime-cpu
FROM nvidia/cuda:13.0.0-runtime-ubuntu24.04 AS runtime-cuda

FROM runtime-${VARIANT}
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin gpcr \
    && mkdir -p /models && chown gpcr /models
COPY --from=build /src/target/release/gpcr /usr/local/bin/gpcr
USER gpcr
VOLUME ["/models"]
ENV GPCR_SERVER__BIND=0.0.0.0:8080 \
    GPCR_SERVER__LOG_FORMAT=json
EXPOSE 8080
# The binary checks itself: no curl in the image.
HEALTHCHECK --interval=15s --timeout=5s --start-period=30s --retries=3 \
    CMD ["gpcr", "healthcheck", "--url", "http://127.0.0.1:8080/healthz"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["gpcr"]
CMD ["serve"]
