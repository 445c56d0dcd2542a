# Training container: `htd train` on a CUDA PyTorch image. Build from the repository root:
#   docker build -f docker/train.Dockerfile -t htd-train --build-arg HTD_GIT_COMMIT="$(git rev-parse HEAD)" .
# Run (episodes read-only under /data, run folders under /checkpoints):
#   docker run --gpus all --ipc=host -v "$PWD/recordings:/data:ro" -v "$PWD/runs:/checkpoints" \
#     htd-train --preset htd --data /data --out /checkpoints/htd-1 --steps 100000
# More GPUs: add --entrypoint torchrun and pass
#   --nproc_per_node 8 -m htd.cli train --preset htd --data /data --out /checkpoints/htd-1
# BASE_IMAGE must carry the torch that pyproject.toml pins (else pip installs that wheel).
ARG BASE_IMAGE=pytorch/pytorch:2.14.1-cuda12.8-cudnn9-runtime
FROM ${BASE_IMAGE}

ARG HTD_GIT_COMMIT=unknown
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    HTD_GIT_COMMIT=${HTD_GIT_COMMIT}

WORKDIR /opt/htd
COPY pyproject.toml README.md ./
COPY common ./common
COPY htd ./htd
COPY services ./services
COPY training ./training
RUN python -m pip install --no-cache-dir . \
    && python -m pip check \
    && python -c "import training.train, training.cli"

# Decoded-episode caches go beside the data when it is writable, else to
# /checkpoints/.htd-cache (set below) so a read-only /data mount works.
RUN useradd --create-home --uid 1000 htd \
    && mkdir -p /data /checkpoints \
    && chown htd:htd /checkpoints
USER 1000:1000
ENV HTD_CACHE_DIR=/checkpoints/.htd-cache
VOLUME ["/data", "/checkpoints"]
WORKDIR /checkpoints
ENTRYPOINT ["htd", "train"]
CMD ["--help"]
