# One image for every Python service of the ground station (detector, reasoner, agent, fusion, sim,
# mission, gateway); compose picks the service with `goalvlm serve <name>`.
#   docker build -f deploy/Dockerfile -t goalvlm/station:0.1.0 .
#   GPU torch: --build-arg TORCH_INDEX_URL=https://download.pytorch.org/whl/cu124
FROM python:3.11.11-slim-bookworm

ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    HF_HUB_OFFLINE=1 \
    TRANSFORMERS_OFFLINE=1 \
    TOKENIZERS_PARALLELISM=false \
    GOALVLM_RUNTIME_READY_FILE=/tmp/goalvlm-ready

RUN apt-get update \
    && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /app
# torch first, from the chosen index, so nothing else can pull another build
RUN pip install torch==2.13.0 --index-url "${TORCH_INDEX_URL}"
COPY pyproject.toml README.md constraints.txt ./
COPY shared ./shared
COPY services ./services
# every library at the version the published results were measured with
# the core and the extras of every service: the sim, the drone gateway, the model backends; not cluster (Ray,
# for `goalvlm eval --executor ray`): no service runs an evaluation, and Ray would add about 240 MB to each of them
RUN pip install -c constraints.txt -e '.[sim,drone,models]' \
    && useradd --create-home --uid 1000 goalvlm \
    && mkdir -p /app/runs && chown goalvlm /app/runs
USER goalvlm
# models come from volumes (/models), never from the network at run time
CMD ["goalvlm", "--help"]
