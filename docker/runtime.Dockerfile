# Runtime container: one image for every service (`htd run SERVICE ...`), CPU PyTorch,
# MuJoCo rendering offscreen through EGL. Build from the repository root:
#   docker build -f docker/runtime.Dockerfile -t htd-runtime --build-arg HTD_GIT_COMMIT="$(git rev-parse HEAD)" .
# Run one service (docker/compose.yaml runs a whole profile, with a zenoh router):
#   docker run --rm htd-runtime run sim --profile eval --bus mode=client \
#     --bus 'connect=["tcp/ROUTER_HOST:7447"]' --bus rendezvous=
# EGL: on an NVIDIA host run with the NVIDIA container toolkit and
# NVIDIA_DRIVER_CAPABILITIES=graphics,utility; elsewhere Mesa renders in software (llvmpipe).
ARG BASE_IMAGE=python:3.11-slim-bookworm
FROM ${BASE_IMAGE}

ARG HTD_GIT_COMMIT=unknown
# CPU wheels of the pinned torch / torchvision (a local version label, e.g. 2.14.1+cpu,
# satisfies the == pins); set to https://pypi.org/simple for the default CUDA wheels.
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    MUJOCO_GL=egl \
    PYOPENGL_PLATFORM=egl \
    HTD_GIT_COMMIT=${HTD_GIT_COMMIT}

# EGL / GL runtime libraries for MuJoCo's offscreen renderer (Mesa provides a software
# EGL; the NVIDIA toolkit mounts the driver's). Debian's versions move with the base
# image's point releases, so they are not pinned here (the base image tag is the pin).
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1 libgles2 libglvnd0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/htd
COPY pyproject.toml README.md ./
COPY common ./common
COPY htd ./htd
COPY services ./services
COPY training ./training
RUN python -m pip install --no-cache-dir --extra-index-url "${TORCH_INDEX}" . \
    && python -m pip check \
    && python -c "import services.policy.service, services.sim.service, htd.cli"

RUN useradd --create-home --uid 1000 htd \
    && mkdir -p /checkpoints /recordings \
    && chown htd:htd /recordings
USER 1000:1000
VOLUME ["/checkpoints", "/recordings"]
WORKDIR /home/htd
ENTRYPOINT ["htd"]
CMD ["--help"]
