# One image for every comply service; docker-compose.yml runs each service as its own
# container from it (`python -m services <name> ...`); the `comply` command is in it too. The source is installed editable at
# /opt/comply, so models/, runs/ and deploy/ are where the code looks for them.
#
#   docker build -t comply .
#   docker run --rm --entrypoint comply comply validate deploy/scenarios/demo.toml
#
# torch comes from the default package index: pass --build-arg PIP_EXTRA_INDEX_URL=... for a
# CPU-only wheel index if you have one.
FROM python:3.11-slim-bookworm

ARG PIP_EXTRA_INDEX_URL=""
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL}

# util-linux: chrt, to give the controller a real-time priority (see docker-compose.yml).
RUN apt-get update \
    && apt-get install -y --no-install-recommends util-linux \
    && rm -rf /var/lib/apt/lists/*

WORKDIR /opt/comply
COPY pyproject.toml README.md ./
COPY common ./common
COPY services ./services
COPY comply ./comply
RUN pip install -e .
COPY deploy ./deploy

# models/ and runs/ are volumes (docker-compose.yml); the image carries none.
RUN mkdir -p models runs
ENTRYPOINT ["python", "-m", "services"]
CMD ["--help"]
