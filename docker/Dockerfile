# ModeWatch: one CPU image for every service (fpga_sim, featurizer, inference, recorder,
# router). Build from the repository root:
#
#     docker build -f docker/Dockerfile -t modewatch .
#
# torch: plain `pip install .`, i.e. the project's own pin (torch==2.13.0) from the default
# index. On x86_64 that wheel carries the CUDA libraries (a large image; it runs on CPU).
# A CPU-only wheel from PyTorch's own CPU index would make the image much smaller, but
# that index could not be reached or checked from where this file was written, so it is
# not used here. The TorchScript model needs exactly this torch version either way.
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/modewatch
COPY pyproject.toml README.md ./
COPY afm_core ./afm_core
COPY services ./services
COPY replay ./replay
RUN pip install . \
    && useradd --create-home --uid 1000 afm \
    && mkdir -p /recordings && chown afm /recordings

USER afm
WORKDIR /home/afm
# numba caches compiled kernels next to the code unless told otherwise
ENV NUMBA_CACHE_DIR=/tmp/numba
ENTRYPOINT ["afm"]
CMD ["--help"]
