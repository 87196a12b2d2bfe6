# EnduRL platform image: the pinned stack of requirements.lock, installed by the very Makefile
# target `make run` / `make test` use, then the project; entry point: the sweep launcher.
#
#   docker build -t endurl .
#   docker run --rm --shm-size=2g -v $PWD/mlruns:/app/mlruns -v $PWD/results:/app/results \
#       endurl tune_configs/quick.yaml
#
# Any launcher option works after the image name (--dry-run, --address HOST:6379, --fresh).
FROM python:3.11-slim-bookworm

# make runs the install recipe; libsumo/SUMO need the X11/GL client libraries (no display).
RUN apt-get update \
 && apt-get install -y --no-install-recommends make libgl1 libx11-6 libxext6 libxrender1 libatomic1 \
 && rm -rf /var/lib/apt/lists/*

# requirements.lock pins torch==2.13.0; this index supplies its CPU build (PyPI's default
# build pulls in CUDA). Same versions as the lock either way.
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_NO_CACHE_DIR=1 \
    PYTHONUNBUFFERED=1 \
    ENDURL_CACHE=/app/.cache/endurl

WORKDIR /app

# 1. the pinned stack (cached until the lock changes): the Makefile's own install target
COPY Makefile requirements.lock pyproject.toml README.md ./
COPY endurl/__init__.py endurl/__init__.py
RUN make .venv/.installed PYTHON=python3

# 2. the project (an editable install: the copied sources are the package)
COPY . .
RUN touch .venv/.installed

ENV PATH=/app/.venv/bin:$PATH
VOLUME ["/app/mlruns", "/app/results"]
ENTRYPOINT ["python", "jobs/launch.py"]
CMD ["tune_configs/quick.yaml"]
