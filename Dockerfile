# syntax=docker/dockerfile:1
#
# grasp-detect images.
#
#   docker build -t grasp-detect .                        the runtime image (the last stage): grasp-serve
#   docker build --target train -t grasp-detect-train .   training: torch and the training extras
#   docker build --target gpu -t grasp-detect-gpu .       grasp-serve on onnxruntime-gpu (NVIDIA, CUDA 13 + cuDNN
#                                                         from pip wheels); run with --gpus all and
#                                                         GRASP_PROVIDERS=cuda,cpu (the image's default)
#
# The runtime image has only the service's dependencies (onnxruntime, FastAPI, uvicorn, grpcio, numpy,
# OpenCV; no torch), the bundled default model, and runs as a non-root user with grasp-serve as PID 1
# (it handles SIGTERM: stops taking work, drains within GRASP_SHUTDOWN_GRACE_S, exits 0).
# Settings come from GRASP_* environment variables; inside the container both servers bind 0.0.0.0.

FROM python:3.11.11-slim-bookworm AS base
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1
# jemalloc for grasp-serve (LD_PRELOAD in the runtime stage): glibc's malloc kept the server's transient frame
# buffers after load (docs/reliability.md, "Allocator"). The fixed path works on amd64 and arm64 alike.
SHELL ["/bin/bash", "-o", "pipefail", "-c"]
RUN apt-get update \
    && apt-get install -y --no-install-recommends libjemalloc2=5.3.0-1 \
    && rm -rf /var/lib/apt/lists/* \
    && ln -s "$(dpkg -L libjemalloc2 | grep '/libjemalloc.so.2$')" /usr/local/lib/libjemalloc.so.2
# The account both images run as: no login, no home.
RUN groupadd --system --gid 10001 grasp \
    && useradd --system --uid 10001 --gid grasp --no-create-home --home-dir /nonexistent \
        --shell /usr/sbin/nologin grasp

# ---- build: the package and the service's dependencies into a virtualenv -------------------------
FROM base AS build
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service/ service/
COPY training/ training/
COPY export/ export/
COPY client/ client/
# The base install only: `dependencies` of pyproject.toml, which never include torch. The bundled
# model (service/models/default.onnx + default.json) travels inside the package as package data.
RUN pip install --no-cache-dir . \
    && python -c "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)" \
    && python -c "import service, pathlib; m = pathlib.Path(service.__file__).parent / 'models'; \
assert (m / 'default.onnx').is_file() and (m / 'default.json').is_file(), 'no bundled default model'"

# ---- train: everything needed to train, cross-validate and export (docker build --target train) ----
FROM base AS train
# CPU wheels of torch by default; a CUDA build: --build-arg TORCH_INDEX_URL=https://pypi.org/simple
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
WORKDIR /src
COPY pyproject.toml README.md ./
COPY service/ service/
COPY training/ training/
COPY export/ export/
COPY client/ client/
RUN pip install --no-cache-dir --extra-index-url "${TORCH_INDEX_URL}" "./[train]"
WORKDIR /work
RUN chown grasp:grasp /work
# Caches (torch, matplotlib) need a writable home; mount data and runs under /work.
ENV HOME=/work
USER 10001:10001
CMD ["grasp-train", "--help"]

# ---- build-gpu: the same virtualenv with onnxruntime-gpu in place of onnxruntime -----------------
FROM build AS build-gpu
# The gpu extra brings onnxruntime-gpu and its CUDA/cuDNN wheels beside the CPU onnxruntime of the base
# install; both own the same `onnxruntime` package, so both go and onnxruntime-gpu alone comes back (its
# CUDA wheels and other dependencies stay installed).
RUN pip install --no-cache-dir "./[gpu]" \
    && ort_version="$(python -c "import importlib.metadata as m; print(m.version('onnxruntime-gpu'))")" \
    && pip uninstall -y onnxruntime onnxruntime-gpu \
    && pip install --no-cache-dir --no-deps "onnxruntime-gpu==${ort_version}" \
    && python -c "import onnxruntime as o, sys; sys.exit('CUDAExecutionProvider' not in o.get_available_providers())" \
    && python -c "import importlib.util as u, sys; sys.exit(u.find_spec('torch') is not None)"

# ---- gpu: grasp-serve on an NVIDIA GPU (docker build --target gpu; docker run --gpus all) ----------
FROM base AS gpu
COPY --from=build-gpu /opt/venv /opt/venv
RUN mkdir /models && chown grasp:grasp /models
# The NVIDIA container toolkit mounts the driver; CUDA and cuDNN come from the pip wheels in the venv.
# cuda,cpu: a host without a usable GPU still serves, on the CPU, with a warning in the log.
ENV PATH=/opt/venv/bin:$PATH \
    GRASP_HOST=0.0.0.0 \
    GRASP_HTTP_PORT=8000 \
    GRASP_GRPC_PORT=50051 \
    GRASP_PROVIDERS=cuda,cpu \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility
USER 10001:10001
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as r; r.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('GRASP_HTTP_PORT', '8000'), timeout=2)"]
STOPSIGNAL SIGTERM
ENTRYPOINT ["grasp-serve"]

# ---- runtime: grasp-serve (the last stage, so a plain `docker build` makes it) -------------------
FROM base AS runtime
COPY --from=build /opt/venv /opt/venv
# /models: mount your own MODEL.onnx + MODEL.json here and set GRASP_MODEL=/models/MODEL.onnx;
# without GRASP_MODEL the bundled default model is served.
RUN mkdir /models && chown grasp:grasp /models
# jemalloc with its background purging thread: after the 25-minute soak RSS came back to its start, where glibc's
# malloc (even with MALLOC_ARENA_MAX=2) kept a swing of 86 MiB (docs/reliability.md, "Allocator").
ENV PATH=/opt/venv/bin:$PATH \
    GRASP_HOST=0.0.0.0 \
    GRASP_HTTP_PORT=8000 \
    GRASP_GRPC_PORT=50051 \
    LD_PRELOAD=/usr/local/lib/libjemalloc.so.2 \
    MALLOC_CONF=background_thread:true
USER 10001:10001
EXPOSE 8000 50051
# Ready = model loaded and warmed (GET /readyz answers 200); the port follows GRASP_HTTP_PORT.
HEALTHCHECK --interval=10s --timeout=3s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request as r; r.urlopen('http://127.0.0.1:%s/readyz' % os.environ.get('GRASP_HTTP_PORT', '8000'), timeout=2)"]
STOPSIGNAL SIGTERM
# Exec form: grasp-serve is PID 1 and receives SIGTERM itself (no shell in between).
ENTRYPOINT ["grasp-serve"]
