# tetrapipe, CPU image: Python 3.11 on Debian 12 (like the dev and CI machines), libLLVM 19
# for Mitsuba's llvm variant, the GL/X11 client libraries pymeshlab links, torch CPU-only, and
# the tetrapipe wheel built from the package's files in a first stage (no source tree, no dev
# tools in the image). Build from the repository root:
#   docker build -f docker/Dockerfile -t tetrapipe:cpu .
#   podman build -f docker/Dockerfile -t tetrapipe:cpu .
# Build arguments:
#   BASE_IMAGE        any Debian 12 image with python3 (3.11) and python3-venv, e.g. the one
#                     docker/make-base.sh makes from Debian's packages where no registry is
#                     reachable: --build-arg BASE_IMAGE=localhost/tetrapipe-base:bookworm
#   TORCH_INDEX_URL   the index torch comes from (default: PyTorch's CPU-only wheels; PyPI's
#                     Linux x86_64 torch 2.13.0 is the CUDA 13 build, ~500 MB + CUDA wheels)
#   TORCH_FIND_LINKS  a folder URL of wheels pip looks in first (e.g. a local torch+cpu wheel
#                     served over HTTP; with --network host, http://127.0.0.1:PORT/)
#   TORCH_VERSION     default 2.13.0 (matches 2.13.0+cpu)
#   EXTRA_CA_CERT     a PEM certificate to trust (a TLS-intercepting proxy); it stays in the
#                     image's trust store
# scripts/setup.sh is the set-up of a checkout (editable install with the dev tools); the steps
# below are its system part for an image, and tests/test_compose.py keeps the two package
# lists equal.
ARG BASE_IMAGE=python:3.11-slim-bookworm

# ----------------------------------------------------------------------------- the wheel
FROM ${BASE_IMAGE} AS wheel
ARG EXTRA_CA_CERT=
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt
RUN if [ -n "$EXTRA_CA_CERT" ]; then \
        printf '%s\n' "$EXTRA_CA_CERT" > /usr/local/share/ca-certificates/extra-ca.crt \
        && update-ca-certificates > /dev/null; fi
WORKDIR /src
# the whole package: metadata, licence, the namespace and its four sub-packages (.dockerignore
# admits exactly these; tetrapipe/'s symlinks come along and are not needed by the build)
COPY pyproject.toml README.md LICENSE ./
COPY tetrapipe/ tetrapipe/
COPY pipeline/ pipeline/
COPY fitting/ fitting/
COPY diffusion/ diffusion/
COPY flows/ flows/
COPY toydata/ toydata/
RUN python3 -m venv /opt/wheel \
    && /opt/wheel/bin/pip install -q --upgrade pip \
    && /opt/wheel/bin/pip wheel -q --no-deps -w /wheels . \
    && ls /wheels/tetrapipe-*-py3-none-any.whl

# ----------------------------------------------------------------------------- the image
FROM ${BASE_IMAGE}
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG TORCH_FIND_LINKS=
ARG TORCH_VERSION=2.13.0
ARG EXTRA_CA_CERT=
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_CERT=/etc/ssl/certs/ca-certificates.crt \
    VENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH \
    TETRAPIPE_MI_VARIANT=llvm_ad_rgb \
    PREFECT_SERVER_ANALYTICS_ENABLED=false \
    DO_NOT_TRACK=1

# system libraries, as scripts/setup.sh installs them: libLLVM 19 (Mitsuba's llvm variants need
# libLLVM >= 16) and the GL/X11 client libraries pymeshlab's bundled libraries link
RUN apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        ca-certificates libllvm19 libgl1 libopengl0 libfontconfig1 libpng16-16 libatomic1 \
        > /dev/null \
    && rm -rf /var/lib/apt/lists/* \
    && if [ -n "$EXTRA_CA_CERT" ]; then \
        printf '%s\n' "$EXTRA_CA_CERT" > /usr/local/share/ca-certificates/extra-ca.crt \
        && update-ca-certificates > /dev/null; fi

# torch first (a bare `torch` requirement would pull the CUDA build), then the wheel with its
# dependencies from PyPI
COPY --from=wheel /wheels/ /tmp/wheels/
RUN python3 -m venv "$VENV" \
    && pip install -q --upgrade pip \
    && pip install -q ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} \
        ${TORCH_FIND_LINKS:+--find-links "$TORCH_FIND_LINKS"} "torch==${TORCH_VERSION}" \
    && pip install -q /tmp/wheels/tetrapipe-*.whl \
    && rm -rf /tmp/wheels \
    && python -c "import pymeshlab" \
    && python -c "import torch, mitsuba, tetrapipe; print('image: tetrapipe', tetrapipe.__version__, 'torch', torch.__version__, 'mitsuba', mitsuba.__version__)"

# non-root from here on; the mount points of compose.yaml's named volumes exist and belong
# to that user, so fresh volumes are created writable by it
RUN useradd --create-home --uid 1000 --shell /bin/bash tetrapipe \
    && mkdir -p /data/source /data/out \
    && chown tetrapipe:tetrapipe /data/source /data/out
USER tetrapipe
# the server copies its UI bundle to a writable folder (the venv is root's)
ENV PREFECT_HOME=/home/tetrapipe/.prefect \
    PREFECT_SERVER_UI_STATIC_DIRECTORY=/home/tetrapipe/.prefect/ui
WORKDIR /home/tetrapipe

ENTRYPOINT ["tetrapipe"]
CMD ["--help"]
