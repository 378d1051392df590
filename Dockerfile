# syntax=docker/dockerfile:1
# HiL-OBC Lab: one image for the server (`hilobc serve`, the default command), the external
# trainer (`hilobc trainer`) and the one-shot migration (`hilobc db upgrade`). README, "Lab
# deployment". Build: docker build -t hilobc-lab .
#   GPU training: --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu126 (the CUDA
#   wheels bring their own CUDA runtime; the host needs the NVIDIA container toolkit), and
#   --build-arg BASE_IMAGE=<a CUDA image with Python 3.11> if the host's driver wants one.
ARG BASE_IMAGE=python:3.11-slim-bookworm

FROM ${BASE_IMAGE} AS build
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ARG TORCH_VERSION=2.13.0
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first, from the chosen index: the CPU build by default, never a CUDA one by accident.
RUN pip install --index-url "${TORCH_INDEX}" "torch==${TORCH_VERSION}"
# The dependencies next, from pyproject.toml alone: this layer is cached until they change,
# whatever the code does.
WORKDIR /src
COPY pyproject.toml ./
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt
# Then the code (no dependency resolution: they are all there).
COPY README.md ./
COPY sim ./sim
COPY storage ./storage
COPY trainer ./trainer
COPY workflow ./workflow
COPY webui ./webui
COPY server ./server
COPY hilobc ./hilobc
RUN pip install --no-deps . && python -c "import hilobc.cli, server.app, workflow.rounds, trainer.model, storage.schema"

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PYTHONDONTWRITEBYTECODE=1 PATH=/opt/venv/bin:$PATH \
    HILOBC_HOST=0.0.0.0 HILOBC_PORT=8000 HILOBC_MODELS_DIR=/data/models \
    HILOBC_DB_URL=sqlite:////data/hilobc.db
RUN groupadd --system --gid 10001 hilobc \
    && useradd --system --uid 10001 --gid hilobc --home-dir /data --shell /usr/sbin/nologin hilobc \
    && mkdir -p /data/models && chown -R hilobc:hilobc /data
COPY --from=build /opt/venv /opt/venv
USER 10001:10001
WORKDIR /data
VOLUME ["/data"]
EXPOSE 8000
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen(f\"http://127.0.0.1:{os.environ.get('HILOBC_PORT', '8000')}/health\", timeout=4)"]
# One process, one worker: the loop owns the simulator (uvicorn runs inside `hilobc serve`).
CMD ["hilobc", "serve"]
